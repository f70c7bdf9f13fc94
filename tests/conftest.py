import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest  # noqa: E402
import torch  # noqa: E402

# Tiny matmuls gain nothing from threads: on 2 shared cores, 2 threads made parts of the suite ~30x
# slower, and one thread keeps training bitwise reproducible.
torch.set_num_threads(1)


def pytest_configure(config: pytest.Config) -> None:
    """Under scripts/mutation_check.py, refuse to run unless the mutated copy is the package imported."""
    expected = os.environ.get("PDVLA_MUTANT_SRC")
    if not expected:
        return
    import pdvla_generate

    here = os.path.realpath(pdvla_generate.__file__)
    if not here.startswith(os.path.realpath(expected) + os.sep):
        raise RuntimeError(f"mutation check: imported {here}, not the mutant under {expected}")
