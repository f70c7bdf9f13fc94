"""Model families whose state Jacobi decoding cannot see or take back: refused, or decoded one token per pass.

Jacobi verifies a window of guesses in one forward and then forgets the rejected part of the cache. That
is exact only when everything the model carries between steps lives in the cache it hands to generate
(attention keys and values, and on transformers >= 5.27 the recorded recurrent states of linear-attention
and state-space layers). The families below keep state elsewhere or post-process generate's output in a
way the Jacobi result does not fit; each entry says why.
"""

from __future__ import annotations

import contextlib
import inspect
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import torch
import transformers
from packaging.version import Version
from transformers import PretrainedConfig

__all__ = [
    "FALLBACK",
    "FALLBACK_BEFORE",
    "REFUSED",
    "UnsupportedModelError",
    "check_support",
    "fall_back",
    "is_causal",
    "no_cache_message",
    "supported_horizon",
    "window_errors",
]


class UnsupportedModelError(ValueError):
    """A model whose forward or cache cannot verify a window of guesses the way Jacobi decoding needs."""


@contextlib.contextmanager
def window_errors(model: Any, tokens: int) -> Iterator[None]:
    """A failure of the model's own code on a multi-token window becomes one clear error."""
    try:
        yield
    except (RuntimeError, IndexError, AssertionError) as err:
        if tokens == 1:
            raise
        raise UnsupportedModelError(
            f"decoding='jacobi' failed in a {tokens}-token pass of {type(model).__name__} "
            f"({getattr(model.config, 'model_type', '?')}): {type(err).__name__}: {err}. Its forward or its "
            "cache does not take a window of tokens on a warm cache the way Jacobi needs; use "
            "decoding='autoregressive' (horizon=1 also works, without a speed-up)."
        ) from err


REFUSED = {
    "recurrent_gemma": (
        "keeps its recurrent and convolution state inside its modules, not in the cache, so rejected guesses "
        "would stay in that state (a multi-token window on a warm cache computes other logits)"
    ),
    "molmo3": (
        "wraps generate's output in its own class, which rejects the Jacobi statistics (and the stock fields "
        "that a custom decoding loop returns)"
    ),
    "whisper": (
        "post-processes generate's output into segments and timestamps, which a Jacobi result does not carry; "
        "its long-form decoding is not greedy decoding of one block"
    ),
    "voxtral_realtime": (
        "streams its audio through its encoder while it decodes: each step encodes the next slice of audio with "
        "the encoder's own cache and convolution padding cache, state outside the decoder's cache that a window "
        "of guesses would advance and that cannot be taken back"
    ),
    "higgs_audio_v2": (
        "feeds and emits frames of audio codebooks under a delay pattern (input_ids [batch, tokens, codebooks]), "
        "which a window of single-token guesses cannot stand for"
    ),
}

# a step that runs a second decoder to emit a frame of audio codebooks (CSM, Moshi): generate's text step is
# only half of it, so a window of text guesses verified by the backbone is not what greedy decoding does
DEPTH_DECODER = (
    "runs a depth decoder inside every step to emit a frame of audio codebooks, which guessed windows cannot verify"
)

