"""Train a guess head on the frozen policy's own greedy chunks (self-distillation) with ``accelerate``.

The labels are what the base model decodes, not the demonstrations: the head learns to predict
the model, which is all a Jacobi guess needs. One greedy pass over the observations gives both the
inputs (the prefill's last hidden state, caught the way the decoder catches it) and the labels (the
chunk), so training itself touches only the head and takes seconds to minutes. Runs are resumable
like ``train_vla``: the batch of step ``s`` is a pure function of ``(seed, s)``, checkpoints go to a
temp folder renamed into place, and the collected targets are cached beside them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from accelerate import Accelerator
from accelerate.utils import set_seed
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm
from transformers import get_scheduler

from ..guess_head import GuessHead, GuessHeadConfig, model_fingerprint
from ..guesses import prefill_hidden
from ..io import atomic_write_json
from .modeling_vla import VLAPolicy
from .train_vla import StepSampler, TrainState, VLASample, latest_checkpoint, save_checkpoint

__all__ = [
    "GuessTargets",
    "HeadResult",
    "cached_targets",
    "collect_targets",
    "evaluate_head",
    "fit_guess_head",
    "head_token_ids",
    "kinds_table",
    "train_guess_head",
]

TARGETS_NAME = "targets.safetensors"


@dataclass
class GuessTargets:
    """Inputs and labels: the prefill's last hidden state ``[N, H]`` and the greedy chunk ``[N, L]``."""

    hidden: torch.Tensor
    tokens: torch.LongTensor
    group: torch.LongTensor  # the episode each row came from (for a held-out split)

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def split(self, fraction: float) -> tuple[GuessTargets, GuessTargets]:
        """The last ``fraction`` of the groups (episodes) held out, so no episode is on both sides."""
        groups = torch.unique(self.group)
        held = groups[len(groups) - max(1, round(fraction * len(groups))) :] if fraction > 0 else groups[:0]
        mask = torch.isin(self.group, held)
        return self._rows(~mask), self._rows(mask)

    @classmethod
    def concat(cls, parts: Sequence[GuessTargets]) -> GuessTargets:
        """One set from several (their groups must already be apart)."""
        return cls(*(torch.cat([getattr(p, name) for p in parts]) for name in ("hidden", "tokens", "group")))

    def _rows(self, mask: torch.Tensor) -> GuessTargets:
        return GuessTargets(self.hidden[mask], self.tokens[mask], self.group[mask])

    def save(self, path: Path) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        save_file({"hidden": self.hidden, "tokens": self.tokens, "group": self.group}, str(tmp))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> GuessTargets:
        data = load_file(str(path))
        return cls(data["hidden"], data["tokens"], data["group"])


def head_token_ids(policy: VLAPolicy) -> list[int]:
    """The head's candidates: the action bins and the end-of-action token."""
    return [*(int(t) for t in policy.action_tokenizer.action_token_ids), int(policy.chunk_format.end_token_id)]


@torch.no_grad()
def collect_targets(
    policy: VLAPolicy,
    samples: Sequence[VLASample],
    groups: Sequence[int] | None = None,
    batch_size: int = 32,
    progress: bool = True,
) -> GuessTargets:
    """Greedy (AR) chunks of ``samples`` and their prefill hidden states.

    Decoded under the action grammar: that is the plain greedy chunk wherever it is well-formed (the
    mask then removes nothing the argmax picks) and the policy's own fallback where it is not.
    """
    n_tokens = policy.chunk_format.n_action_tokens + 1
    groups = list(range(len(samples))) if groups is None else list(groups)
    hidden, tokens, kept = [], [], []
    for start in tqdm(range(0, len(samples), batch_size), desc="greedy chunks", disable=not progress):
        rows = list(samples[start : start + batch_size])
        states = None if rows[0].state is None else [r.state for r in rows]
        batch = policy.processor([r.images for r in rows], [r.instruction for r in rows], states)
        with prefill_hidden(policy.model, True) as caught:
            ids, _ = policy.generate_tokens(batch, decoding="autoregressive", constrained=True)
        ids = ids.cpu()
        _, valid, _ = policy.decode_tokens(ids.numpy())
        ok = torch.as_tensor(valid) & torch.tensor(ids.shape[1] == n_tokens)
        if ids.shape[1] == n_tokens:
            hidden.append(caught.hidden.float().cpu()[ok])
            tokens.append(ids[ok])
            kept += [groups[start + i] for i in range(len(rows)) if ok[i]]
    if not kept:
        raise ValueError("the policy decoded no well-formed chunk on these samples: train the policy first")
    return GuessTargets(torch.cat(hidden), torch.cat(tokens), torch.tensor(kept, dtype=torch.long))


def _classes(head: GuessHead, tokens: torch.LongTensor) -> torch.LongTensor:
    """Class indices of token ids (every label is one of the head's candidates)."""
    lookup = torch.full((max(int(tokens.max()), int(head.token_ids.max())) + 1,), -100, dtype=torch.long)
    lookup[head.token_ids.cpu()] = torch.arange(len(head.config.token_ids))
    return lookup[tokens]


