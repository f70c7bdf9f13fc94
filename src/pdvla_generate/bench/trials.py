"""Measuring: every decoder on every replayed observation, interleaved, one chunk per trial.

A trial is timed from the prompt to the parsed actions and counts the target's (and a draft's) forward
passes; ``window_sizes`` rebuilds the tokens each Jacobi pass fed, for the scaling projection.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..machine import timed
from ..vla.modeling_vla import VLAPolicy, _ForwardClock, shifted_chunk, warm_start_ids
from .methods import Context, Decoder, Greedy
from .replay import Observation

__all__ = ["Results", "Trial", "run", "run_trial", "warm_starts", "window_sizes"]


@dataclass
class Trial:
    tokens: list[int]
    seconds: float
    target_passes: int  # target-model forward calls after the one that reads the prompt
    draft_passes: int
    iterations: list[int]
    fixed_tokens: int | None
    windows: list[int]  # tokens fed per target pass (Jacobi), for the scaling projection
    valid: bool


@dataclass
class Results:
    decoders: list[Decoder]
    trials: dict[str, list[Trial]] = field(default_factory=dict)
    first_call_s: dict[str, float] = field(default_factory=dict)  # warm-up: compilation included



def window_sizes(accepted: Sequence[int], horizon: int, max_new_tokens: int) -> list[int]:
    """Tokens fed at each Jacobi pass, rebuilt from the tokens each pass committed.

    The first token comes from the prefill; the rest are solved in blocks of ``min(horizon,
    remaining)``, and a pass over a block with ``s`` tokens solved feeds the last known token plus
    the ``n - s - 1`` open guesses.
    """
    remaining, solved, n, windows = max_new_tokens - 1, 0, 0, []
    for count in accepted:
        if solved == 0:
            n = min(horizon, remaining)
        windows.append(n - solved)
        solved += count
        if solved >= n:
            remaining, solved = remaining - n, 0
    return windows


def warm_starts(policy: VLAPolicy, previous: list[int], executed: int) -> dict[str, torch.LongTensor]:
    """Guesses from the previous chunk's tokens shifted by ``executed`` steps, per warm-start init
    (``warm_start``: new steps hold the last action; ``warm_start_extrapolate``: they continue it);
    empty when the previous chunk was malformed."""
    actions, valid, _ = policy.decode_tokens(np.asarray([previous], dtype=np.int64))
    if not valid.all():
        return {}
    fmt = policy.chunk_format
    guesses = {}
    for init, extrapolate in (("warm_start", False), ("warm_start_extrapolate", True)):
        chunk = shifted_chunk(actions, executed, extrapolate=extrapolate)
        ids = warm_start_ids(policy.encode_actions(chunk), fmt.chunk_size, fmt.end_token_id)
        guesses[init] = torch.as_tensor(ids, dtype=torch.long)
    if executed < fmt.chunk_size:  # head_warm_start: only the unexecuted steps, the head guesses the rest
        guesses["head_warm_start"] = torch.as_tensor(policy.encode_actions(actions[:, executed:]).reshape(1, -1))
    return guesses



def run_trial(policy: VLAPolicy, inputs: dict[str, torch.Tensor], decoder: Decoder, context: Context) -> Trial:
    """One chunk: generate with the decoder's keywords, then parse the actions; the clock covers both."""
    prompt_length = inputs["input_ids"].shape[1]
    n_tokens = policy.chunk_format.n_action_tokens + 1
    kwargs = dict(max_new_tokens=n_tokens, do_sample=False, return_dict_in_generate=True, **decoder.kwargs(context))
    if hasattr(kwargs.get("refine"), "observe"):  # every trial starts from the same memory
        kwargs["refine"] = copy.deepcopy(kwargs["refine"])
    draft = decoder.draft_model()
    compiled = getattr(decoder, "compiled", False)  # a forward hook would break a compiled graph: count from outputs

    def chunk() -> tuple[Any, np.ndarray]:
        out = policy.model.generate(**inputs, **kwargs)
        new = out.sequences[:, prompt_length:].cpu().numpy()
        return out, policy.decode_tokens(new)[1]

    with torch.no_grad(), contextlib.nullcontext() if compiled else _ForwardClock(policy.model) as target:
        if draft is not None:
            with _ForwardClock(draft) as drafted:
                (out, valid), seconds = timed(chunk, policy.device)
            draft_passes = drafted.calls
        else:
            (out, valid), seconds = timed(chunk, policy.device)
            draft_passes = 0
    tokens = out.sequences[0, prompt_length:].tolist()
    stats = getattr(out, "jacobi", None)
    if stats is not None:
        passes = stats.forward_passes
    else:
        passes = len(tokens) - 1 if compiled else target.calls - 1
    return Trial(
        tokens=tokens,
        seconds=seconds,
        target_passes=passes,
        draft_passes=draft_passes,
        iterations=list(stats.iterations) if stats else [passes],
        fixed_tokens=stats.fixed_tokens if stats else None,
        windows=window_sizes(stats.accepted_per_iteration, stats.horizon, len(tokens)) if stats else [1] * passes,
        valid=bool(valid.all()),
    )


def run(
    policy: VLAPolicy,
    observations: Sequence[Observation],
    decoders: Sequence[Decoder],
    repeats: int = 3,
    executed: int | None = None,
    warmup: int = 1,
    progress: bool = True,
) -> Results:
    """Every decoder on every observation, ``repeats`` times, interleaved; AR runs first on each."""
    ar = [Greedy(), *[d for d in decoders if d.method == "autoregressive" and d.label != "AR"]]
    decoders = [*ar, *[d for d in decoders if d.method != "autoregressive"]]
    executed = policy.config.chunk_size if executed is None else executed
    results = Results(decoders, {d.label: [] for d in decoders})
    action_ids = torch.as_tensor(policy.action_tokenizer.action_token_ids)
    previous: tuple[int, list[int]] | None = None
    device, dtype = policy.device, next(policy.model.parameters()).dtype
    with tqdm(total=len(observations) * repeats * len(decoders), desc="bench", disable=not progress) as bar:
        for index, obs in enumerate(observations):
            batch = policy.processor([obs.images], [obs.instruction], None if obs.state is None else obs.state[None])
            inputs = {k: batch[k].to(device) for k in ("input_ids", "attention_mask")}
            inputs["pixel_values"] = batch["pixel_values"].to(device=device, dtype=dtype)
            warm = warm_starts(policy, previous[1], executed) if previous and previous[0] == obs.episode else {}
            context = Context(action_ids, warm, policy.guess_head, seed=index, device=device)
            if index < warmup:
                for decoder in decoders:
                    seconds = run_trial(policy, inputs, decoder, context).seconds
                    results.first_call_s.setdefault(decoder.label, seconds)
            for _ in range(repeats):
                for decoder in decoders:
                    results.trials[decoder.label].append(run_trial(policy, inputs, decoder, context))
                    bar.update()
            previous = (obs.episode, results.trials["AR"][-1].tokens)
            for decoder in decoders:  # n-gram pools remember each chunk, as a policy's pool would
                if hasattr(getattr(decoder, "refine", None), "observe"):
                    decoder.refine.observe(previous[1])
    return results

