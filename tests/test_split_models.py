"""Models split across devices: accelerate's CPU and disk offload, and transformers' tensor parallelism.

Under offloading ``model.device`` is ``meta`` (the weights live elsewhere and hooks bring them in), so any
state the decoder builds on it fails ("Tensor.item() cannot be called on meta tensors"); the decoder takes
its device from the inputs. Each test checks ``model.device`` is ``meta`` first, so it cannot pass by
running an ordinary model. Tensor parallelism runs two processes under torchrun on gloo (CPU).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import transformers
from packaging.version import Version

import pdvla_generate as pg
from pdvla_generate.tiny import build_tiny_model, tiny_inputs

accelerate = pytest.importorskip("accelerate")
NEW_TOKENS = 12


def offloaded(how: str, tmp_path: Path):
    model = build_tiny_model("llama")
    inputs = tiny_inputs(model, batch_size=3, prompt_len=9, seed=4, padding=True)
    greedy = model.generate(**inputs, max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False)
    if how == "cpu_offload":
        accelerate.cpu_offload(model, execution_device=torch.device("cpu"))
    else:
        accelerate.disk_offload(model, str(tmp_path / "offload"), execution_device=torch.device("cpu"))
    assert model.device.type == "meta", "the test needs a model whose weights are offloaded"
    return pg.enable(model), inputs, greedy


@pytest.mark.parametrize("how", ["cpu_offload", "disk_offload"])
@pytest.mark.parametrize("horizon", [4, "auto"])
def test_offloaded_model_decodes_row_by_row_as_greedy(how, horizon, tmp_path):
    model, inputs, greedy = offloaded(how, tmp_path)
    guesses = greedy[:, -NEW_TOKENS:].clone()
    guesses[:, 3::4] = (guesses[:, 3::4] + 1) % model.config.vocab_size  # passes commit several tokens
    for init in ("random", guesses):
        out = model.generate(**inputs, max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False,
                             decoding="jacobi", horizon=horizon, init=init, return_dict_in_generate=True)  # fmt: skip
        assert torch.equal(out.sequences, greedy)
        assert out.jacobi.per_row or out.jacobi.joint_reason == 'horizon="auto" chose one token per pass'


@pytest.mark.skipif(Version(transformers.__version__) < Version("5"), reason="tp_plan='auto' on CPU: transformers 5")
def test_tensor_parallel_under_torchrun_is_exact(tmp_path):
    """Two processes, gloo, the tiny Llama's own tp_plan: every rank decodes greedy's tokens."""
    folder = tmp_path / "model"
    build_tiny_model("llama").save_pretrained(folder)
    script = Path(__file__).parent / "distributed" / "tensor_parallel.py"
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    with socket.socket() as probe:  # a free port (torchrun's --master_port 0 hangs on gloo here)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
               "--master_port", str(port), str(script), str(folder)]  # fmt: skip
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-4000:]
    assert output.count("rank exact: True") == 2, output[-4000:]
