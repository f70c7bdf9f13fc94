"""Per-row progress on the compiled path (``static_rows``): exact, each row at its own pace, compiled once.

The pass counts per row and rows ending at their EOS are tested on both per-row paths in ``test_rows``.

Most cases trace with torch.compile's "eager" backend (Dynamo's graphs and guards, so a recompile shows,
without inductor's C++ build). The guesses are the greedy answer with a few wrong cells per row
(``NearAnswer``), so rows accept different amounts in one pass and the static cache gets holes.
"""

from __future__ import annotations

import pytest
import torch
import torch._dynamo
import torch._dynamo.utils
from helpers import inputs, model, same
from test_compiled import fresh_dynamo  # noqa: F401  (autouse: every test traces with empty Dynamo caches)
from test_rows import WRONG
from test_rows import near_answer as rows_near_answer

from pdvla_generate import static
from pdvla_generate import width as width_module
from pdvla_generate.static_rows import StaticRows
from pdvla_generate.width import CommitRates, PassCost

TRACED = {"backend": "eager"}


def near_answer(m, kwargs, max_new: int, horizon, wrong, compile=TRACED, per_row=True, **options):
    """``test_rows.near_answer`` on the compiled path."""
    return rows_near_answer(m, kwargs, max_new, horizon, wrong, {"compile": compile, "per_row": per_row}, **options)


def test_holes_are_masked_and_skipped_by_the_positions_compiled(monkeypatch):
    """Negative controls: positions that count the holes, or holes left visible, change the output."""
    m = model("llama")
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    ar, jac, run = near_answer(m, kwargs, 30, 30, WRONG)
    assert same(ar, jac)
    keep = StaticRows.keep

    def positions_count_holes(self, accepted, fed, longest=None):
        keep(self, accepted, fed, longest)
        self.next_position[self.rows] += int(accepted.max()) - accepted

    monkeypatch.setattr(StaticRows, "keep", positions_count_holes)
    assert not same(ar, m.generate(**kwargs, **run))

    def holes_visible(self, accepted, fed, longest=None):
        keep(self, accepted, fed, longest)
        self.mask[:, : self.slots] = 1
        self.mask[:, : kwargs["input_ids"].shape[1]] = kwargs["attention_mask"]

    monkeypatch.setattr(StaticRows, "keep", holes_visible)
    assert not same(ar, m.generate(**kwargs, **run))


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
def test_a_full_cache_is_compacted_in_place(arch, monkeypatch):
    """A cache sized to the output exactly: holes fill it, compaction moves the kept slots to the front in the
    same tensors; a compaction that loses the slot order fails."""
    monkeypatch.setattr(static, "_LENGTH_STEP", 1)
    static._caches.clear()
    m = model(arch)
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    compact = StaticRows.compact
    sizes = []

    def counted(self):
        pointers = [layer.keys.data_ptr() for layer in self.cache.layers]
        compact(self)
        assert [layer.keys.data_ptr() for layer in self.cache.layers] == pointers, "the tensors must stay"
        sizes.append(self.slots)

    monkeypatch.setattr(StaticRows, "compact", counted)
    ar, jac, run = near_answer(m, kwargs, 30, 8, [(1, 3, 5, 7), (), (2, 20)])
    assert same(ar, jac) and jac.jacobi.per_row
    assert sizes, "the holes must have filled the cache"

    def shuffled(self):
        counted(self)
        for layer in self.cache.layers:  # the kept slots in the wrong order: positions and keys no longer agree
            layer.keys[..., : self.slots, :] = layer.keys[..., : self.slots, :].flip(2)

    monkeypatch.setattr(StaticRows, "compact", shuffled)
    assert not same(ar, m.generate(**kwargs, **run))
    static._caches.clear()


def test_no_recompiles_across_rows_batch_sizes_and_paths():
    """Warmed at batch 2 and 3, the per-row and joint paths, other prompts and horizons' blocks reuse the graphs."""
    m = model("llama")
    for batch in (2, 3):
        near_answer(m, inputs(m, seed=0, batch_size=batch, padding=True), 24, 6, WRONG[:batch])
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    with torch._dynamo.config.patch(error_on_recompile=True):
        for seed, batch, length in [(1, 3, 8), (2, 2, 10), (3, 3, 7), (4, 2, 9)]:
            kwargs = inputs(m, seed=seed, batch_size=batch, padding=True, prompt_len=length)
            for per_row in (True, False):
                ar, jac, _ = near_answer(m, kwargs, 24, 6, WRONG[:batch], per_row=per_row)
                assert same(ar, jac) and jac.jacobi.per_row == per_row
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