def ordinal_targets(labels: torch.LongTensor, bins: int, classes: int, sigma: float) -> torch.Tensor:
    """Soft labels ``[..., classes]`` for an ordinal (neighbour-bin) loss: an action bin's mass spreads over
    the bins near it as a Gaussian of ``sigma`` bins (its own bin keeps the most); other classes (the end
    token, past the ``bins`` action bins) stay one-hot. A wrong guess then tends to land near the right bin,
    which relaxed acceptance can keep; ``sigma = 0`` is plain cross-entropy."""
    onehot = F.one_hot(labels, classes).float()
    if sigma <= 0:
        return onehot
    grid = torch.arange(bins, dtype=torch.float32)
    spread = torch.exp(-((grid - labels[..., None].float()) ** 2) / (2 * sigma**2))
    spread = F.pad(spread / spread.sum(-1, keepdim=True), (0, classes - bins))
    return torch.where((labels < bins)[..., None], spread, onehot)


def _first(head: GuessHead, targets: GuessTargets) -> torch.LongTensor | None:
    """The first generated tokens, for a head that reads them (the prefill gives that token exactly)."""
    return targets.tokens[:, 0] if head.config.first_token else None


@torch.no_grad()
def evaluate_head(head: GuessHead, targets: GuessTargets) -> dict[str, float]:
    """Token accuracy, wrong tokens per chunk and the right prefix's mean length on ``targets``."""
    guesses = head.predict(targets.hidden, _first(head, targets)).cpu()
    right = guesses == targets.tokens
    prefix = right.long().cumprod(dim=1).sum(dim=1).float()
    return {
        "token_accuracy": right.float().mean().item(),
        "wrong_per_chunk": (~right).sum(dim=1).float().mean().item(),
        "right_prefix": prefix.mean().item(),
        "chunks": float(len(targets)),
    }


@dataclass
class HeadResult:
    head: GuessHead
    losses: list[float]
    train_metrics: dict[str, float]
    held_out_metrics: dict[str, float] | None
    start_step: int
    steps: int
    time_s: float


def _config_dict(config: GuessHeadConfig) -> dict[str, Any]:
    return {k: v for k, v in config.to_dict().items() if k not in ("training", "format_version")}