FALLBACK = {
    "zamba": (
        "its Mamba layers hand the cache only the last recurrent state of a multi-token window, not one per "
        "token as transformers' other state-space layers do, so a rejected guess cannot be taken back"
    ),
    "zaya": (
        "its linear-attention layers hand the cache only the last recurrent state of a multi-token window, not "
        "one per token, so a rejected guess cannot be taken back"
    ),
    "xlm": (
        "its cached forward treats a multi-token window on a warm cache differently from one-token steps "
        "(greedy tokens differ from horizon 2 on, measured on transformers 4.57-5.27)"
    ),
    "fsmt": (
        "its cached forward builds no causal mask over the decoder tokens it is given, so the tokens of a "
        "multi-token window see the guesses after them"
    ),
    "prophetnet": (
        "its cached forward accepts one decoder token at a time (it asserts that a window on a warm cache has length 1)"
    ),
    "deepseek_v4": (
        "its compressed attention layers (compressed_sparse_attention, heavily_compressed_attention) give a "
        "multi-token window on a warm cache other logits than one-token steps over the same correct tokens "
        "(0.15 apart in float64 with transformers' own test configuration, 5.27.1), so only one-token passes "
        "reproduce greedy decoding"
    ),
    "axk2": (
        "its sparse-gated indexer picks each query's top-k keys differently for a multi-token window on a warm "
        "cache than for one-token steps over the same correct tokens (logits 0.3-0.5 apart in float64 with "
        "transformers' own test configuration, 5.27.1; greedy tokens differ), so only one-token passes reproduce "
        "greedy decoding"
    ),
    "idefics": (
        "its gated cross-attention to the image is not recomputed consistently for a multi-token window on a warm "
        "cache (logits drift about 2% of their scale), so only one-token passes reproduce greedy decoding"
    ),
}


# families whose multi-token cached forward is wrong only before a transformers release: (first good one, why)
FALLBACK_BEFORE = {
    "git": (
        "5.27",
        "its cached forward builds the mask of a multi-token window on a warm cache wrongly before transformers "
        "5.27 (greedy tokens differ from horizon 4 on, measured on 5.5.4; exact on 5.27)",
    ),
}


def _model_type(model: Any) -> str | None:
    return getattr(getattr(model, "config", None), "model_type", None)


NOT_CAUSAL = (
    "its attention is not causal: changing a later token changed the logits of earlier ones (an encoder used "
    "as a decoder, e.g. a BERT-style *ForCausalLM without is_decoder=True in its config), so a window of guesses "
    "would leak into the positions before them"
)
_CAUSAL = "_pdvla_is_causal"


