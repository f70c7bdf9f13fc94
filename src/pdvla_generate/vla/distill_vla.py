"""Consistency distillation (in the style of CLLM): teach the VLA to jump to its own Jacobi fixed point.

A Jacobi state is a chunk whose first tokens are right and whose rest are guesses. Greedy decoding
only ever conditions on right prefixes, so a model trained for it predicts poorly after a wrong
guess, which is why plain Jacobi fixes few tokens early. Fine-tuned to map every state of its own
Jacobi trajectories to the fixed point (the consistency loss), the model fixes many tokens per pass;
an AR loss on the demonstrations keeps its actions. The model changes, so its output is the
distilled model's own greedy output, which Jacobi still reproduces exactly.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..chunking import IGNORE_INDEX
from .modeling_vla import VLAPolicy
from .train_vla import TrainingCollator, TrainResult, VLASample, action_loss, train

__all__ = ["JacobiStates", "StateRecorder", "collect_states", "ConsistencyCollator", "consistency_loss", "distill"]


@dataclass
class JacobiStates:
    """One observation's Jacobi trajectory: the chunks fed at each pass and the fixed point they reach."""

    sample: VLASample
    fixed_point: list[int]
    states: list[list[int]]


class StateRecorder:
    """A pass-through ``guesses.Refiner`` that records each row's full chunk state between passes."""

    def __init__(self, rows: int) -> None:
        self.states: list[list[list[int]]] = [[] for _ in range(rows)]

    def record(self, row: int, state: list[int]) -> None:
        self.states[row].append(state)

    def __call__(
        self, sequence: torch.LongTensor, prompt_length: int, block: torch.LongTensor, changed: torch.BoolTensor
    ) -> torch.LongTensor:
        for row, (generated, guesses) in enumerate(zip(sequence[:, prompt_length:].tolist(), block.tolist())):
            self.record(row, generated + guesses)
        return block


def collect_states(
    policy: VLAPolicy, samples: Sequence[VLASample], batch_size: int = 16, seed: int = 0, progress: bool = True
) -> list[JacobiStates]:
    """Run Jacobi (one block, random action tokens first, as the paper) on each sample and keep its states.

    The initial random guess is a state too. Rows whose fixed point is not a well-formed chunk are dropped.
    """
    n_tokens = policy.chunk_format.n_action_tokens + 1
    action_ids = torch.as_tensor(policy.action_tokenizer.action_token_ids)
    generator = torch.Generator().manual_seed(seed)
    out: list[JacobiStates] = []
    device, dtype = policy.device, next(policy.model.parameters()).dtype
    for start in tqdm(range(0, len(samples), batch_size), desc="Jacobi states", disable=not progress):
        rows = list(samples[start : start + batch_size])
        batch = policy.processor([s.images for s in rows], [s.instruction for s in rows], _states(rows))
        recorder = StateRecorder(len(rows))
        # column j guesses generated token j; column 0 is never used (the prefill gives token 0)
        first_guess = action_ids[torch.randint(len(action_ids), (len(rows), n_tokens), generator=generator)]
        with torch.no_grad():
            result = policy.model.generate(
                input_ids=batch["input_ids"].to(device),
                attention_mask=batch["attention_mask"].to(device),
                pixel_values=batch["pixel_values"].to(device=device, dtype=dtype),
                max_new_tokens=n_tokens,
                do_sample=False,
                decoding="jacobi",
                init=first_guess,
                refine=recorder,
            )
        new = result[:, batch["input_ids"].shape[1] :].cpu().numpy()
        _, valid, _ = policy.decode_tokens(new)
        for row, sample in enumerate(rows):
            if not valid[row] or new.shape[1] != n_tokens:
                continue
            fixed = new[row].tolist()
            initial = [fixed[0], *first_guess[row, 1:].tolist()]
            states = [s for s in [initial, *recorder.states[row]] if len(s) == n_tokens and s != fixed]
            out.append(JacobiStates(sample, fixed, states or [initial]))
    return out


def _states(rows: Sequence[VLASample]) -> list[Any] | None:
    return None if rows[0].state is None else [r.state for r in rows]


class ConsistencyCollator:
    """Two batches per step: the demonstrations (AR loss) and one random Jacobi state per item
    fed as the chunk, labelled with the fixed point (consistency loss)."""

    def __init__(self, policy: VLAPolicy, seed: int = 0) -> None:
        self.policy = policy
        self.supervised = TrainingCollator(policy)
        self.rng = random.Random(seed)

    def __call__(self, items: Sequence[JacobiStates]) -> dict[str, dict[str, torch.Tensor]]:
        rows = [item.sample for item in items]
        states = [self.rng.choice(item.states) for item in items]
        batch = self.policy.processor(
            [s.images for s in rows], [s.instruction for s in rows], _states(rows), suffixes=states,
            padding_side="right",
        )  # fmt: skip
        lengths = batch.pop("prompt_lengths").tolist()
        labels = torch.full_like(batch["input_ids"], IGNORE_INDEX)
        for row, (item, length) in enumerate(zip(items, lengths)):
            labels[row, length : length + len(item.fixed_point)] = torch.as_tensor(item.fixed_point)
        batch["labels"] = labels
        return {"supervised": self.supervised(rows), "consistency": batch}


def consistency_loss(ar_weight: float = 1.0):
    """``loss_fn`` for ``train``: consistency cross-entropy + ``ar_weight`` x the demonstrations' one."""

    def loss(model: torch.nn.Module, batch: dict[str, dict[str, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
        parts = {}
        for name, part in batch.items():
            inputs = {k: v for k, v in part.items() if k != "labels"}
            parts[name] = action_loss(model(**inputs).logits, part["labels"])
        total = parts["consistency"][0] + ar_weight * parts["supervised"][0]
        return total, parts["consistency"][1]

    return loss


def distill(
    policy: VLAPolicy,
    samples: Sequence[VLASample],
    out_dir: str | Path,
    steps: int,
    lr: float = 2e-4,
    batch_size: int = 16,
    ar_weight: float = 1.0,
    seed: int = 0,
    progress: bool = True,
) -> TrainResult:
    """Collect the policy's Jacobi states on ``samples``, then fine-tune it on them (``out_dir/final``)."""
    if not samples:
        raise ValueError("distillation needs samples (observations with their demonstrated chunks)")
    states = collect_states(policy, samples, seed=seed, progress=progress)
    if not states:
        raise ValueError("no well-formed Jacobi fixed point on these samples: train the policy first")
    per_item = float(np.mean([len(s.states) for s in states]))
    if progress:
        print(f"{len(states)} trajectories, {per_item:.1f} states each")
    return train(
        policy.config, states, out_dir, steps, lr, batch_size, resume=False, seed=seed,
        warmup_steps=min(50, steps // 10), progress=progress, policy=policy,
        collate_fn=ConsistencyCollator(policy, seed), loss_fn=consistency_loss(ar_weight),
    )  # fmt: skip
