"""Shared test utilities: cached tiny models and the AR-vs-Jacobi comparison."""

from __future__ import annotations

from functools import cache

import torch

import pdvla_generate as pg
from pdvla_generate.jacobi import JACOBI_KWARGS
from pdvla_generate.tiny import build_tiny_model, tiny_inputs


@cache
def model(arch: str, dtype: torch.dtype = torch.float32, sharpness: float = 8.0, **kw):
    return pg.enable(build_tiny_model(arch, dtype=dtype, sharpness=sharpness, **kw))


def inputs(m, seed: int = 0, batch_size: int = 1, prompt_len: int = 8, padding: bool = False) -> dict:
    return tiny_inputs(m, batch_size=batch_size, prompt_len=prompt_len, seed=seed, padding=padding)


def ar_and_jacobi(m, kwargs: dict, max_new_tokens: int = 37, **jacobi_kwargs):
    """Greedy transformers generate and Jacobi on the same inputs, both as return-dict outputs."""
    common = dict(max_new_tokens=max_new_tokens, do_sample=False, return_dict_in_generate=True)
    extra = {k: jacobi_kwargs.pop(k) for k in list(jacobi_kwargs) if k not in JACOBI_KWARGS}
    ar = m.generate(**kwargs, **common, **extra)
    jac = m.generate(**kwargs, **common, **extra, decoding="jacobi", **jacobi_kwargs)
    return ar, jac


def same(ar, jac) -> bool:
    return ar.sequences.shape == jac.sequences.shape and torch.equal(ar.sequences, jac.sequences)
