"""Host reads per pass (each a stall on a GPU), counted by ``syncs.HostReads`` on every decoding path.

A call's reads are a fixed part (prefill, set-up, the result) plus a part per pass; two calls whose pass counts
differ give the per-pass part as the slope. The joint and compiled paths' loop reads the device once per pass (the
commit's one copy of the accepted lengths); reads inside the model's own forward depend on its release and are
not counted."""

from __future__ import annotations

import pytest
import torch
import transformers
from helpers import inputs, model
from packaging.version import Version

from pdvla_generate.syncs import HostReads

TOKENS = dict(do_sample=False, return_dict_in_generate=True)


def _reads(m, kwargs, n: int, **options) -> tuple[int, int]:
    m.generate(**kwargs, max_new_tokens=n, min_new_tokens=n, **TOKENS, **options)  # warm (compiles, probes)
    with HostReads(outside=m) as reads:  # the loop's reads: the model's own forward is its release's
        out = m.generate(**kwargs, max_new_tokens=n, min_new_tokens=n, **TOKENS, **options)
    passes = out.jacobi.forward_passes if hasattr(out, "jacobi") else n - 1
    return reads.total, passes


def _per_pass(m, kwargs, **options) -> float:
    (short, p_short), (long, p_long) = _reads(m, kwargs, 12, **options), _reads(m, kwargs, 30, **options)
    assert p_long > p_short
    return (long - short) / (p_long - p_short)


TRACED = {"backend": "eager"}
PATHS = {
    "joint": {"horizon": 30, "per_row": False},
    "compiled joint": {"horizon": 30, "per_row": False, "compile": TRACED},
    "compiled rows": {"horizon": 30, "compile": TRACED},
    "rows": {"horizon": 30},
    "rows auto": {"horizon": "auto"},
}


@pytest.mark.parametrize("path", list(PATHS))
def test_each_path_reads_the_device_once_or_twice_per_pass(path):
    """The eager joint path prepares each pass's inputs with transformers' ``prepare_inputs_for_generation``, which
    reads one more value per call before 5.0 (its cache-dependent slicing); the compiled paths build their own. The
    eager row-by-row path reads once more to decide whether to squeeze its holes out."""
    allowed = 2.0 if path.startswith("rows") else 1.0
    if Version(transformers.__version__) < Version("5") and not path.startswith("compiled"):
        allowed += 1.0
    m = model("llama")
    kwargs = inputs(m, batch_size=2, padding=True)
    try:
        assert _per_pass(m, kwargs, decoding="jacobi", **PATHS[path]) <= allowed
    finally:
        torch._dynamo.reset()


def test_the_counter_sees_every_kind_of_host_read():
    """The negative control: each read a loop can hide is counted (on a CPU none of them costs anything)."""
    x = torch.arange(6)
    layer = torch.nn.Linear(2, 2)
    with HostReads(outside=layer) as reads:
        layer(torch.ones(1, 2)).sum().item()  # the item is outside the layer's forward: counted
        x.sum().item(), bool(x.any()), int(x[0]), x.tolist(), x.nonzero(), x[x > 2], float(x.float().mean())
        torch.cumsum(x, 0)
    assert reads.total == 8 and reads.count["__getitem__ with a boolean mask"] == 1
