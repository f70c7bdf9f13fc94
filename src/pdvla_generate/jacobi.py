"""Exact Jacobi (PD-VLA) decoding behind transformers' ``custom_generate`` hook.

generate prepares everything (generation config, cache, multimodal encoding, logits processors,
stopping criteria) and calls :func:`jacobi_generate`, which prefills the prompt as the release's
own greedy loop does and runs the shared fixed-point loop (``fixed_point.solve_blocks``) with the
model's forward as the block model.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch
from transformers.generation.logits_process import LogitsProcessorList
from transformers.generation.stopping_criteria import StoppingCriteriaList

from .acceptance import Acceptance, check_acceptance
from .cache import cache_length, mark_cross_attention, prepare_for_rollback, rollback
from .compat import cache_key, extend_kwargs, output_cache, prefill, window_inputs
from .fixed_point import Output, accepted_length, emit_first, solve_blocks
from .guesses import InitialGuess, InitSpec, PrefillGuess, Refiner, make_initial_guess, prefill_hidden
from .rows import RowForward, per_row_reason, row_family_reason, solve_rows
from .sampling import add_sampling_noise
from .static import (
    CompileSpec,
    StaticBlocks,
    check_filled,
    check_static,
    compile_options,
    compiled_ar_config,
    compiled_forward,
    pass_widths,
    static_cache,
    static_failures,
)
from .static_rows import StaticRows
from .stats import JacobiDecoderOnlyOutput, JacobiEncoderDecoderOutput, JacobiStats, output_class, remember
from .support import check_support, fall_back, no_cache_message, supported_horizon, window_errors
from .width import PassCost, WidthPolicy, known_policy, width_policy

__all__ = [
    "jacobi_generate",
    "accepted_length",
    "check_horizon",
    "check_generation_config",
    "check_refine",
    "decode_blocks",
    "finish",
    "JACOBI_KWARGS",
    "JacobiOptions",
    "rollback_horizon",
]


def check_horizon(horizon: Any, max_new_tokens: int) -> int:
    """The block size: all new tokens by default and for ``"auto"`` (whose passes pick their own width)."""
    if horizon is None or horizon == AUTO:
        return max(1, max_new_tokens)
    if isinstance(horizon, bool) or not isinstance(horizon, int):
        raise ValueError(f"horizon must be a positive integer (the Jacobi block size) or {AUTO!r}, got {horizon!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 (the Jacobi block size), got {horizon}; use 1 for plain AR steps")
    return horizon


def check_generation_config(generation_config: Any) -> None:
    """Reject settings that Jacobi decoding cannot reproduce exactly (sampling it can: see ``sampling``)."""
    if getattr(generation_config, "num_beams", 1) not in (None, 1):
        raise ValueError(
            f"decoding='jacobi' reproduces greedy search; num_beams={generation_config.num_beams} is beam search. "
            "Set num_beams=1 or use decoding='autoregressive'."
        )
    if getattr(generation_config, "prompt_lookup_num_tokens", None) is not None:
        raise ValueError(
            "prompt lookup decoding and decoding='jacobi' are two different decoders; drop "
            "prompt_lookup_num_tokens or use decoding='autoregressive'."
        )
    if getattr(generation_config, "num_return_sequences", 1) not in (None, 1):
        raise ValueError("greedy decoding returns one sequence per prompt: set num_return_sequences=1")
    asked = [name for name in ("output_attentions", "output_hidden_states") if getattr(generation_config, name, False)]
    if asked and generation_config.return_dict_in_generate:
        raise ValueError(
            f"decoding='jacobi' returns sequences, scores and logits, not {' or '.join(asked)}: its passes compute "
            "them over guesses and rolled-back positions, not one step per token as greedy does. Drop "
            f"{', '.join(asked)}, or use decoding='autoregressive' (the same tokens, with them)."
        )


def check_refine(refine: Any) -> None:
    """``refine`` is a Refiner object; the policy config's names ("ngram", ...) are not accepted here."""
    if refine is None or callable(refine):
        return
    hint = ""
    if isinstance(refine, str):
        hint = (
            f" The name {refine!r} is the LeRobot policy config's spelling (PDVLAConfig.refine); in generate pass "
            "an object, e.g. pool = pg.NgramPool() kept across calls (pool.observe(tokens) after each chunk) and "
            "refine=pool, or pg.StepExtrapolation(...)."
        )
    raise TypeError(f"refine must be a Refiner (a callable such as pg.NgramPool()), got {refine!r}.{hint}")


