"""Run under torchrun by tests/test_split_models.py: greedy and Jacobi on a tensor-parallel tiny Llama."""

from __future__ import annotations

import sys

import torch
import torch.distributed as dist
from transformers import AutoModelForCausalLM

import pdvla_generate as pg
from pdvla_generate.tiny import GenerationConfig, tiny_inputs

NEW_TOKENS = 12


def main(folder: str) -> None:
    model = AutoModelForCausalLM.from_pretrained(folder, tp_plan="auto", dtype=torch.float32).eval()
    model.generation_config = GenerationConfig.from_pretrained(folder)
    pg.enable(model)
    inputs = tiny_inputs(model, batch_size=3, prompt_len=9, seed=4, padding=True)
    common = dict(max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False)
    greedy = model.generate(**inputs, **common)
    exact = all(
        torch.equal(model.generate(**inputs, **common, decoding="jacobi", horizon=h, seed=0), greedy)
        for h in (1, 4, NEW_TOKENS)
    )
    print(f"rank {dist.get_rank()} of {dist.get_world_size()} tp={model.tp_size}: rank exact: {exact}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
