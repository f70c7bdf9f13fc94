"""The scripts in ``examples/`` run as a user runs them (a subprocess) and report Jacobi = greedy."""

import subprocess
import sys
from pathlib import Path

from pdvla_generate.tiny import build_tiny_model
from pdvla_generate.vla.tokenizer_vla import build_vla_tokenizer

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(*args: str) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / "generate_with_jacobi.py"), *args], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_generate_example_on_the_built_in_model():
    out = run_example("--horizon", "7", "--max-new-tokens", "20")
    assert "same tokens as greedy: True" in out and "new tokens:            20" in out


def test_generate_example_on_a_saved_checkpoint_and_tokenizer(tmp_path):
    """``--model`` / ``--tokenizer``: local transformers folders, loaded by the Auto classes. (The word-level
    tokenizer is saved apart: next to a Qwen2 config, transformers 5 would load it as a Qwen2 BPE tokenizer.)"""
    tokenizer = build_vla_tokenizer(["the robot picks up the red block"])
    model = build_tiny_model("qwen2", vocab_size=len(tokenizer))
    model.save_pretrained(tmp_path / "model")
    tokenizer.save_pretrained(tmp_path / "tokenizer")
    out = run_example("--model", str(tmp_path / "model"), "--tokenizer", str(tmp_path / "tokenizer"),
                      "--prompt", "the robot picks up the", "--max-new-tokens", "12")  # fmt: skip
    assert "same tokens as greedy: True" in out and "new tokens:            12" in out