@dataclass
class JacobiOptions:
    """The keywords Jacobi decoding adds to generate (see :func:`jacobi_generate`); only ``acceptance`` (opt-in,
    approximate) changes the output."""

    horizon: int | None = None
    init: InitSpec = "random"
    init_token_ids: Sequence[int] | torch.Tensor | None = None
    seed: int | None = None
    generator: torch.Generator | None = None
    refine: Refiner | None = None
    compile: CompileSpec = False
    per_row: bool = True
    acceptance: Acceptance | None = None

    def __post_init__(self) -> None:
        check_refine(self.refine)

    @classmethod
    def pop_from(cls, kwargs: dict) -> JacobiOptions:
        """Take the Jacobi keywords out of a generate call's ``kwargs``."""
        return cls(**{f.name: kwargs.pop(f.name) for f in fields(cls) if f.name in kwargs})

    def guess(self, vocab_size: int, generation_config: Any, hidden: torch.Tensor | None = None) -> InitialGuess:
        return make_initial_guess(
            self.init,
            vocab_size=vocab_size,
            pad_token_id=_pad_id(generation_config),
            init_token_ids=self.init_token_ids,
            generator=self.generator,
            seed=self.seed,
            hidden=hidden,
        )


AUTO = "auto"

JACOBI_KWARGS = tuple(f.name for f in fields(JacobiOptions))


class _ForwardBlocks:
    """The model's own forward as a :class:`~pdvla_generate.fixed_point.BlockModel`, inputs built like generate's."""

    def __init__(self, model: Any, key: str, model_kwargs: dict) -> None:
        self.model = model
        self.key = key
        self.kwargs = model_kwargs

    @property
    def cache(self) -> Any:
        return self.kwargs[self.key]

    def run(self, sequence: torch.LongTensor, r: int, past: int) -> torch.Tensor:
        with window_errors(self.model, r):
            step = self.model(**window_inputs(self.model, sequence, r, past, self.kwargs), return_dict=True)
            if step.logits.shape[1] < r:  # a forward that reads only the last token of what it is given
                raise RuntimeError(f"it returned logits for {step.logits.shape[1]} of the {r} tokens fed")
        return step.logits[:, -r:]

    def keep(self, past: int, fed: int, kept: int) -> None:
        with window_errors(self.model, fed):
            self.kwargs[self.key] = rollback(self.cache, past + fed, past + kept)
        self.kwargs = extend_kwargs(self.kwargs, kept, bool(getattr(self.model.config, "is_encoder_decoder", False)))


