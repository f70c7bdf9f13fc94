"""A small LLaVA-style VLA and the policy adapter that decodes its action chunks with PD-VLA.

``build_small_vla`` assembles a ``LlavaForConditionalGeneration`` (tiny CLIP vision tower, tiny
Llama) from transformers classes, so everything PD-VLA needs -- KV cache, multimodal prefill,
``generate`` -- is stock transformers. ``VLAPolicy`` turns observations into a prompt ending in the
begin-of-action token, generates ``m * D`` action tokens plus the end-of-action token with
``decoding="jacobi"`` (exactly the greedy result) or ``"autoregressive"``, parses the chunk
strictly and unnormalises it. A malformed chunk is never returned as actions: it raises, or, if
asked, is decoded again under the action grammar (see ``predict_action_chunks``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import transformers
from numpy.typing import ArrayLike, NDArray
from packaging.version import Version
from transformers import GenerationConfig, LlavaForConditionalGeneration, PreTrainedTokenizerFast
from transformers.generation.logits_process import LogitsProcessor, LogitsProcessorList

from ..acceptance import Acceptance, BinTolerance, EarlyExit
from ..actions import ActionNormalizer, ActionTokenizer
from ..api import DECODINGS, enable
from ..chunking import ChunkFormat, check_format, parse_chunks
from ..guess_head import GuessHead, GuessHeadError, HeadWithWarmStart
from ..io import atomic_directory
from ..static import compiled_ar_kwargs
from .configuration_vla import VLAConfig
from .processor_vla import Images, VLAProcessor
from .tokenizer_vla import VLATokenIds, build_vla_tokenizer, check_action_vocab, token_ids

__all__ = [
    "ActionGrammar",
    "HEAD_INITS",
    "VLAPolicy",
    "build_small_vla",
    "shifted_chunk",
    "vla_generation_config",
    "warm_start_ids",
]

CONFIG_NAME = "vla_config.json"
NORMALIZER_NAME = "action_normalizer.json"
STATE_NORMALIZER_NAME = "state_normalizer.json"
MALFORMED_POLICIES = ("raise", "constrained")
HEAD_INITS = ("head", "head_warm_start")
_DEFAULT_IDS = VLATokenIds(*range(7))  # the layout build_vla_tokenizer always produces


# --------------------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------------------


def vla_generation_config(config: VLAConfig, ids: VLATokenIds) -> GenerationConfig:
    """Greedy, ``m * D + 1`` new tokens, stop at end-of-action (or a stray ``<eos>``)."""
    return GenerationConfig(
        do_sample=False,
        max_new_tokens=config.n_action_tokens + 1,
        pad_token_id=ids.pad,
        bos_token_id=ids.bos,
        eos_token_id=[ids.end_action, ids.eos],
    )


def ordinal_code(n: int, dim: int, std: float) -> torch.Tensor:
    """``[n, dim]`` rows that vary smoothly with the row index: sines and cosines of the value
    ``i / (n - 1)`` at geometrically spaced frequencies (0.25 to n / 4 cycles over the range),
    scaled to an element standard deviation of ``std``."""
    value = torch.linspace(0.0, 1.0, n, dtype=torch.float64)[:, None]
    freqs = torch.logspace(math.log10(0.25), math.log10(max(n / 4, 0.5)), (dim + 1) // 2, dtype=torch.float64)
    angles = 2 * math.pi * value * freqs[None]
    code = torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)[:, :dim]
    return (code * std * math.sqrt(2.0)).float()


def _ordinal_init(model: LlavaForConditionalGeneration, config: VLAConfig, ids: VLATokenIds) -> None:
    """Smooth codes for the state numbers' and action bins' embeddings and the action rows of the LM head."""
    embed = model.get_input_embeddings().weight
    head = model.get_output_embeddings().weight
    std = config.initializer_range
    first_number = max(dataclasses.astuple(ids)) + 1  # build_vla_tokenizer puts "0", "1", ... right after
    first_action = config.vocab_size - config.n_bins
    with torch.no_grad():
        embed[first_number : first_number + config.state_bins] = ordinal_code(config.state_bins, embed.shape[1], std)
        embed[first_action:] = ordinal_code(config.n_bins, embed.shape[1], std)
        head[first_action:] = ordinal_code(config.n_bins, head.shape[1], std)


def _text_config(config: VLAConfig, token_kwargs: dict[str, int]) -> transformers.PretrainedConfig:
    """The language model's config: Llama, or Qwen3.5's hybrid with the same widths (its linear-attention
    layers get as many heads as its attention layers, and a 4-tap causal convolution; transformers >= 5.27)."""
    sizes = dict(
        vocab_size=config.vocab_size,
        hidden_size=config.text_hidden_size,
        intermediate_size=config.text_intermediate_size,
        num_hidden_layers=config.text_layers,
        num_attention_heads=config.text_heads,
        num_key_value_heads=config.text_kv_heads,
        max_position_embeddings=config.max_position_embeddings,
        initializer_range=config.initializer_range,
        tie_word_embeddings=False,
        **token_kwargs,
    )
    if config.text_backbone == "llama":
        return transformers.LlamaConfig(**sizes)
    if Version(transformers.__version__) < Version("5.27"):
        raise ValueError(
            f"text_backbone='qwen3_5' needs transformers >= 5.27 (this is {transformers.__version__}): older releases "
            "cannot roll its recurrent state back (Jacobi would go one token per pass), and 5.5 saves a LLaVA with a "
            "Qwen3.5 language model under weight names it does not load back. Upgrade, or use text_backbone='llama'."
        )
    head_dim = config.text_hidden_size // config.text_heads
    return transformers.Qwen3_5TextConfig(
        **sizes,
        head_dim=head_dim,
        linear_num_value_heads=config.text_heads,
        linear_num_key_heads=config.text_kv_heads,
        linear_key_head_dim=head_dim,
        linear_value_head_dim=head_dim,
        linear_conv_kernel_dim=4,
        full_attention_interval=2,
    )


def build_small_vla(config: VLAConfig, ids: VLATokenIds | None = None) -> LlavaForConditionalGeneration:
    """A randomly initialised LLaVA (CLIP vision tower + Llama or Qwen3.5) sized by ``config``, in eval mode.

    Initialisation is seeded by ``config.seed`` without touching the global RNG. ``ids`` are the
    tokenizer's special ids (default: the fixed layout of ``build_vla_tokenizer``).
    """
    if config.vocab_size is None:
        raise ValueError("config.vocab_size is unset: build the tokenizer first (VLAPolicy.create does both)")
    ids = ids or _DEFAULT_IDS
    vision = transformers.CLIPVisionConfig(
        hidden_size=config.vision_hidden_size,
        intermediate_size=config.vision_intermediate_size,
        num_hidden_layers=config.vision_layers,
        num_attention_heads=config.vision_heads,
        image_size=config.image_size,
        patch_size=config.patch_size,
        projection_dim=config.vision_hidden_size,
    )
    token_kwargs = {"pad_token_id": ids.pad, "bos_token_id": ids.bos, "eos_token_id": ids.end_action}
    text = _text_config(config, token_kwargs)
    llava = transformers.LlavaConfig(
        vision_config=vision,
        text_config=text,
        image_token_index=ids.image,
        image_seq_length=config.image_tokens_per_image,
        vision_feature_layer=-1,
        vision_feature_select_strategy="default",
        tie_word_embeddings=False,
    )
    for name, value in token_kwargs.items():  # 4.57 reads these from the top level, 5.x from text_config
        if not isinstance(getattr(type(llava), name, None), property):
            setattr(llava, name, value)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = LlavaForConditionalGeneration(llava)
    if config.ordinal_embeddings:
        _ordinal_init(model, config, ids)
    model.generation_config = vla_generation_config(config, ids)
    return model.eval()


class ActionGrammar(LogitsProcessor):
    """Only action ids at the ``m * D`` positions after the prompt, then only the end-of-action id.

    Greedy decoding under this mask always yields a well-formed chunk; it is the documented fallback
    for a model that emits a malformed one. It depends on the position only, so Jacobi decoding
    applies it per window position and stays exact.
    """

    def __init__(self, prompt_length: int, fmt: ChunkFormat, tokenizer: ActionTokenizer) -> None:
        self.prompt_length = int(prompt_length)
        self.fmt = fmt
        self.first_action_id = tokenizer.first_action_id
        self.vocab_size = tokenizer.vocab_size

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        position = input_ids.shape[1] - self.prompt_length
        allowed = torch.zeros(scores.shape[-1], dtype=torch.bool, device=scores.device)
        if position < self.fmt.n_action_tokens:
            allowed[self.first_action_id : self.vocab_size] = True
        else:
            allowed[self.fmt.end_token_id] = True
        return scores.masked_fill(~allowed, float("-inf"))

    def process_window(self, window_ids: torch.LongTensor, scores: torch.FloatTensor, base: int) -> torch.FloatTensor:
        """Scores ``[B, r, V]`` of a Jacobi window whose position i follows ``base + i`` ids, in one masked fill."""
        position = base - self.prompt_length + torch.arange(scores.shape[1], device=scores.device)
        vocab = torch.arange(scores.shape[-1], device=scores.device)
        action = (vocab >= self.first_action_id) & (vocab < self.vocab_size)
        allowed = torch.where((position < self.fmt.n_action_tokens)[:, None], action, vocab == self.fmt.end_token_id)
        return scores.masked_fill(~allowed, float("-inf"))


# --------------------------------------------------------------------------------------------------
# policy
# --------------------------------------------------------------------------------------------------


def warm_start_ids(action_ids: ArrayLike, chunk_size: int, end_token_id: int) -> NDArray[np.int64]:
    """Jacobi guesses ``[B, m * D + 1]`` from the action tokens ``[B, k, D]`` of a previous chunk's tail.

    Missing steps repeat the last given action ("keep doing the last thing"), steps beyond ``m`` are
    dropped, and the end token closes the guess.
    """
    ids = np.asarray(action_ids, dtype=np.int64)
    if ids.ndim != 3 or ids.shape[1] == 0:
        raise ValueError(f"warm-start actions must have shape [B, k>=1, D], got {ids.shape}")
    steps = ids[:, :chunk_size]
    padded = np.concatenate([steps, np.repeat(steps[:, -1:], chunk_size - steps.shape[1], axis=1)], axis=1)
    end = np.full((ids.shape[0], 1), end_token_id, dtype=np.int64)
    return np.concatenate([padded.reshape(ids.shape[0], -1), end], axis=1)


def shifted_chunk(previous: ArrayLike, executed: int, extrapolate: bool = False) -> NDArray[np.float64]:
    """A warm start ``[B, m, D]`` from the previous chunk ``[B, m, D]`` after ``executed`` of its steps ran.

    Its unexecuted steps come first (they were planned for exactly these times); the new steps hold
    its last action or, with ``extrapolate``, continue its last motion linearly (smooth trajectories).
    """
    previous = np.asarray(previous, dtype=np.float64)
    if previous.ndim != 3 or previous.shape[1] == 0:
        raise ValueError(f"the previous chunk must have shape [B, m>=1, D], got {previous.shape}")
    m = previous.shape[1]
    if not 0 <= executed <= m:
        raise ValueError(f"executed must be within 0..{m} (the chunk's steps), got {executed}")
    tail = previous[:, executed:]
    velocity = previous[:, -1:] - previous[:, -2:-1] if extrapolate and m > 1 else np.zeros_like(previous[:, -1:])
    steps = previous[:, -1:] + velocity * np.arange(1, executed + 1)[None, :, None]
    return np.concatenate([tail, steps], axis=1)


class _ForwardClock:
    """Counts the model's forward calls and notes when the first one (the prefill) started and returned.

    ``once``: the hook removes itself after the prefill, so that no hook sits on a forward that
    transformers compiles for the decoding steps (passes are then counted from the output).
    """

    def __init__(self, model: torch.nn.Module, once: bool = False) -> None:
        self.model = model
        self.once = once
        self.calls = 0
        self.start = self.first_start = self.first_end = self.end = 0.0

    def _pre_hook(self, *_: Any) -> None:
        if self.calls == 0 and not self.first_start:
            self.first_start = time.perf_counter()
            if self.once:
                self._pre_handle.remove()

    def _hook(self, *_: Any) -> None:
        self.calls += 1
        if self.calls == 1:
            self.first_end = time.perf_counter()
            if self.once:
                self._handle.remove()

    def __enter__(self) -> _ForwardClock:
        self._handle = self.model.register_forward_hook(self._hook)
        self._pre_handle = self.model.register_forward_pre_hook(self._pre_hook)
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.end = time.perf_counter()
        self._handle.remove()
        self._pre_handle.remove()


def _counters(jacobi: Any, passes: int) -> dict[str, Any]:
    """Jacobi's per-block counters, or their autoregressive equivalent (one token per pass)."""
    if jacobi is None:
        return {"horizon": 1, "iterations": [passes], "fixed_tokens": 0, "accepted_per_iteration": [1] * passes}
    return {
        "horizon": jacobi.horizon,
        "iterations": list(jacobi.iterations),
        "fixed_tokens": jacobi.fixed_tokens,
        "accepted_per_iteration": list(jacobi.accepted_per_iteration),
        "tokens_fed": jacobi.tokens_fed,
        "per_row": jacobi.per_row,
        "widths": list(jacobi.widths),
    }