def _probe_ids(vocab_size: int) -> torch.LongTensor:
    """Two 4-token texts that differ in the last token, from the middle of the vocabulary: the lowest ids are
    often special tokens (Flaubert's 2 is its padding, masked out), which would hide a bidirectional model."""
    if vocab_size < 16:
        return torch.tensor([[1, 2, 3, 4], [1, 2, 3, 5]])
    start = vocab_size // 3
    prefix = [start, start + 1, start + 2]
    return torch.tensor([[*prefix, vocab_size // 2], [*prefix, vocab_size // 2 + 1]])


@torch.no_grad()
def is_causal(model: Any) -> bool:
    """Whether a token's logits ignore every later token, probed once per model and remembered on it.

    Two uncached forwards of a 4-token text that differ in the last token only: a causal model gives the
    first three positions bit-identical logits (masked keys add exact zeros). Composite models (a vision or
    other sub-config) are not probed: some attend bidirectionally over the prompt on purpose (PaliGemma's
    prefix) while their generated tokens stay causal, which a text-only forward cannot tell apart; the
    exactness tests cover them. A model the probe cannot run counts as causal too (nothing learnt).
    """
    known = vars(model).get(_CAUSAL) if hasattr(model, "__dict__") else None
    if known is not None:
        return known
    config = getattr(model, "config", None)
    if any(isinstance(value, PretrainedConfig) for value in vars(config or object()).values()):
        return True
    try:
        device = next(model.parameters()).device
        ids = _probe_ids(int(getattr(config, "vocab_size", 0) or 0)).to(device)
        uncached = {"use_cache": False} if "use_cache" in inspect.signature(model.forward).parameters else {}
        if getattr(model.config, "is_encoder_decoder", False):
            logits = model(input_ids=ids[:, :3], decoder_input_ids=ids, **uncached).logits
        else:
            logits = model(input_ids=ids, **uncached).logits  # Flaubert on 4.57 takes no use_cache
    except Exception:  # noqa: BLE001 - a model that needs more than text to run; see the docstring
        causal = True
    else:
        early = logits[:, :-1].float()
        causal = bool((early[0] - early[1]).abs().max() <= 1e-4 * float(early.abs().max()) + 1e-6)
    if hasattr(model, "__dict__"):
        vars(model)[_CAUSAL] = causal
    return causal


def check_support(model: Any) -> str | None:
    """Raise for a refused family; return why to decode one token per pass (None: full Jacobi)."""
    kind = _model_type(model)
    reason = REFUSED.get(kind) or (DEPTH_DECODER if hasattr(model, "depth_decoder") else None)
    if reason is not None:
        raise ValueError(
            f"decoding='jacobi' does not support {type(model).__name__} ({kind}): it {reason}. "
            "Use decoding='autoregressive'."
        )
    if kind in FALLBACK:
        return FALLBACK[kind]
    if kind in FALLBACK_BEFORE and Version(transformers.__version__) < Version(FALLBACK_BEFORE[kind][0]):
        return FALLBACK_BEFORE[kind][1]
    return None if is_causal(model) else NOT_CAUSAL


def fall_back(reason: str, stats: Any) -> int:
    """One token per pass (plain AR steps: same output, no speed-up), with a RuntimeWarning giving ``reason``."""
    warnings.warn(
        f"{reason}; decoding='jacobi' falls back to one token per pass (plain autoregressive steps, same output, "
        "no speed-up).",
        RuntimeWarning,
        stacklevel=4,
    )
    stats.fell_back_to_autoregressive = True
    return 1


def supported_horizon(model: Any, horizon: int, stats: Any, reason: str | None) -> int:
    """``horizon``, or 1 when ``reason`` (from :func:`check_support`) says the family needs one-token passes."""
    if reason is None or horizon == 1:
        return horizon
    return fall_back(f"{type(model).__name__}: {reason}", stats)


def no_cache_message(model: Any, model_kwargs: dict) -> str:
    """Why there is no cache to decode on: switched off by the caller, a state-space cache this release
    cannot roll back, or a model that keeps none."""
    if model_kwargs.get("use_cache") is False:
        return (
            "decoding='jacobi' needs a KV cache, and this call runs with use_cache=False (passed to generate, or "
            f"the default of {type(model).__name__}'s config or generation config): call generate with use_cache=True"
        )
    if _has_state_space_layers(model):
        return (
            f"{type(model).__name__} keeps the state of its state-space / linear-attention layers in its own cache, "
            "which cannot take back rejected guesses on this transformers release; transformers >= 5.27 records "
            "per-token recurrent states and decoding='jacobi' then rolls them back. Upgrade, or use "
            "decoding='autoregressive'."
        )
    if own := _own_cache_classes(model):
        return (
            f"decoding='jacobi' needs the KV cache generate prepares, but {type(model).__name__} builds its own "
            f"({', '.join(own)}) inside its forward, after generate's preparation, so there is no cache to roll "
            "rejected guesses back on. Use decoding='autoregressive'."
        )
    return (
        f"decoding='jacobi' needs a KV cache it can roll back (a transformers Cache), but {type(model).__name__}'s "
        "generate passes none (its state, if any, lives elsewhere, e.g. an RNN state it cannot take back). Jacobi "
        "decoding cannot verify guesses on this model; use decoding='autoregressive'."
    )


def _own_cache_classes(model: Any) -> list[str]:
    """Cache classes defined in the model's own module (MiniMax's, made in its forward when none is given)."""
    module = sys.modules.get(type(model).__module__)
    base = getattr(transformers, "Cache", None)
    if module is None or base is None:
        return []
    return sorted(
        name
        for name, value in vars(module).items()
        if isinstance(value, type) and issubclass(value, base) and value.__module__ == module.__name__
    )


def _has_state_space_layers(model: Any) -> bool:
    """Mamba or gated-delta-net layers, whose cache before transformers 5.27 is a model-specific one that
    generate builds late and that cannot roll back."""
    if "cache_params" in inspect.signature(model.forward).parameters:
        return True
    if any(name.rsplit(".", 1)[-1] == "A_log" for name, _ in model.named_parameters()):
        return True  # the state decay of Mamba mixers and gated delta-nets, whatever the class is called (Bamba)
    return any(word in type(m).__name__.lower() for m in model.modules() for word in ("mamba", "deltanet"))