def jacobi_generate(
    model: Any,
    input_ids: torch.LongTensor,
    logits_processor: LogitsProcessorList | None = None,
    stopping_criteria: StoppingCriteriaList | None = None,
    generation_config: Any = None,
    horizon: int | None = None,
    init: InitSpec = "random",
    init_token_ids: Sequence[int] | torch.Tensor | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    refine: Refiner | None = None,
    compile: CompileSpec = False,
    per_row: bool = True,
    acceptance: Acceptance | None = None,
    **model_kwargs: Any,
) -> JacobiDecoderOnlyOutput | torch.LongTensor:
    """Greedy decoding by Jacobi iteration; pass as ``model.generate(..., custom_generate=jacobi_generate)``.

    horizon: block size n (default: all new tokens in one block). init: "random" (uniform over
    ``init_token_ids``, default the whole vocabulary), "pad", "repeat", a LongTensor of guesses per
    generated position (warm start), a callable ``fn(sequence, n)`` or a guess head read off the
    prefill (``guess_head.GuessHead``, any ``guesses.PrefillGuess``). seed / generator make the
    random guesses reproducible; they never change the output, only the number of passes. refine:
    a ``guesses.Refiner`` (e.g. ``NgramPool``, ``StepExtrapolation``) that rewrites the open guesses
    between passes. With ``do_sample=True`` the output is the sample AR decoding draws with the same
    per-position noise (seeded by ``seed``; see ``sampling``). compile: True runs every pass with
    one shape on a static cache through ``torch.compile(model.forward)`` (``mode="reduce-overhead"``,
    i.e. CUDA graphs, on CUDA); a dict is passed to ``torch.compile``. See ``static``. per_row: in a
    batch, each row commits its own accepted prefix and leaves the forward once done (``rows``;
    False: the batch commits what every row agrees on). horizon="auto": one block, and each pass
    feeds the width of least expected seconds per committed token (``width``), down to one token.
    acceptance: opt-in and approximate, no longer greedy decoding: ``acceptance.BinTolerance`` (a guessed
    action token within k bins of the model's) or ``acceptance.EarlyExit``; None (the default) is exact.
    """
    start = time.perf_counter()
    generation_config = generation_config if generation_config is not None else model.generation_config
    check_generation_config(generation_config)
    check_refine(refine)
    check_acceptance(acceptance, bool(generation_config.do_sample))
    family_reason = check_support(model)  # raises for a refused family
    logits_processor = logits_processor if logits_processor is not None else LogitsProcessorList()
    logits_processor = add_sampling_noise(logits_processor, generation_config, input_ids.shape[1], seed)
    stopping_criteria = stopping_criteria if stopping_criteria is not None else StoppingCriteriaList()
    key = cache_key(model_kwargs)
    if model_kwargs.get(key) is None:
        raise ValueError(no_cache_message(model, model_kwargs))

    out = Output.for_generate(input_ids, stopping_criteria, generation_config)
    auto = horizon == AUTO
    horizon = check_horizon(horizon, out.remaining)
    stats = JacobiStats(horizon=horizon)
    compiled = compile_options(compile, input_ids.device)
    known = None
    if auto and not generation_config.do_sample:
        known = _one_token_policy(model, input_ids, horizon, compiled is not None)
    if known is not None:
        if compiled is not None:  # transformers' own compiled AR: its static cache, its compiled forward
            check_static(model, model_kwargs, family_reason)
            model_kwargs[key] = static_cache(model, input_ids.shape[0], out.max_length, exact=True)
            generation_config = compiled_ar_config(generation_config, compiled, input_ids.device)
        result = greedy_loop(
            model, input_ids, logits_processor, stopping_criteria, generation_config, model_kwargs, stats
        )
        known.times.observe_greedy(time.perf_counter() - start, input_ids.shape[0] * stats.new_tokens)
        return result
    stats.horizon = supported_horizon(model, horizon, stats, family_reason)

    if compiled is not None:
        check_static(model, model_kwargs, family_reason)
        model_kwargs[key] = static_cache(model, input_ids.shape[0], out.max_length + stats.horizon)
    with static_failures(model, active=compiled is not None):
        with prefill_hidden(model, isinstance(init, PrefillGuess)) as caught:
            outputs, model_kwargs = prefill(model, input_ids, generation_config, model_kwargs)
        model_kwargs.pop("logits_to_keep", None)
        cache = output_cache(outputs)
        model_kwargs[key] = cache if cache is not None else model_kwargs[key]
        mark_cross_attention(model_kwargs[key], model)
        past = cache_length(model_kwargs[key])
        emit_first(out, logits_processor, outputs.logits[:, -1])
        vocab_size = outputs.logits.shape[-1]
        del outputs
        stats.prefill_time_s = time.perf_counter() - start

        options = JacobiOptions(horizon, init, init_token_ids, seed, generator, refine, compile, per_row, acceptance)
        stats.joint_reason = joint_reason(model, model_kwargs, key, out, past, options, stats, auto, compiled)
        stats.per_row = stats.joint_reason is None
        blocks: _ForwardBlocks | StaticBlocks | RowForward | StaticRows
        passes: _ForwardBlocks | StaticBlocks
        if compiled is None:
            passes = _ForwardBlocks(model, key, model_kwargs)
            blocks = RowForward(model, key, model_kwargs, past, input_ids.device) if stats.per_row else passes
        else:
            check_filled(model, past, input_ids.shape[1])
            forward = compiled_forward(model, compiled)
            mask = model_kwargs.get("attention_mask")
            widths = (*pass_widths(stats.horizon), 1) if auto else None  # 1: compiled AR's own step
            passes = StaticBlocks(model, forward, key, model_kwargs[key], stats.horizon, input_ids, mask, widths)
            passes.warm_up(out.ids, past)
            blocks = StaticRows(passes, past) if stats.per_row else passes
        cache = blocks.cache
        width = auto_width(model, blocks, stats.horizon, compiled is not None) if auto and stats.per_row else None
        one_token = width is not None and width.best(len(blocks.rows), min(stats.horizon, out.remaining)) == 1
        if one_token:  # cheapest here: one token per pass, which costs what (compiled) AR's step costs
            blocks, width, stats.horizon, stats.per_row = passes, None, 1, False
            stats.joint_reason = 'horizon="auto" chose one token per pass'
        decode_blocks(
            out, blocks, options, stats, vocab_size, generation_config, logits_processor, past, cache, width,
            hidden=caught.hidden,
        )  # fmt: skip
        if width is not None or one_token:
            stats.widths = width.chosen if width is not None else [1] * stats.forward_passes
            if width is not None and not width.measured_now:  # a call that measured the table paid for it
                decode_s = time.perf_counter() - start - stats.prefill_time_s
                forward_s = width.forward_seconds(stats.forward_passes, stats.tokens_fed)
                rows = input_ids.shape[0]
                first = stats.widths[0] if stats.widths else 1
                width.times.observe_rows(
                    first, decode_s, stats.prefill_time_s, rows * out.new_tokens, stats.forward_passes, forward_s
                )
    return finish(model, out, None if stats.per_row else blocks.cache, key, stats, start, generation_config)


