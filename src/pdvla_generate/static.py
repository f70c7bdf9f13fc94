"""Fixed-shape Jacobi passes on a static cache: one compiled forward serves every pass.

The eager loop feeds ``r = n - solved`` positions per pass and crops the cache, so each pass has
another shape: a compiled forward would recompile and a CUDA graph could not be captured. Here
every pass feeds exactly ``width`` positions (the open guesses, then filler that nothing reads),
writes them at ``past .. past + width - 1`` of a preallocated :class:`~transformers.StaticCache`
and then moves the write offset back to the committed length. Nothing stale is ever read: with
causal attention a query at position p only sees keys <= p, and every key in ``past .. p`` was
written by the same pass; the next pass starts at the new ``past`` and overwrites what the last
one left behind. The attention mask spans the whole cache from the start (future columns are
hidden by causality), and position ids are computed, not concatenated, so the inputs of every
pass have the same shapes and the same tensors back the cache: no recompiles across passes,
blocks, chunks or observations.

The cache and the compiled forward are remembered per model (weakly, so an enabled model still
deep-copies and pickles) and reused while batch size, dtype and length fit.
"""

from __future__ import annotations

import contextlib
import inspect
import weakref
from collections.abc import Iterator, Mapping
from typing import Any

import torch

from .cache import holds_recurrent_state, is_sliding, rollback
from .compat import forward_takes, multimodal_rope
from .support import UnsupportedModelError

__all__ = [
    "CompileSpec",
    "StaticBlocks",
    "STATIC_REFUSED",
    "check_filled",
    "check_static",
    "compile_options",
    "compiled_ar_config",
    "compiled_ar_kwargs",
    "compiled_forward",
    "pass_widths",
    "static_cache",
    "static_failures",
]

CompileSpec = bool | Mapping[str, Any] | None

# per-token inputs that a decoding step of some families needs beyond ids, mask and positions
_STEP_INPUTS = ("token_type_ids", "mm_token_type_ids", "rope_deltas")
_LENGTH_STEP = 16  # caches grow in steps of this many positions, so nearby lengths share one graph

_compiled: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_caches: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def compile_options(spec: CompileSpec, device: torch.device) -> dict[str, Any] | None:
    """``torch.compile`` keywords for ``compile=spec``; None for the eager path.

    True picks ``mode="reduce-overhead"`` on CUDA (it captures CUDA graphs) and the default mode
    elsewhere, with static shapes (``dynamic=False``: another horizon or batch size is another graph,
    never a symbolic-shape one); a mapping is passed to ``torch.compile`` as it is (e.g.
    ``{"backend": "eager"}``).
    """
    if spec is None or spec is False:
        return None
    if spec is True:
        return (
            {"mode": "reduce-overhead", "dynamic": False} if torch.device(device).type == "cuda" else {"dynamic": False}
        )
    if isinstance(spec, Mapping):
        return dict(spec)
    raise TypeError(f"compile must be True, False or a dict of torch.compile keywords, got {spec!r}")


def compiled_ar_kwargs(device: torch.device) -> dict[str, Any]:
    """generate keywords for transformers' own compiled AR: a static cache and its compiled forward.

    generate compiles only on accelerators unless told otherwise; the flag makes the same recipe
    run on a CPU, so that a CPU benchmark compares against it too.
    """
    from transformers.generation.configuration_utils import CompileConfig

    config = CompileConfig()
    if torch.device(device).type == "cpu":
        config._compile_all_devices = True
    return {"cache_implementation": "static", "compile_config": config}


def compiled_ar_config(generation_config: Any, options: Mapping[str, Any], device: torch.device) -> Any:
    """A copy of ``generation_config`` that makes generate's own loop run its compiled static-cache AR, with
    ``compile=``'s keywords where transformers' ``CompileConfig`` has them (True: transformers' defaults)."""
    import copy
    import dataclasses

    from transformers.generation.configuration_utils import CompileConfig

    names = {f.name for f in dataclasses.fields(CompileConfig)}
    config = copy.deepcopy(generation_config)
    config.compile_config = CompileConfig(**{k: v for k, v in options.items() if k in names and k != "dynamic"})
    config.compile_config._compile_all_devices = torch.device(device).type == "cpu"
    return config


# graphs Dynamo may keep per code object: one per batch size and fixed width (Dynamo's default, 8, would send the
# ninth shape, e.g. the third batch size at four widths, silently to the eager forward)
RECOMPILE_LIMIT = 64


def compiled_forward(model: Any, options: Mapping[str, Any]) -> Any:
    """``torch.compile(model.forward, **options)``, built once per model and options."""
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, RECOMPILE_LIMIT)
    key = tuple(sorted((k, repr(v)) for k, v in options.items()))
    per_model = _compiled.setdefault(model, {})
    if key not in per_model:
        per_model[key] = torch.compile(model.forward, **options)
    return per_model[key]


