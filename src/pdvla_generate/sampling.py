"""Exact sampling for Jacobi decoding: the Gumbel-max trick with noise fixed per position.

Sampling ``y ~ softmax(s)`` is the same as ``y = argmax(s + g)`` with ``g`` i.i.d. standard Gumbel
noise. If the noise of generated position ``t`` is a fixed function of ``(seed, t)``, sampling
becomes a deterministic function of the prefix, i.e. a greedy decoder over perturbed scores, and
Jacobi iteration solves it exactly: its fixed point is the sample that autoregressive decoding
draws with the same per-position noise. Temperature, top-k and top-p stay transformers' own
warpers, applied before the noise (a filtered token keeps score -inf and is never drawn).
"""

from __future__ import annotations

import numbers
from typing import Any

import torch
from transformers.generation.logits_process import (
    LogitsProcessor,
    LogitsProcessorList,
    TemperatureLogitsWarper,
    TopKLogitsWarper,
    TopPLogitsWarper,
)

__all__ = ["GumbelNoise", "add_sampling_noise", "gumbel", "sampling_processors"]

_MIX = 0x9E3779B1  # spreads (seed, position) over the generator's seed space


def gumbel(seed: int, position: int, shape: tuple[int, ...]) -> torch.Tensor:
    """Standard Gumbel noise for one generated position, the same on every call and every device."""
    generator = torch.Generator().manual_seed((int(seed) * _MIX + int(position)) % (2**63))
    uniform = torch.rand(shape, generator=generator, dtype=torch.float64)
    tiny = torch.finfo(torch.float64).tiny
    return -torch.log(-torch.log(uniform.clamp(min=tiny, max=1.0 - 1e-16)))


class GumbelNoise(LogitsProcessor):
    """Adds the noise of the position being scored; put it last, after the warpers, and decode greedily.

    ``prompt_length`` is the length of the (padded) prompt, so that the position is the index of
    the generated token; each row of the batch gets its own noise.
    """

    def __init__(self, seed: int, prompt_length: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
            raise ValueError(f"sampling needs an integer seed for its per-position noise, got {seed!r}")
        self.seed = int(seed)
        self.prompt_length = int(prompt_length)
        self._noise: dict[int, torch.Tensor] = {}

    def noise(self, position: int, shape: tuple[int, ...]) -> torch.Tensor:
        cached = self._noise.get(position)
        if cached is None or tuple(cached.shape) != shape:
            cached = self._noise[position] = gumbel(self.seed, position, shape)
        return cached

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        position = input_ids.shape[1] - self.prompt_length
        if position < 0:
            raise ValueError(
                f"GumbelNoise got a sequence of {input_ids.shape[1]} tokens, shorter than its prompt of "
                f"{self.prompt_length}: build it with the prompt length of this call"
            )
        noise = self.noise(position, tuple(scores.shape)).to(device=scores.device, dtype=torch.float32)
        return scores.float() + noise


def sampling_processors(
    seed: int,
    prompt_length: int,
    temperature: float = 1.0,
    top_k: int | None = None,
    top_p: float | None = None,
) -> LogitsProcessorList:
    """The warpers transformers applies when sampling, in its order, then the fixed noise.

    With ``generate(do_sample=False, logits_processor=sampling_processors(...))`` the stock greedy
    loop draws the autoregressive sample that ``decoding="jacobi", do_sample=True`` reproduces.
    """
    if temperature is not None and temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}; use do_sample=False for greedy")
    processors = LogitsProcessorList()
    if temperature is not None and temperature != 1.0:
        processors.append(TemperatureLogitsWarper(temperature))
    if top_k:
        processors.append(TopKLogitsWarper(top_k=top_k))
    if top_p is not None and top_p < 1.0:
        processors.append(TopPLogitsWarper(top_p=top_p))
    processors.append(GumbelNoise(seed, prompt_length))
    return processors


def add_sampling_noise(
    processors: LogitsProcessorList, generation_config: Any, prompt_length: int, seed: int | None
) -> LogitsProcessorList:
    """For ``do_sample=True``: generate's processors (its warpers included) followed by the fixed noise.

    Without a ``seed`` one is drawn from torch's global generator, so ``torch.manual_seed`` makes
    Jacobi sampling reproducible as it does for transformers' own sampling.
    """
    if not getattr(generation_config, "do_sample", False):
        return processors
    if seed is None:
        seed = int(torch.randint(0, 2**31 - 1, ()))
    return LogitsProcessorList([*processors, GumbelNoise(seed, prompt_length)])