def joint_reason(
    model: Any,
    model_kwargs: dict,
    key: str,
    out: Output,
    past: int,
    options: JacobiOptions,
    stats: JacobiStats,
    auto: bool,
    compiled: Any = None,
) -> str | None:
    """Why the batch commits jointly rather than row by row (None: row by row; see ``rows``, and
    ``static_rows`` for the compiled path, whose static cache ``check_static`` has vetted already)."""
    if not options.per_row:
        return "per_row=False"
    if stats.horizon == 1:
        return "one token per pass"
    if not out.vectorised:
        return "scores, logits or stopping criteria other than length and EOS are returned or checked token by token"
    batch = out.ids.shape[0]
    if compiled is not None:
        reason = row_family_reason(model, batch)
    else:
        reason = per_row_reason(model, model_kwargs, key, batch, past, out.ids.device)
    return None if reason == "one row" and auto else reason


def _width_key(model: Any, rows: int, device: torch.device, compiled: bool) -> tuple:
    """The pass-cost table's key; the inputs' device (``model.device`` is ``meta`` when offloaded)."""
    return rows, str(device), str(next(model.parameters()).dtype), "compiled" if compiled else "eager"


def _auto_widths(horizon: int, compiled: bool) -> list[int] | None:
    """The widths ``"auto"`` chooses among: any on the eager path, the fixed ones (and 1) on the compiled one."""
    return sorted({*pass_widths(horizon), 1}) if compiled else None


def auto_width(model: Any, blocks: RowForward | StaticRows, horizon: int, compiled: bool) -> WidthPolicy:
    """``horizon="auto"``'s policy, its pass cost measured on this cache the first time this batch size is seen."""
    rows = len(blocks.rows)
    measure = lambda widths: PassCost.measure(blocks.run_and_forget, rows, widths)  # noqa: E731
    key = _width_key(model, rows, blocks.mask.device, compiled)
    return width_policy(model, key, horizon, measure, _auto_widths(horizon, compiled))


def _one_token_policy(model: Any, input_ids: torch.LongTensor, horizon: int, compiled: bool) -> WidthPolicy | None:
    """``horizon="auto"``'s policy when it already knows that one token per pass is best for this batch size."""
    key = _width_key(model, input_ids.shape[0], input_ids.device, compiled)
    policy = known_policy(model, key, horizon, _auto_widths(horizon, compiled))
    return policy if policy is not None and policy.best(input_ids.shape[0], max(1, horizon - 1)) == 1 else None