# families the fixed-shape path decodes wrongly or not at all (found by scripts/architecture_sweep.py --static)
STATIC_REFUSED = {
    "paligemma": "attends bidirectionally over its prompt (a prefix-LM mask built from token_type_ids)",
    "kosmos-2": "adds its own image-position mask (image_embeds_position_mask) to every decoding step",
    "kosmos-2.5": "adds its own image-position mask (image_embeds_position_mask) to every decoding step",
}


def check_static(model: Any, model_kwargs: Mapping[str, Any], family_reason: str | None = None) -> None:
    """Refuse, with the reason, a model the fixed-shape path cannot decode exactly.

    The path needs a causal decoder whose steps take ids, mask and positions only: ``family_reason``
    (``support.check_support``'s reason for one-token passes, e.g. a non-causal model) rules it out,
    since the mask spans the whole cache and only causality hides the positions past a query.
    """
    name = type(model).__name__
    kind = getattr(model.config, "model_type", None)
    for reason in (family_reason, STATIC_REFUSED.get(kind)):
        if reason:
            raise ValueError(f"compile=True cannot decode {name} ({kind}): it {reason}. Use compile=False.")
    extra = [k for k in _STEP_INPUTS if model_kwargs.get(k) is not None]
    if extra:
        raise ValueError(
            f"compile=True feeds decoding steps input ids, attention mask and position ids only; {name} also "
            f"needs {extra} per step. Use compile=False (the eager Jacobi path) for this model."
        )
    if multimodal_rope(model):
        raise ValueError(
            f"compile=True computes 1-D position ids per pass; {name} uses multimodal rotary positions "
            "(get_rope_index), which it does not reproduce. Use compile=False."
        )
    if not forward_takes(type(model), "position_ids"):
        raise ValueError(f"compile=True needs a forward that takes position_ids; {name}.forward does not")
    if getattr(model.config, "is_encoder_decoder", False):
        raise ValueError(f"compile=True supports decoder-only models; {name} is an encoder-decoder")


