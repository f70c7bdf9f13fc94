"""A built wheel carries the shipped checkpoints, so a plain ``pip install`` can run the demo and the benchmark."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from pdvla_generate.policies import SHIPPED

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
        check=True, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    (found,) = out.glob("pdvla_generate-*.whl")
    return found


def test_wheel_holds_every_shipped_checkpoint(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in SHIPPED:
        for part in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
            assert f"pdvla_generate/checkpoints/{name}/{part}" in names, (name, part)
    assert "pdvla_generate/custom_generate/generate.py" in names


def test_installed_wheel_finds_its_checkpoints_outside_the_repository(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    env = {**os.environ, "PYTHONPATH": str(site), "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "pdvla_generate.cli", "checkpoints"], capture_output=True, text=True, env=env,
        cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "MISSING" not in result.stdout
    assert result.stdout.count(str(site / "pdvla_generate" / "checkpoints")) == len(SHIPPED)