def greedy_loop(
    model: Any,
    input_ids: torch.LongTensor,
    logits_processor: LogitsProcessorList | None,
    stopping_criteria: StoppingCriteriaList | None,
    generation_config: Any,
    model_kwargs: dict,
    stats: JacobiStats,
) -> JacobiDecoderOnlyOutput | torch.LongTensor:
    """transformers' own greedy loop, for a call where one token per pass is cheapest (it costs what AR costs;
    given a static cache and a ``compile_config``, what its compiled AR costs)."""
    start = time.perf_counter()
    processors = logits_processor if logits_processor is not None else LogitsProcessorList()
    criteria = stopping_criteria if stopping_criteria is not None else StoppingCriteriaList()
    result = model._sample(input_ids, processors, criteria, generation_config, **model_kwargs)
    sequences = result if isinstance(result, torch.Tensor) else result.sequences
    new = sequences.shape[1] - input_ids.shape[1]
    stats.horizon, stats.new_tokens, stats.forward_passes = 1, new, max(0, new - 1)
    stats.widths = [1] * stats.forward_passes
    stats.tokens_fed = input_ids.shape[0] * stats.forward_passes
    compiled = " compiled static-cache" if getattr(generation_config, "compile_config", None) is not None else ""
    stats.joint_reason = f'horizon="auto" chose one token per pass: transformers\'{compiled} greedy loop'
    stats.wall_time_s = time.perf_counter() - start
    remember(model, stats)
    if isinstance(result, torch.Tensor):
        return result
    fields_ = {name: getattr(result, name) for name in result.__dataclass_fields__ if hasattr(result, name)}
    return output_class(model)(**fields_, jacobi=stats)


def decode_blocks(
    out: Output,
    blocks: Any,
    options: JacobiOptions,
    stats: JacobiStats,
    vocab_size: int,
    generation_config: Any,
    logits_processor: LogitsProcessorList,
    past: int,
    cache: Any = None,
    width: WidthPolicy | None = None,
    hidden: torch.Tensor | None = None,
) -> None:
    """Everything after the prefill, the same for every driver: the initial guess, the check that the
    cache can roll back (``cache``; None skips it) and the fixed-point loop at ``stats.horizon``, row
    by row when ``blocks`` is a :class:`~pdvla_generate.rows.RowForward` (``width``: its pass widths).
    ``hidden``: the prefill's last hidden state, for an init that reads it (a guess head)."""
    guess = options.guess(vocab_size, generation_config, hidden)
    horizon = stats.horizon
    if cache is not None:
        horizon = rollback_horizon(cache, past + out.remaining + horizon + 1, horizon, stats)
    common = {"horizon": horizon, "guess": guess, "logits_processor": logits_processor, "stats": stats}
    common["refine"], common["acceptance"] = options.refine, options.acceptance
    if isinstance(blocks, RowForward | StaticRows):
        solve_rows(out, blocks, **common, width=width)
    else:
        solve_blocks(out, blocks, past=past, **common)


def rollback_horizon(cache: Any, max_length: int, horizon: int, stats: JacobiStats) -> int:
    """``horizon``, or 1 (plain AR steps, with a warning) when ``cache`` cannot forget rejected guesses."""
    if prepare_for_rollback(cache, max_length, window=horizon) or horizon == 1:
        return horizon
    return fall_back(
        f"this {type(cache).__name__} cannot roll back rejected guesses on this transformers release (a "
        "sliding-window layer longer than its window, or a linear-attention / state-space layer that does not "
        "record its past; transformers >= 5.27 rolls such caches back)",
        stats,
    )


def finish(
    model: Any, out: Output, cache: Any, key: str, stats: JacobiStats, start: float, generation_config: Any
) -> JacobiDecoderOnlyOutput | torch.LongTensor:
    """The generate-style result; the stats are also kept on the model for :func:`~pdvla_generate.last_stats`."""
    stats.wall_time_s = time.perf_counter() - start
    remember(model, stats)
    if not generation_config.return_dict_in_generate:
        return out.ids
    return _as_output(output_class(model), out, cache, key, stats)


def _pad_id(generation_config: Any) -> int | None:
    for name in ("pad_token_id", "eos_token_id"):
        value = getattr(generation_config, name, None)
        if isinstance(value, (list, tuple)):
            value = value[0] if value else None
        if isinstance(value, torch.Tensor):
            value = int(value.flatten()[0]) if value.numel() else None
        if value is not None:
            return int(value)
    return None


def _as_output(
    kind: type, out: Output, cache: Any, key: str, stats: JacobiStats
) -> JacobiDecoderOnlyOutput | JacobiEncoderDecoderOutput:
    names = kind.__dataclass_fields__
    cache_field = next((name for name in (key, "past_key_values", "cache") if name in names), None)
    extra = {cache_field: cache} if cache_field else {}
    return kind(sequences=out.ids, scores=out.scores, logits=out.logits, jacobi=stats, **extra)