def static_cache(model: Any, batch_size: int, length: int, exact: bool = False) -> Any:
    """An empty :class:`~transformers.StaticCache` for ``batch_size`` rows of at least ``length`` positions.

    The previous one is reset and reused when it fits (same tensors, so the compiled graph and any
    CUDA graph stay valid); otherwise a longer one is allocated, rounded up to a multiple of 16 (a
    static cache's attention reads every slot, so it is sized close to what a call needs). ``exact``:
    the cache of the compiled one-token loop, ``length`` long as transformers sizes its own, kept apart.
    """
    from transformers import StaticCache

    dtype = next(model.parameters()).dtype
    device = next(model.parameters()).device
    kept = _caches.setdefault(model, {})
    old = kept.get(exact)
    if old is not None:
        fits = old["batch"] == batch_size and old["dtype"] == dtype and old["device"] == device
        if fits and (old["length"] == length if exact else old["length"] >= length):
            old["cache"].reset()
            return old["cache"]
    length = length if exact else -(-length // _LENGTH_STEP) * _LENGTH_STEP
    params = inspect.signature(StaticCache.__init__).parameters
    kwargs: dict[str, Any] = {"config": model.config, "max_cache_len": length}
    if "max_batch_size" in params:  # 4.57 allocates eagerly and asks for the batch, dtype and device
        kwargs.update(max_batch_size=batch_size, dtype=dtype, device=device)
    made = StaticCache(**kwargs)
    kinds = sorted({type(layer).__name__ for layer in getattr(made, "layers", ()) if not _plain_static(layer)})
    if kinds:
        raise ValueError(
            f"compile=True supports full-attention static caches; {type(model).__name__}'s has {kinds} layers "
            "(sliding-window or recurrent), whose write offset a fixed-width pass cannot rewind. Use compile=False."
        )
    kept[exact] = {"cache": made, "batch": batch_size, "dtype": dtype, "device": device, "length": length}
    return made


@contextlib.contextmanager
def static_failures(model: Any, active: bool = True) -> Iterator[None]:
    """A model's own failure on a preallocated static cache or a fixed-width pass becomes one clear error."""
    if not active:
        yield
        return
    try:
        yield
    except (RuntimeError, IndexError) as err:
        raise UnsupportedModelError(
            f"compile=True failed in {type(model).__name__} ({getattr(model.config, 'model_type', '?')}): "
            f"{type(err).__name__}: {err}. Its forward or cache does not run fixed-width passes on a preallocated "
            "StaticCache; use compile=False (the eager Jacobi path)."
        ) from err


def check_filled(model: Any, past: int, prompt_length: int) -> None:
    """The prefill must have written one cache position per prompt token (position ids rely on it)."""
    if past != prompt_length:
        raise UnsupportedModelError(
            f"compile=True: {type(model).__name__}'s prefill left {past} positions in the static cache for a "
            f"{prompt_length}-token prompt, so cache positions are not token positions; use compile=False."
        )


def static_length(cache: Any) -> int:
    """Positions a static cache can hold."""
    for holder in (cache, *getattr(cache, "layers", ())):
        if getattr(holder, "max_cache_len", None) is not None:
            return int(holder.max_cache_len)
    return int(cache.get_max_cache_shape())


def pass_widths(width: int, smallest: int = 4) -> tuple[int, ...]:
    """The fixed shapes a block of ``width`` is fed in: ``width``, then halvings down to ``smallest``.

    Late passes of a block have few open positions; feeding them a window a half or a quarter as wide
    saves compute where a pass's cost grows with its width (CPUs, large batches), at the price of a
    handful of graphs compiled once each.
    """
    widths = [int(width)]
    while (widths[-1] + 1) // 2 >= smallest:
        widths.append((widths[-1] + 1) // 2)
    return tuple(widths)


_warm: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class StaticBlocks:
    """A :class:`~pdvla_generate.fixed_point.BlockModel` whose passes take a few fixed shapes, on a static cache.

    ``forward`` is the model's forward, compiled or not; ``width`` the most positions a pass feeds
    (the horizon): a pass with ``r`` open positions feeds the narrowest of :func:`pass_widths` that
    holds them. ``prompt_mask`` is the ``[batch, prompt]`` attention mask of the prefill (None: no
    padding). The cache must hold ``prompt + new tokens + width`` positions. The first use of a shape
    set runs each width once (its compilation), so that no later pass compiles. ``widths``: the fixed
    widths, widest first (default :func:`pass_widths`; ``horizon="auto"`` adds 1, compiled AR's step).
    """

    def __init__(
        self,
        model: Any,
        forward: Any,
        key: str,
        cache: Any,
        width: int,
        prompt_ids: torch.LongTensor,
        prompt_mask: torch.Tensor | None,
        widths: tuple[int, ...] | None = None,
    ) -> None:
        self.model = model
        self.forward = forward
        self.key = key
        self.cache = cache
        self.widths = pass_widths(width) if widths is None else tuple(sorted(set(widths), reverse=True))
        self.fed = self.widths[0]
        batch, prompt = prompt_ids.shape
        device = prompt_ids.device
        total = static_length(cache)
        self.mask = torch.ones(batch, total, dtype=torch.long, device=device)
        pads = torch.zeros(batch, dtype=torch.long, device=device)
        if prompt_mask is not None:
            self.mask[:, :prompt] = prompt_mask.to(device=device, dtype=torch.long)
            pads = prompt - self.mask[:, :prompt].sum(-1)  # generate counts positions over real tokens only
        self.offsets = {w: torch.arange(w, device=device)[None, :] - pads[:, None] for w in self.widths}
        self.windows = {w: torch.zeros(batch, w, dtype=torch.long, device=device) for w in self.widths}
        self.takes_cache_position = forward_takes(type(model), "cache_position")  # 4.x writes by it
        self.cudagraphs = hasattr(forward, "_torchdynamo_orig_callable") and torch.device(device).type == "cuda"

    def warm_up(self, sequence: torch.LongTensor, past: int) -> None:
        """Run every width once from ``past`` and take it back (what it wrote is overwritten before it is read)."""
        shapes = (id(self.forward), self.widths, self.mask.shape)
        done = _warm.setdefault(self.model, set())
        if shapes in done:
            return
        for width in self.widths:
            self.run(sequence[:, -1:].expand(-1, width), width, past)
            self.keep(past, width, 0)
        done.add(shapes)

    def run(self, sequence: torch.LongTensor, r: int, past: int) -> torch.Tensor:
        self.fed = self.narrowest(r)
        window = self.windows[self.fed]
        window[:, :r] = sequence[:, -r:]
        window[:, r:] = sequence[:, -1:]  # filler: read by no open position
        positions = self.offsets[self.fed] + past
        logits = self.forward_window(positions, past)
        return logits[:, :r].clone()  # a CUDA graph overwrites its outputs on the next replay

    def narrowest(self, r: int) -> int:
        """The narrowest fixed width that holds ``r`` positions."""
        if r > self.widths[0]:
            raise ValueError(f"a pass of {r} tokens does not fit the fixed window of {self.widths[0]}")
        return min(w for w in self.widths if w >= r)

    def forward_window(self, position_ids: torch.LongTensor, past: int) -> torch.Tensor:
        """The forward over ``windows[fed]`` written at cache slots ``past ..``; its logits (a CUDA graph's
        output, overwritten by the next replay: callers copy what they keep)."""
        window = self.windows[self.fed]
        inputs: dict[str, Any] = {
            "input_ids": window,
            "attention_mask": self.mask,
            "position_ids": position_ids,
            self.key: self.cache,
            "use_cache": True,
            "return_dict": True,
        }
        if self.takes_cache_position:
            inputs["cache_position"] = torch.arange(past, past + self.fed, device=window.device)
        if self.cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        return self.forward(**inputs).logits

    def keep(self, past: int, fed: int, kept: int) -> None:
        self.cache = rollback(self.cache, past + self.fed, past + kept)


def _plain_static(layer: Any) -> bool:
    return not is_sliding(layer) and not holds_recurrent_state(layer)
