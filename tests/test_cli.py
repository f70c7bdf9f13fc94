"""The ``pdvla`` command line: bad input gets one clear message (no traceback), help lists what exists."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pdvla_generate.bench import SUBCOMMANDS
from pdvla_generate.cli import COMMANDS
from pdvla_generate.deploy.cli import COMMANDS as DEPLOY_COMMANDS
from pdvla_generate.policies import SHIPPED, checkpoint_path, display_path


def pdvla(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PDVLA_TORCH_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "pdvla_generate.cli", *args], capture_output=True, text=True, env=env, cwd=cwd,
        timeout=300,
    )  # fmt: skip


@pytest.mark.parametrize(
    "args, message",
    [
        (["bogus"], "unknown command 'bogus'"),
        (["demo", "--archs", "bogus"], "unknown architecture(s) ['bogus']"),
        (["sim", "train", "--dataset", "no/such/dataset", "--out", "x"], "holds no LeRobotDataset"),
        (["sim", "distill", "--dataset", "no/such/dataset", "--out", "x"], "holds no LeRobotDataset"),
        (
            ["sim", "eval", "--run", "so101=checkpoints/so101_pdvla", "--episodes", "0"],
            "--episodes: must be at least 1",
        ),
        (["bench", "--dataset", "no/such/dataset"], "holds no LeRobotDataset"),
    ],
)
def test_bad_input_is_one_clear_message(args, message, tmp_path):
    result = pdvla(*args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr + result.stdout


def test_help_lists_every_command_and_bench_subcommand():
    top = pdvla("--help")
    assert top.returncode == 0 and all(name in top.stdout for name in COMMANDS)
    bench = pdvla("bench", "--help")
    assert bench.returncode == 0
    assert all(f"pdvla bench {name}" in bench.stdout for name in SUBCOMMANDS)
    assert "--dataset" in bench.stdout  # the default subcommand's own options follow


def test_deploy_help_lists_its_commands_and_refuses_unknown_ones():
    deploy = pdvla("deploy", "--help")
    assert deploy.returncode == 0 and all(name in deploy.stdout for name in DEPLOY_COMMANDS)
    unknown = pdvla("deploy", "bogus")
    assert unknown.returncode == 2 and "usage: pdvla deploy" in unknown.stderr


@pytest.mark.skipif(importlib.util.find_spec("lerobot") is not None, reason="lerobot is installed here")
def test_deploy_without_lerobot_says_how_to_get_it():
    result = pdvla("deploy", "serve", "--port=8080")
    assert result.returncode == 2 and "needs lerobot" in result.stderr and "scripts/sim_venv.sh" in result.stderr
    assert "Traceback" not in result.stderr


def test_checkpoints_command_lists_existing_shipped_folders():
    result = pdvla("checkpoints")
    assert result.returncode == 0 and "MISSING" not in result.stdout
    for name in SHIPPED:
        folder = checkpoint_path(name)
        assert str(folder) in result.stdout
        assert (folder / "config.json").exists() and (folder / "model.safetensors").exists()


def test_unknown_checkpoint_name_is_refused():
    with pytest.raises(ValueError, match="no shipped checkpoint 'nope'"):
        checkpoint_path("nope")


def test_display_path_never_records_an_absolute_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "set").mkdir(parents=True)
    assert display_path(checkpoint_path("so101_pdvla")) == "checkpoints/so101_pdvla"
    assert display_path(tmp_path / "data" / "set") == "data/set"
    elsewhere = display_path("/somewhere/else/runs/policy")
    assert elsewhere == ".../runs/policy" and not Path(elsewhere).is_absolute()


def test_threads_variable_must_be_a_positive_integer():
    env = {**os.environ, "PDVLA_TORCH_THREADS": "zero"}
    result = subprocess.run(
        [sys.executable, "-m", "pdvla_generate.cli", "demo", "--archs", "llama", "--prompts", "1"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert result.returncode != 0 and "PDVLA_TORCH_THREADS must be a positive integer" in result.stderr


def test_demo_pins_threads_and_checks_exactness():
    result = pdvla("demo", "--archs", "llama", "--prompts", "1", "--max-new-tokens", "8")
    assert result.returncode == 0, result.stderr
    assert "torch threads: 1 (pinned" in result.stdout
    assert '"torch_threads": 1' in result.stdout or "'torch_threads': 1" in result.stdout
    assert "Every Jacobi output equals transformers' greedy generate" in result.stdout