def test_every_warmed_shape_stays_compiled():
    """Three batch sizes at four widths are twelve graphs, more than Dynamo's default of eight per code object:
    none may fall back to the eager forward, and once warmed none recompiles."""
    m = model("llama")
    widths = static.pass_widths(29)
    assert len(widths) * 3 > 8
    static_shapes = {**TRACED, "dynamic": False}  # as compile=True asks: a graph per shape, never a symbolic one
    for batch in (1, 2, 3):
        kwargs = inputs(m, seed=0, batch_size=batch, padding=True)
        near_answer(m, kwargs, 30, 29, WRONG[:batch], compile=static_shapes)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == len(widths) * 3
    with torch._dynamo.config.patch(error_on_recompile=True):
        for batch in (3, 1, 2):
            kwargs = inputs(m, seed=batch, batch_size=batch, padding=True)
            ar, jac, _ = near_answer(m, kwargs, 30, 29, WRONG[:batch], compile=static_shapes)
            assert same(ar, jac)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == len(widths) * 3


def test_auto_on_the_compiled_path_hands_one_token_calls_to_compiled_ar(monkeypatch):
    """Where one token per pass is cheapest, "auto" first runs its compiled width-1 step; once it knows, later
    calls go to transformers' own compiled static-cache loop (compiled AR, at compiled AR's cost), exact, and
    compile nothing more after their first."""
    from pdvla_generate import jacobi as jacobi_module

    m = model("qwen2")
    width_module._POLICIES.pop(m, None)
    rates = CommitRates()
    for w in range(1, 21):  # every width tried already: the policy goes by the cost table
        rates.observe(w, torch.full((8,), w), torch.full((8,), max(1, w // 2)))
    width_module._POLICIES[m] = {"rates": rates, "costs": {}, "times": {}}
    monkeypatch.setattr(PassCost, "measure", classmethod(lambda cls, *a, **k: PassCost([1, 1000], [1.0, 1000.0])))
    kwargs = inputs(m, seed=14, batch_size=3, padding=True)
    wrong = [(3, 9), (14,), (5, 6)]
    ar, first, _ = near_answer(m, kwargs, 20, "auto", wrong)
    assert same(ar, first) and first.jacobi.joint_reason == 'horizon="auto" chose one token per pass'
    assert set(first.jacobi.widths) == {1}
    loops = []
    greedy_loop = jacobi_module.greedy_loop
    monkeypatch.setattr(jacobi_module, "greedy_loop", lambda *a, **k: loops.append(a[4]) or greedy_loop(*a, **k))
    later = [near_answer(m, kwargs, 20, "auto", wrong)[1]]
    with torch._dynamo.config.patch(error_on_recompile=True):
        later.append(near_answer(m, kwargs, 20, "auto", wrong)[1])
    width_module._POLICIES.pop(m, None)
    assert len(loops) == 2 and all(config.compile_config.backend == "eager" for config in loops)
    assert m._last_compile_config.backend == "eager", "generate's loop ran its own compiled forward"
    for out in later:
        assert same(ar, out) and "compiled static-cache greedy loop" in out.jacobi.joint_reason
        assert out.jacobi.forward_passes == out.sequences.shape[1] - kwargs["input_ids"].shape[1] - 1


@pytest.mark.parametrize("arch", ["llama", "llava"])
def test_auto_on_the_compiled_path_is_exact(arch):
    m = model(arch)
    width_module._POLICIES.pop(m, None)
    for seed in (13, 14):
        kwargs = inputs(m, seed=seed, batch_size=3, prompt_len=9, padding=True)
        ar, jac, _ = near_answer(m, kwargs, 30, "auto", WRONG)
        assert same(ar, jac) and len(jac.jacobi.widths) == jac.jacobi.forward_passes
        assert set(jac.jacobi.widths) <= {*static.pass_widths(29), 1, 29}
    width_module._POLICIES.pop(m, None)


def test_dynamos_default_graph_limit_would_send_shapes_to_eager(monkeypatch):
    """Negative control for the test above: with Dynamo's default limit some warmed shapes are not compiled."""
    monkeypatch.setattr(static, "RECOMPILE_LIMIT", 8)
    m = model("llama")
    with torch._dynamo.config.patch(recompile_limit=8):
        for batch in (1, 2, 3):
            kwargs = inputs(m, seed=0, batch_size=batch, padding=True)
            near_answer(m, kwargs, 30, 29, WRONG[:batch], compile={**TRACED, "dynamic": False})
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] < len(static.pass_widths(29)) * 3