def _holds_ids(warm_start: Any) -> bool:
    """Whether a warm start is token ids (guesses per position) rather than actions."""
    if isinstance(warm_start, torch.Tensor):
        return not warm_start.dtype.is_floating_point
    return np.asarray(warm_start).dtype.kind in "iu"


def _select(value: Any, rows: list[int]) -> Any:
    """Rows of a per-sample tensor (or the value itself when it is shared by the batch)."""
    if isinstance(value, torch.Tensor) and value.dim() >= 1 and value.shape[0] > 1:
        return value[rows]
    if isinstance(value, HeadWithWarmStart) and value.tokens is not None:
        return value.head.with_warm_start(_select(value.tokens, rows), value.overlap)
    return value


class VLAPolicy:
    """Model + tokenizer + action/state discretisation + chunk format: observations in, action chunks out."""

    def __init__(
        self,
        model: LlavaForConditionalGeneration,
        tokenizer: PreTrainedTokenizerFast,
        config: VLAConfig,
        normalizer: ActionNormalizer,
        state_normalizer: ActionNormalizer | None = None,
    ) -> None:
        check_action_vocab(tokenizer, config.n_bins)
        rows = model.get_output_embeddings().weight.shape[0]
        if config.vocab_size != len(tokenizer) or rows != len(tokenizer):
            raise ValueError(
                f"vocabulary sizes differ: config {config.vocab_size}, tokenizer {len(tokenizer)}, LM head {rows}"
            )
        if normalizer.action_dim != config.action_dim:
            raise ValueError(f"normalizer has {normalizer.action_dim} dims, config.action_dim={config.action_dim}")
        self.config = config
        self.tokenizer = tokenizer
        self.normalizer = normalizer
        self.state_normalizer = state_normalizer
        self.processor = VLAProcessor(tokenizer, config, state_normalizer)
        self.ids = self.processor.ids
        self.action_tokenizer = ActionTokenizer(config.vocab_size, config.n_bins, config.action_low, config.action_high)
        self.chunk_format = ChunkFormat(
            config.chunk_size, config.action_dim, self.ids.begin_action, self.ids.end_action
        )
        check_format(self.chunk_format, self.action_tokenizer)
        self._zero_ids = self._zero_action_ids() if config.zero_bin else None
        self.model = enable(model).eval()
        self.guess_head: GuessHead | None = None
        self._call_configs: dict[bool, GenerationConfig] = {}

    def attach_guess_head(self, head: GuessHead | None) -> VLAPolicy:
        """Use ``head`` for ``init="head"`` (None detaches it); warns when it was trained on other weights."""
        if head is not None:
            head.check_model(self.model)
            n_tokens = self.chunk_format.n_action_tokens + 1
            if head.config.length != n_tokens:
                raise GuessHeadError(
                    f"the guess head predicts {head.config.length} tokens but this policy's chunk has {n_tokens}: "
                    "it was trained for another chunk size; train one for this policy (pdvla sim train-guess)"
                )
            if not head.matches(self.model):
                warnings.warn(
                    "the guess head was trained on other weights than this policy's: its guesses stay safe "
                    "(the output is still the greedy one) but may need more passes; retrain it",
                    RuntimeWarning,
                    stacklevel=2,
                )
            head = head.to(self.device).eval()
        self.guess_head = head
        return self

    @classmethod
    def create(
        cls,
        config: VLAConfig,
        normalizer: ActionNormalizer,
        state_normalizer: ActionNormalizer | None = None,
        texts: Sequence[str] = (),
        pad_to_multiple_of: int | None = None,
    ) -> VLAPolicy:
        """A fresh (untrained) policy: tokenizer from ``texts`` (the instructions), then a matching model."""
        tokenizer = build_vla_tokenizer(
            texts,
            template=config.prompt_template,
            state_bins=config.state_bins,
            n_bins=config.n_bins,
            pad_to_multiple_of=pad_to_multiple_of,
        )
        config = config.replace(vocab_size=len(tokenizer))
        return cls(build_small_vla(config, token_ids(tokenizer)), tokenizer, config, normalizer, state_normalizer)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def to(self, *args: Any, **kwargs: Any) -> VLAPolicy:
        self.model.to(*args, **kwargs)
        if self.guess_head is not None:
            self.guess_head.to(self.device)
        return self

    # ---------------------------------------------------------------- actions <-> tokens

    def encode_actions(self, actions: ArrayLike) -> NDArray[np.int64]:
        """Action token ids (same shape) for raw actions ``[..., D]``: normalise, then bin."""
        return self.action_tokenizer.encode(self.normalizer.normalize(actions))

    def chunk_labels(self, actions: ArrayLike) -> NDArray[np.int64]:
        """Training targets ``[..., m * D + 1]``: the action tokens of chunks ``[..., m, D]`` and the end token."""
        ids = self.encode_actions(actions)
        body = ids.reshape(*ids.shape[:-2], self.chunk_format.n_action_tokens)
        end = np.full((*body.shape[:-1], 1), self.chunk_format.end_token_id, dtype=np.int64)
        return np.concatenate([body, end], axis=-1)

    def _zero_action_ids(self) -> NDArray[np.int64]:
        """Per dimension, the id whose bin holds the raw action 0, or -1 where 0 is outside the range."""
        zero = np.zeros(self.config.action_dim)
        normalized = self.normalizer.normalize(zero)
        inside = np.isclose(self.normalizer.unnormalize(normalized), 0.0, atol=1e-12)
        inside &= (normalized >= self.config.action_low) & (normalized <= self.config.action_high)
        return np.where(inside, self.action_tokenizer.encode(normalized), -1)

    def decode_tokens(self, ids: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str | None]]:
        """Raw actions ``[B, m, D]`` (NaN in malformed rows), validity per row, and the reasons."""
        ids = np.asarray(ids, dtype=np.int64)
        parsed = parse_chunks(ids, self.action_tokenizer, self.chunk_format, strict=False, pad_token_id=self.ids.pad)
        actions = self.normalizer.unnormalize(parsed.actions)
        if self._zero_ids is not None:
            n = self.chunk_format.n_action_tokens
            body = np.full((ids.shape[0], n), -1, dtype=np.int64)  # a malformed row may be short
            body[:, : min(n, ids.shape[1])] = ids[:, :n]
            body = body.reshape(actions.shape)
            actions = np.where(parsed.valid[:, None, None] & (body == self._zero_ids), 0.0, actions)
        return actions, parsed.valid, parsed.errors

    # ---------------------------------------------------------------- decoding

    def _init_spec(self, init: Any, warm_start: Any, batch_size: int) -> Any:
        """What ``generate(init=...)`` gets: the guess head, a warm start as guesses per position, else ``init``.

        ``init="head_warm_start"``: the warm start's steps (the previous chunk's unexecuted actions) for
        the overlap, the head for the steps after it.
        """
        if isinstance(init, str) and init in HEAD_INITS:
            if self.guess_head is None:
                raise ValueError(
                    f"init={init!r} needs a guess head: train one (pdvla sim train-guess) and load it with "
                    "the policy, or call policy.attach_guess_head(GuessHead.load(folder))"
                )
            if self.guess_head.token_ids.device != self.device:
                self.guess_head.to(self.device)
            if init == "head" or warm_start is None:
                return self.guess_head
            tokens = self._warm_tokens(warm_start, batch_size)
            given = _holds_ids(warm_start)
            steps = min(np.asarray(warm_start).shape[-2], self.config.chunk_size) if not given else 0
            return self.guess_head.with_warm_start(tokens, tokens.shape[1] if given else steps * self.config.action_dim)
        if warm_start is None:
            return init
        return self._warm_tokens(warm_start, batch_size)

    def _warm_tokens(self, warm_start: Any, batch_size: int) -> torch.LongTensor:
        """A warm start as guesses per generated position: token ids as given, actions binned."""
        if _holds_ids(warm_start):
            return torch.as_tensor(warm_start).long()
        arr = np.asarray(warm_start).astype(np.float64)
        arr = arr[None] if arr.ndim == 2 else arr
        if arr.ndim != 3 or arr.shape[0] not in (1, batch_size) or arr.shape[2] != self.config.action_dim:
            raise ValueError(f"warm_start actions must be [k, D] or [B, k, D] with D={self.config.action_dim}")
        guess = warm_start_ids(self.encode_actions(arr), self.config.chunk_size, self.chunk_format.end_token_id)
        return torch.as_tensor(guess, dtype=torch.long)

    def generate_tokens(
        self,
        batch: dict[str, torch.Tensor],
        *,
        decoding: str = "jacobi",
        horizon: int | str | None = None,
        init: Any = "random",
        seed: int | None = 0,
        constrained: bool = False,
        refine: Any = None,
        compile: bool = False,
        per_row: bool = True,
        acceptance: Any = None,
    ) -> tuple[torch.LongTensor, dict[str, Any]]:
        """Generated ids ``[B, <= m * D + 1]`` for a processor batch, with decoding counters and timings.

        ``horizon``, ``init`` and ``seed`` only steer Jacobi's speed, never its output; autoregressive
        decoding ignores them. ``compile``: Jacobi's fixed-shape compiled path (``static``), or for
        autoregressive decoding transformers' static cache with a compiled forward.
        """
        if decoding not in DECODINGS:
            raise ValueError(f"unknown decoding {decoding!r}: use one of {DECODINGS}")
        device, dtype = self.device, next(self.model.parameters()).dtype
        inputs = {
            "input_ids": batch["input_ids"].to(device),
            "attention_mask": batch["attention_mask"].to(device),
            "pixel_values": batch["pixel_values"].to(device=device, dtype=dtype),
        }
        prompt_length = inputs["input_ids"].shape[1]
        compiled_ar = decoding == "autoregressive" and compile
        options: dict[str, Any] = {"generation_config": self.call_generation_config(compiled_ar)}
        if constrained:
            grammar = ActionGrammar(prompt_length, self.chunk_format, self.action_tokenizer)
            options["logits_processor"] = LogitsProcessorList([grammar])
        if decoding == "jacobi":
            action_ids = torch.as_tensor(self.action_tokenizer.action_token_ids)
            options.update(horizon=horizon, init=init, init_token_ids=action_ids, seed=seed)
            if refine is not None:
                options["refine"] = refine
            options["compile"] = compile
            options["per_row"] = per_row
            if acceptance is not None:
                options["acceptance"] = acceptance
        with torch.no_grad(), _ForwardClock(self.model, once=True) as clock:
            out = self.model.generate(**inputs, decoding=decoding, **options)
        new = out.sequences[:, prompt_length:]
        jacobi = getattr(out, "jacobi", None)
        passes = jacobi.forward_passes if jacobi is not None else int(new.shape[1]) - 1  # AR: all tokens but the last
        stats = {
            "decoding": decoding,
            "batch_size": int(new.shape[0]),
            "new_tokens": int(new.shape[1]),
            "forward_passes": passes,
            "compiled": compile,
            **_counters(jacobi, passes),
            "prepare_time_s": clock.first_start - clock.start,  # generate's set-up and ours, before the prefill
            "prefill_time_s": clock.first_end - clock.start,
            "decode_time_s": clock.end - clock.first_end,
            "constrained": constrained,
        }
        return new, stats

    def call_generation_config(self, compiled_ar: bool = False) -> GenerationConfig:
        """The generation config of every chunk's generate call, built once per policy (``compiled_ar``:
        transformers' static cache and compiled forward). Given none, generate re-derives one per call and
        checks the model config for stray generation settings by building a fresh default config, about
        4.5 ms a call here: a fixed cost of every decoder."""
        if compiled_ar not in self._call_configs:
            config = GenerationConfig.from_dict(self.model.generation_config.to_dict())
            config.update(do_sample=False, return_dict_in_generate=True)
            config.max_new_tokens = self.chunk_format.n_action_tokens + 1
            if compiled_ar:
                config.update(**compiled_ar_kwargs(self.device))
            self._call_configs[compiled_ar] = config
        return self._call_configs[compiled_ar]

    def acceptance_rule(self, bin_tolerance: int = 0, early_exit: int | None = None) -> Acceptance | None:
        """The opt-in approximate rule for these settings (None: exact decoding): action tokens accepted within
        ``bin_tolerance`` bins of the model's choice (``BinTolerance``), or blocks ended at the first pass that
        changes fewer than ``early_exit`` tokens (``EarlyExit``). One at a time."""
        if bin_tolerance and early_exit is not None:
            raise ValueError("choose one approximate rule: bin_tolerance or early_exit, not both")
        if early_exit is not None:
            return EarlyExit(early_exit)
        if bin_tolerance:
            vocab = int(self.model.get_output_embeddings().weight.shape[0])
            return BinTolerance(self.action_tokenizer.action_token_ids, bin_tolerance, vocab)
        return None

    def predict_action_chunks(
        self,
        images: Sequence[Images],
        instructions: Sequence[str] | str,
        states: ArrayLike | None = None,
        *,
        decoding: str = "jacobi",
        horizon: int | str | None = None,
        init: Any = "random",
        warm_start: Any = None,
        seed: int | None = 0,
        constrained: bool = False,
        on_malformed: str = "raise",
        refine: Any = None,
        compile: bool = False,
        per_row: bool = True,
        acceptance: Any = None,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Action chunks ``[B, m, D]`` (raw units) for a batch of observations, and decoding stats.

        decoding: "jacobi" (PD-VLA; same chunk as greedy AR) or "autoregressive". horizon: Jacobi block
        size (default: all ``m * D + 1`` tokens). init: "random" (random action tokens, the paper),
        "pad", "repeat", guesses per position, "head" (the attached guess head, ``attach_guess_head``)
        or "head_warm_start" (``warm_start``'s steps for the overlap, the head for the rest).
        warm_start: the previous chunk's unexecuted actions ``[B, k, D]`` (raw units) as Jacobi's
        initial guess; overrides ``init`` unless that is a head init. refine: a
        ``guesses.Refiner`` for the open guesses between Jacobi passes. constrained: mask the
        logits to the action grammar (always well-formed). on_malformed: "raise" raises
        ``MalformedChunkError`` naming the row; "constrained" decodes the malformed rows again with the
        grammar mask and lists them in ``stats["fallback_rows"]``. Falling back to plain AR would not
        help: Jacobi's output *is* the AR output, so AR would return the same malformed chunk.
        compile: the compiled static-cache path (Jacobi: ``static``; AR: transformers' own recipe).
        per_row: in a batch, each row commits its own accepted prefix (``rows``); False commits what
        every row agrees on. horizon="auto" picks each pass's window from the measured pass cost.
        acceptance: an approximate rule (:meth:`relaxed_acceptance`); None decodes exactly.

        stats: forward passes after the prefill, iterations per block, fixed tokens, token ids, and the
        seconds spent preprocessing, in the prefill, decoding and detokenising; ``tokens_per_s`` counts
        generated tokens over prefill + decode + detokenise.
        """
        if on_malformed not in MALFORMED_POLICIES:
            raise ValueError(f"on_malformed must be one of {MALFORMED_POLICIES}, got {on_malformed!r}")
        start = time.perf_counter()
        batch = self.processor(images, instructions, states)
        prepared = time.perf_counter()
        spec = self._init_spec(init, warm_start, len(images))
        options = {"horizon": horizon, "init": spec, "seed": seed, "refine": refine, "compile": compile}
        options["per_row"], options["acceptance"] = per_row, acceptance
        decode = self._decoder(batch, decoding=decoding, **options)
        # an approximate rule decodes under the action grammar from the start: a relaxed token can push the
        # policy off its grammar (17-24% of SO-101's chunks in the pilot), and each such chunk costs a re-decode
        ids, stats = decode(list(range(len(images))), constrained or acceptance is not None)
        stats["approximate"] = acceptance is not None
        detokenize_start = time.perf_counter()
        actions, valid, _ = self.decode_tokens(ids.cpu().numpy())
        stats["fallback_rows"] = []
        if not valid.all():
            actions, stats = self._handle_malformed(ids, actions, valid, stats, decode, on_malformed)
        end = time.perf_counter()
        stats["preprocess_time_s"] = prepared - start
        stats["detokenize_time_s"] = end - detokenize_start
        timed = stats["prefill_time_s"] + stats["decode_time_s"] + stats["detokenize_time_s"]
        stats["total_time_s"] = end - start
        stats["tokens_per_s"] = stats["batch_size"] * stats["new_tokens"] / max(timed, 1e-12)
        return actions, stats

    def _decoder(self, batch: dict[str, torch.Tensor], **options: Any) -> Callable[..., Any]:
        """``decode(rows, constrained, redecode=False)``: generate for a subset of the batch's rows (``redecode``:
        the exact re-decode of malformed rows, without an approximate rule)."""
        per_row = {k: v for k, v in batch.items() if k != "pixel_values"}
        pixels = batch["pixel_values"].view(
            len(batch["input_ids"]), self.config.num_images, *batch["pixel_values"].shape[1:]
        )

        def decode(rows: list[int], constrained: bool, redecode: bool = False) -> tuple[torch.LongTensor, dict]:
            sub = {k: v[rows] for k, v in per_row.items()}
            sub["pixel_values"] = pixels[rows].flatten(0, 1)
            init = _select(options["init"], rows) if len(rows) < len(batch["input_ids"]) else options["init"]
            # the grammar's re-decode is exact: an approximate rule may keep guesses the grammar masks off
            acceptance = None if redecode else options.get("acceptance")
            ids, stats = self.generate_tokens(
                sub, **{**options, "init": init, "acceptance": acceptance}, constrained=constrained
            )
            stats["token_ids"] = ids.cpu().numpy()
            return ids, stats

        return decode

    def _handle_malformed(
        self,
        ids: torch.LongTensor,
        actions: NDArray[np.float64],
        valid: NDArray[np.bool_],
        stats: dict[str, Any],
        decode: Callable[..., Any],
        on_malformed: str,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        if on_malformed == "raise" or (stats["constrained"] and not stats["approximate"]):  # the grammar failed
            parse_chunks(ids.cpu().numpy(), self.action_tokenizer, self.chunk_format, pad_token_id=self.ids.pad)
        rows = [int(r) for r in np.flatnonzero(~valid)]
        _, retry = decode(rows, True, redecode=True)
        fixed, fixed_valid, errors = self.decode_tokens(retry["token_ids"])
        if not fixed_valid.all():  # pragma: no cover - the grammar makes this impossible
            raise RuntimeError(f"constrained decoding still produced malformed chunks: {errors}")
        actions = actions.copy()
        actions[rows] = fixed
        stats["fallback_rows"] = rows
        stats["fallback_token_ids"] = retry["token_ids"]
        stats["fallback_forward_passes"] = retry["forward_passes"]
        for key in ("prepare_time_s", "prefill_time_s", "decode_time_s"):
            stats[key] += retry[key]
        return actions, stats

    def predict_action_chunk(
        self,
        images: Images,
        instruction: str,
        state: ArrayLike | None = None,
        *,
        warm_start: Any = None,
        **options: Any,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """One observation: actions ``[m, D]`` and stats (options as in ``predict_action_chunks``)."""
        if warm_start is not None and not isinstance(warm_start, torch.Tensor):
            arr = np.asarray(warm_start)
            warm_start = arr[None] if arr.ndim == (1 if arr.dtype.kind in "iu" else 2) else arr
        states = None if state is None else np.asarray(state, dtype=np.float64)[None]
        actions, stats = self.predict_action_chunks([images], [instruction], states, warm_start=warm_start, **options)
        return actions[0], stats

    # ---------------------------------------------------------------- persistence

    def save_assets(self, folder: str | os.PathLike[str]) -> None:
        """Everything but the weights: tokenizer, VLA config, normaliser statistics."""
        folder = Path(folder)
        self.tokenizer.save_pretrained(folder)
        (folder / CONFIG_NAME).write_text(self.config.to_json(), encoding="utf-8")
        self.normalizer.save(folder / NORMALIZER_NAME)
        if self.state_normalizer is not None:
            self.state_normalizer.save(folder / STATE_NORMALIZER_NAME)

    def save_pretrained(self, folder: str | os.PathLike[str]) -> None:
        """Weights (safetensors), generation config, tokenizer, normalisers and VLA config, written atomically."""
        with atomic_directory(folder) as tmp:
            self.model.save_pretrained(tmp)
            self.save_assets(tmp)
            if self.guess_head is not None:
                self.guess_head.save(tmp)

    @staticmethod
    def load_assets(
        folder: str | os.PathLike[str],
    ) -> tuple[PreTrainedTokenizerFast, VLAConfig, ActionNormalizer, ActionNormalizer | None]:
        folder = Path(folder)
        tokenizer = PreTrainedTokenizerFast.from_pretrained(str(folder), local_files_only=True)
        config = VLAConfig.from_json((folder / CONFIG_NAME).read_text(encoding="utf-8"))
        normalizer = ActionNormalizer.load(folder / NORMALIZER_NAME)
        state_path = folder / STATE_NORMALIZER_NAME
        return tokenizer, config, normalizer, ActionNormalizer.load(state_path) if state_path.exists() else None

    @classmethod
    def from_pretrained(
        cls, folder: str | os.PathLike[str], device: str | torch.device | None = None, dtype: torch.dtype | None = None
    ) -> VLAPolicy:
        """Load a policy written by ``save_pretrained`` (local folder only, nothing from the Hub)."""
        tokenizer, config, normalizer, state_normalizer = cls.load_assets(folder)
        kwargs = {} if dtype is None else {"dtype": dtype}
        model, info = LlavaForConditionalGeneration.from_pretrained(
            str(folder), local_files_only=True, output_loading_info=True, **kwargs
        )
        missing = sorted(info.get("missing_keys") or ())
        if missing:  # a model with freshly initialised weights would decode confidently wrong actions
            raise ValueError(
                f"{folder}: {len(missing)} weights of the policy did not load from model.safetensors (e.g. "
                f"{missing[0]!r}), so they would be random. The file does not match this transformers release "
                f"({transformers.__version__}) or was not written by VLAPolicy.save_pretrained; save it again with "
                "the release that trained it."
            )
        policy = cls(model, tokenizer, config, normalizer, state_normalizer)
        policy = policy.to(device) if device is not None else policy
        return policy.load_guess_head(folder) if GuessHead.exists(folder) else policy

    def load_guess_head(self, folder: str | os.PathLike[str]) -> VLAPolicy:
        """Attach the guess head saved in ``folder`` (``guess_head.json`` + ``guess_head.safetensors``)."""
        return self.attach_guess_head(GuessHead.load(folder, device=self.device))