def train_guess_head(
    policy: VLAPolicy,
    targets: GuessTargets,
    out_dir: str | Path,
    steps: int = 2000,
    *,
    kind: str = "mlp",
    width: int = 512,
    layers: int = 2,
    lr: float = 2e-3,
    batch_size: int = 256,
    weight_decay: float = 0.01,
    dropout: float = 0.1,
    first_token: bool = False,
    ordinal: float = 0.0,
    held_out: GuessTargets | None = None,
    seed: int = 0,
    resume: bool = True,
    save_every: int | None = None,
    progress: bool = True,
    accelerator: Accelerator | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> HeadResult:
    """Fit a head (``kind``: linear / mlp / decoder) to ``targets``; checkpoints in ``out_dir/checkpoints``.

    ``first_token``: the head also reads the chunk's first token; ``ordinal``: the neighbour-bin loss's
    spread in bins (:func:`ordinal_targets`, 0 for plain cross-entropy).
    With ``resume=True`` the newest checkpoint of the same head configuration is continued; a
    checkpoint of another configuration raises instead of being mixed in. ``callback(step, loss)``
    runs after each step (and after its checkpoint).
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps} and {batch_size}")
    started = time.perf_counter()
    out_dir = Path(out_dir)
    accelerator = accelerator or Accelerator()
    config = GuessHeadConfig(
        hidden_size=int(targets.hidden.shape[1]), length=int(targets.tokens.shape[1]),
        token_ids=head_token_ids(policy), kind=kind, width=width, layers=layers, dropout=dropout,
        first_token=first_token, base_model=model_fingerprint(policy.model),
    )  # fmt: skip
    config.training = {"ordinal": ordinal}  # the loss, so that a resumed run cannot switch it
    set_seed(seed)
    head = GuessHead(config).train()
    labels = _classes(head, targets.tokens)
    if (labels < 0).any():
        raise ValueError("some greedy chunks hold tokens that are not action or end tokens: check the policy")
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    scheduler = get_scheduler("cosine", optimizer, num_warmup_steps=min(100, steps // 10), num_training_steps=steps)
    head, optimizer = accelerator.prepare(head, optimizer)
    state = TrainState()
    accelerator.register_for_checkpointing(scheduler, state)
    checkpoint = latest_checkpoint(out_dir) if resume else None
    if checkpoint is not None:
        saved = GuessHead.load(checkpoint).config
        if _config_dict(saved) != _config_dict(config) or saved.training.get("ordinal", 0.0) != ordinal:
            raise ValueError(
                f"{checkpoint} holds a head of another configuration, loss or base model; pass a new --work-dir "
                "or resume=False"
            )
        accelerator.load_state(str(checkpoint))
    start_step = state.step
    # Batches are indexed straight from the sampler: a DataLoader would draw from torch's generator when
    # it starts, after a resumed run restored it, and so shift every later dropout mask.
    sampler = StepSampler(
        len(labels), batch_size, seed, start_step, steps, accelerator.process_index, accelerator.num_processes
    )
    bins, classes = len(policy.action_tokenizer.action_token_ids), len(config.token_ids)
    soft = ordinal_targets(labels, bins, classes, ordinal) if ordinal > 0 else None
    firsts = targets.tokens[:, 0]
    loader = ((rows, targets.hidden[rows], labels[rows]) for rows in sampler)
    unwrapped = accelerator.unwrap_model(head)
    bar = tqdm(total=steps, initial=start_step, desc="train guess head", disable=not progress)
    every = save_every or steps
    for rows, hidden, label in loader:
        first = firsts[rows].to(accelerator.device) if first_token else None
        logits = head(hidden.to(accelerator.device), first)
        target = label.flatten() if soft is None else soft[rows].flatten(0, 1)  # class ids, or soft labels
        loss = F.cross_entropy(logits.flatten(0, 1), target.to(accelerator.device))
        accelerator.backward(loss)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        state.step += 1
        state.losses.append(accelerator.reduce(loss.detach(), "mean").item())
        bar.update(1)
        bar.set_postfix(loss=f"{state.losses[-1]:.4f}")
        if state.step % every == 0 or state.step == steps:
            save_checkpoint(accelerator, unwrapped.save, out_dir, state.step, keep=2)
        if callback is not None:
            callback(state.step, state.losses[-1])
    bar.close()
    unwrapped.eval()
    train_metrics = evaluate_head(unwrapped, targets)
    held = evaluate_head(unwrapped, held_out) if held_out is not None and len(held_out) else None
    elapsed = time.perf_counter() - started
    unwrapped.config.training = {
        "steps": state.step, "batch_size": batch_size, "lr": lr, "seed": seed, "chunks": len(targets),
        "ordinal": ordinal, "train": train_metrics, "held_out": held, "seconds": round(elapsed, 1),
        "parameters": sum(p.numel() for p in unwrapped.parameters()),
    }  # fmt: skip
    return HeadResult(unwrapped, state.losses, train_metrics, held, start_step, state.step, elapsed)


def cached_targets(path: Path, key: dict[str, Any], collect: Callable[[], GuessTargets]) -> GuessTargets:
    """``collect()``'s targets, kept in ``path`` (with ``key``, e.g. the base model and the data) for a resumed run."""
    key_path = path.with_suffix(".json")
    if path.exists() and key_path.exists() and json.loads(key_path.read_text(encoding="utf-8")) == key:
        return GuessTargets.load(path)
    targets = collect()
    path.parent.mkdir(parents=True, exist_ok=True)
    targets.save(path)
    atomic_write_json(key_path, key)
    return targets


def fit_guess_head(
    policy: VLAPolicy,
    targets: GuessTargets,
    work_dir: str | Path,
    kinds: Sequence[str] = ("mlp",),
    held_out: float = 0.15,
    progress: bool = True,
    widths: dict[str, int] | None = None,
    **options: Any,
) -> tuple[GuessHead, list[dict[str, Any]]]:
    """Train one head per kind on the same split; the one with the fewest wrong held-out tokens wins.

    ``widths``: the hidden width per kind (default 512 for mlp, 128 for decoder, whose cost grows
    with the square of it). Returns the winner and one row per kind (size, training time, accuracy).
    """
    widths = {"mlp": 512, "decoder": 128, **(widths or {})}
    train_set, held = targets.split(held_out)
    if not len(train_set):
        raise ValueError("no chunks left to train on: record more episodes or lower held_out")
    rows, results = [], []
    for kind in kinds:
        result = train_guess_head(
            policy, train_set, Path(work_dir) / kind, kind=kind, width=widths.get(kind, 512), held_out=held,
            progress=progress, **options,
        )  # fmt: skip
        metrics = result.held_out_metrics or result.train_metrics
        rows.append(
            {
                "kind": kind,
                "parameters": sum(p.numel() for p in result.head.parameters()),
                "train_seconds": round(result.time_s, 1),
                "train_chunks": len(train_set),
                "held_out_chunks": len(held),
                "train_token_accuracy": result.train_metrics["token_accuracy"],
                "held_out_token_accuracy": metrics["token_accuracy"],
                "held_out_wrong_per_chunk": metrics["wrong_per_chunk"],
                "held_out_right_prefix": metrics["right_prefix"],
            }
        )
        results.append(result)
    best = min(range(len(rows)), key=lambda i: rows[i]["held_out_wrong_per_chunk"])
    return results[best].head, rows


def kinds_table(rows: Sequence[dict[str, Any]]) -> str:
    """The heads compared by ``fit_guess_head``, as Markdown."""
    head = (
        "| kind | parameters | train s | held-out token accuracy | wrong tokens / chunk | right prefix |\n"
        "|---|---|---|---|---|---|\n"
    )
    return head + "".join(
        f"| {r['kind']} | {r['parameters']:,} | {r['train_seconds']:.0f} | {r['held_out_token_accuracy']:.3f} | "
        f"{r['held_out_wrong_per_chunk']:.2f} | {r['held_out_right_prefix']:.2f} |\n"
        for r in rows
    )
