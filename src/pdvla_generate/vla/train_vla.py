"""Train a small VLA on (images, instruction, state, action chunk) samples with ``accelerate``.

The loss is cross-entropy on the ``m * D`` action tokens and the end-of-action token only (prompt,
images and padding are ``-100``), as in OpenVLA / PD-VLA. Runs are deterministic and resumable:
the batch of step ``s`` is a pure function of ``(seed, s)``, so no data-loader state exists, and a
checkpoint (model, optimizer, scheduler, step, RNG states) is written to a temp folder and renamed
into place, so an interrupted run resumes from the last complete checkpoint and ends with the same
weights as an uninterrupted one. The same script runs on several GPUs under ``accelerate launch``:
each process takes its share of every global batch.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from accelerate import Accelerator
from accelerate.utils import set_seed
from numpy.typing import ArrayLike, NDArray
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm.auto import tqdm
from transformers import get_scheduler

from ..actions import ActionNormalizer
from ..chunking import IGNORE_INDEX, training_labels
from ..io import replace_directory
from .configuration_vla import VLAConfig
from .modeling_vla import VLAPolicy, build_small_vla
from .processor_vla import Images
from .tokenizer_vla import token_ids

__all__ = [
    "TrainResult",
    "TrainingCollator",
    "VLADataset",
    "VLASample",
    "action_loss",
    "batch_indices",
    "chunk_actions",
    "initial_policy",
    "latest_checkpoint",
    "main",
    "samples_from_arrays",
    "save_checkpoint",
    "StepSampler",
    "TrainState",
    "train",
]

CHECKPOINTS = "checkpoints"
FINAL = "final"
_STEP_DIR = re.compile(r"^step_(\d{8})$")


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------


@dataclass
class VLASample:
    """One training example: camera images, instruction, proprioception and the action chunk ``[m, D]``."""

    images: Images
    instruction: str
    state: NDArray[np.float64] | None
    actions: NDArray[np.float64]


class VLADataset(Dataset):
    """A list of ``VLASample`` with consistent shapes (torch ``Dataset`` interface)."""

    def __init__(self, samples: Sequence[VLASample]) -> None:
        if not samples:
            raise ValueError("a VLADataset needs at least one sample")
        self.samples = list(samples)
        shapes = {np.shape(s.actions) for s in self.samples}
        state_shapes = {None if s.state is None else np.shape(s.state) for s in self.samples}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2 or len(state_shapes) != 1:
            raise ValueError(f"samples disagree on shapes: actions {shapes}, states {state_shapes}")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> VLASample:
        return self.samples[index]

    def actions(self) -> NDArray[np.float64]:
        """All chunks ``[N, m, D]``."""
        return np.stack([np.asarray(s.actions, dtype=np.float64) for s in self.samples])

    def states(self) -> NDArray[np.float64] | None:
        """All states ``[N, S]``, or None when samples have no state."""
        if self.samples[0].state is None:
            return None
        return np.stack([np.asarray(s.state, dtype=np.float64).reshape(-1) for s in self.samples])

    def instructions(self) -> list[str]:
        return [s.instruction for s in self.samples]


def chunk_actions(actions: ArrayLike, chunk_size: int) -> NDArray[np.float64]:
    """Chunks ``[T, m, D]`` from a trajectory ``[T, D]``: chunk t is ``a[t : t + m]``, padded with the last action."""
    arr = np.asarray(actions, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"a trajectory must have shape [T>=1, D], got {arr.shape}")
    index = np.minimum(np.arange(arr.shape[0])[:, None] + np.arange(chunk_size)[None, :], arr.shape[0] - 1)
    return arr[index]


def samples_from_arrays(
    images: Sequence[Images] | NDArray[Any],
    instructions: Sequence[str] | str,
    states: ArrayLike | None,
    actions: ArrayLike,
) -> VLADataset:
    """A dataset from arrays: images ``[N, K, H, W, 3]`` (or N per-sample image lists), one instruction
    or N, states ``[N, S]`` (or None) and chunks ``[N, m, D]``."""
    chunks = np.asarray(actions, dtype=np.float64)
    n = len(images)
    texts = [instructions] * n if isinstance(instructions, str) else list(instructions)
    state_arr = None if states is None else np.asarray(states, dtype=np.float64)
    if chunks.ndim != 3 or chunks.shape[0] != n or len(texts) != n or (state_arr is not None and len(state_arr) != n):
        raise ValueError(
            f"need N samples of each: {n} images, {len(texts)} instructions, "
            f"{None if state_arr is None else len(state_arr)} states, actions of shape {chunks.shape} (want [N, m, D])"
        )
    rows = [None] * n if state_arr is None else list(state_arr)
    return VLADataset([VLASample(images[i], texts[i], rows[i], chunks[i]) for i in range(n)])


class TrainingCollator:
    """Samples to a right-padded batch: prompt + action tokens + end token, labels only on the chunk.

    ``state_noise`` (a std per state dimension, in the state's units, or one for all) perturbs the
    proprioception the model sees while the targets stay the clean actions. A clone that can read
    its next action off the exact joint state copies its own errors in closed loop; under noise it
    has to use the task's cues (where the object is) and learns to pull a strayed arm back.

    The noise comes from a generator of its own (``seed``, checkpointed through ``state_dict``), or with
    ``seed=None`` from torch's global generator: a trainer that seeds and checkpoints the global
    state (``lerobot-train``) then resumes the noise stream instead of restarting it.
    """

    def __init__(self, policy: VLAPolicy, state_noise: ArrayLike | None = None, seed: int | None = 0) -> None:
        self.policy = policy
        self.state_noise = None if state_noise is None else np.asarray(state_noise, dtype=np.float64)
        if self.state_noise is not None and (self.state_noise < 0).any():
            raise ValueError(f"state_noise is a standard deviation and must be >= 0, got {self.state_noise}")
        self._rng = None if seed is None else np.random.default_rng(seed)

    def _normal(self, shape: tuple[int, ...]) -> NDArray[np.float64]:
        if self._rng is None:
            return torch.randn(shape, dtype=torch.float64).numpy()
        return self._rng.standard_normal(shape)

    def _states(self, samples: Sequence[VLASample]) -> list[NDArray[np.float64]] | None:
        if samples[0].state is None:
            return None
        states = [np.asarray(s.state, dtype=np.float64) for s in samples]
        if self.state_noise is None:
            return states
        if self.state_noise.ndim and self.state_noise.shape != states[0].shape:
            raise ValueError(f"state_noise has shape {self.state_noise.shape}, the states {states[0].shape}")
        return [s + self._normal(s.shape) * self.state_noise for s in states]

    def state_dict(self) -> dict[str, Any]:
        """The noise generator's state: checkpointed, so that a resumed run draws the noise it would have."""
        return {} if self._rng is None else {"rng": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self._rng is not None:
            self._rng.bit_generator.state = state["rng"]

    def __call__(self, samples: Sequence[VLASample]) -> dict[str, torch.Tensor]:
        chunk_ids = self.policy.chunk_labels(np.stack([np.asarray(s.actions, dtype=np.float64) for s in samples]))
        states = self._states(samples)
        batch = self.policy.processor(
            [s.images for s in samples],
            [s.instruction for s in samples],
            states,
            suffixes=chunk_ids.tolist(),
            padding_side="right",
        )
        lengths = batch.pop("prompt_lengths")
        labels = training_labels(
            batch["input_ids"].numpy(), lengths.numpy(), attention_mask=batch["attention_mask"].numpy()
        )
        batch["labels"] = torch.from_numpy(labels)
        return batch


def action_loss(logits: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean next-token cross-entropy over labelled positions, and the token accuracy there."""
    scores = logits[:, :-1].float()
    targets = labels[:, 1:].to(scores.device)
    loss = F.cross_entropy(scores.reshape(-1, scores.shape[-1]), targets.reshape(-1), ignore_index=IGNORE_INDEX)
    mask = targets != IGNORE_INDEX
    accuracy = ((scores.argmax(-1) == targets) & mask).sum() / mask.sum().clamp(min=1)
    return loss, accuracy


def supervised_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The action cross-entropy of a ``TrainingCollator`` batch."""
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    return action_loss(model(**inputs).logits, batch["labels"])


def to_device(batch: Any, device: torch.device) -> Any:
    """Tensors of a (nested) batch on ``device``."""
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


@lru_cache(maxsize=8)
def _epoch_order(n: int, seed: int, epoch: int) -> tuple[int, ...]:
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return tuple(torch.randperm(n, generator=generator).tolist())


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> list[int]:
    """Sample indices of the global batch of ``step``: consecutive slices of a fresh permutation per epoch."""
    positions = range(step * batch_size, (step + 1) * batch_size)
    return [_epoch_order(n, seed, p // n)[p % n] for p in positions]


class StepSampler(Sampler[list[int]]):
    """Batches of steps ``start .. stop - 1``; each process keeps every ``num_processes``-th index."""

    def __init__(self, n: int, batch_size: int, seed: int, start: int, stop: int, rank: int, world: int) -> None:
        self.args = (n, batch_size, seed)
        self.start, self.stop, self.rank, self.world = start, stop, rank, world

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.stop):
            yield batch_indices(step, *self.args)[self.rank :: self.world]

    def __len__(self) -> int:
        return max(0, self.stop - self.start)


# --------------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------------


def _rng_state() -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class TrainState:
    """Step, loss history and RNG states; saved with the checkpoint (accelerate's own RNG restore fails silently)."""

    step: int = 0
    losses: list[float] = field(default_factory=list)
    accuracies: list[float] = field(default_factory=list)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step, "losses": self.losses, "accuracies": self.accuracies, "rng": _rng_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step, self.losses, self.accuracies = int(state["step"]), list(state["losses"]), list(state["accuracies"])
        _set_rng_state(state["rng"])


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The newest complete checkpoint folder (temp folders of an interrupted save are ignored)."""
    root = Path(out_dir) / CHECKPOINTS
    found = [(int(m.group(1)), p) for p in root.glob("step_*") if (m := _STEP_DIR.match(p.name)) and p.is_dir()]
    return max(found)[1] if found else None


def save_checkpoint(
    accelerator: Accelerator, save_assets: Callable[[Path], None], out_dir: Path, step: int, keep: int
) -> Path:
    """Write to ``.tmp-step_N`` (same name on every process), then rename it to ``step_N``; prune old ones.

    ``save_assets(folder)`` adds what ``accelerator.save_state`` does not hold (tokenizer, configs)."""
    root = out_dir / CHECKPOINTS
    target, tmp = root / f"step_{step:08d}", root / f".tmp-step_{step:08d}"
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        root.mkdir(parents=True, exist_ok=True)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp))
    if accelerator.is_main_process:
        save_assets(tmp)
        replace_directory(tmp, target)
        done = sorted(p for p in root.glob("step_*") if _STEP_DIR.match(p.name))
        for old in done[: max(0, len(done) - keep)]:
            shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()
    return target


# --------------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------------


def initial_policy(config: VLAConfig, dataset: VLADataset) -> VLAPolicy:
    """An untrained policy whose vocabulary and normalisation statistics come from the dataset."""
    actions = dataset.actions()
    if actions.shape[1:] != (config.chunk_size, config.action_dim):
        raise ValueError(
            f"dataset chunks are {actions.shape[1:]}, config wants {(config.chunk_size, config.action_dim)}"
        )
    normalizer = ActionNormalizer.from_data(actions.reshape(-1, config.action_dim), mode=config.normalizer_mode)
    states = dataset.states()
    state_normalizer = None if states is None or config.state_dim == 0 else ActionNormalizer.from_data(states)
    return VLAPolicy.create(config, normalizer, state_normalizer, texts=dataset.instructions())


def _resumed_policy(checkpoint: Path) -> VLAPolicy:
    """The checkpoint's tokenizer, config and statistics around a fresh model (its weights load next)."""
    tokenizer, config, normalizer, state_normalizer = VLAPolicy.load_assets(checkpoint)
    return VLAPolicy(build_small_vla(config, token_ids(tokenizer)), tokenizer, config, normalizer, state_normalizer)


@dataclass
class TrainResult:
    policy: VLAPolicy
    losses: list[float]
    accuracies: list[float]
    start_step: int
    steps: int
    time_s: float
    final_dir: Path


def train(
    config: VLAConfig,
    dataset: VLADataset,
    out_dir: str | Path,
    steps: int,
    lr: float = 1e-3,
    batch_size: int = 8,
    resume: bool = True,
    *,
    seed: int = 0,
    weight_decay: float = 0.0,
    warmup_steps: int = 0,
    schedule: str = "cosine",
    max_grad_norm: float | None = 1.0,
    save_every: int | None = None,
    keep_checkpoints: int = 2,
    progress: bool = True,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    accelerator: Accelerator | None = None,
    policy: VLAPolicy | None = None,
    collate_fn: Callable[[list[Any]], dict[str, Any]] | None = None,
    loss_fn: Callable[[torch.nn.Module, dict[str, Any]], tuple[torch.Tensor, torch.Tensor]] | None = None,
    state_noise: ArrayLike | None = None,
) -> TrainResult:
    """Train for ``steps`` optimizer steps of ``batch_size`` samples; return the trained policy.

    With ``resume=True`` the newest checkpoint in ``out_dir/checkpoints`` is continued (its
    tokenizer, statistics and config win over ``config``). Checkpoints are written every
    ``save_every`` steps and at the end; the trained policy goes to ``out_dir/final``.
    ``callback(step, {"loss", "accuracy", "lr"})`` runs after each step (and after its checkpoint).
    ``policy`` fine-tunes a trained policy instead of a fresh one (``dataset`` may then hold any items
    that ``collate_fn`` batches); ``loss_fn(model, batch) -> (loss, accuracy)`` replaces the action
    cross-entropy (see ``distill_vla``). ``state_noise``: see ``TrainingCollator``.
    """
    if steps < 0 or batch_size < 1:
        raise ValueError(f"steps must be >= 0 and batch_size >= 1, got {steps} and {batch_size}")
    started = time.perf_counter()
    out_dir = Path(out_dir)
    accelerator = accelerator or Accelerator()
    if batch_size % accelerator.num_processes:
        raise ValueError(f"batch_size {batch_size} must be a multiple of the {accelerator.num_processes} processes")
    checkpoint = latest_checkpoint(out_dir) if resume else None
    if checkpoint is not None:
        policy = _resumed_policy(checkpoint)
    elif policy is None:
        policy = initial_policy(config, dataset)
    loss_fn = loss_fn or supervised_loss
    set_seed(seed)
    model = policy.model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    scheduler = get_scheduler(schedule, optimizer, num_warmup_steps=warmup_steps, num_training_steps=max(1, steps))
    model, optimizer = accelerator.prepare(model, optimizer)
    if collate_fn is None:
        collate_fn = TrainingCollator(policy, state_noise, seed)
    elif state_noise is not None:
        raise ValueError("state_noise applies to the default collator; add the noise in your collate_fn instead")
    state = TrainState()
    # The noise generator is training state too (registered only with noise, so older checkpoints still load).
    accelerator.register_for_checkpointing(scheduler, state, *([collate_fn] if state_noise is not None else []))
    if checkpoint is not None:
        accelerator.load_state(str(checkpoint))
    start_step = state.step
    sampler = StepSampler(
        len(dataset), batch_size, seed, start_step, steps, accelerator.process_index, accelerator.num_processes
    )
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=collate_fn)
    bar = tqdm(
        total=steps, initial=start_step, desc="train VLA", disable=not (progress and accelerator.is_main_process)
    )
    every = save_every or steps
    for batch in loader:
        loss, accuracy = loss_fn(model, to_device(batch, accelerator.device))
        accelerator.backward(loss)
        if max_grad_norm:
            accelerator.clip_grad_norm_(model.parameters(), max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        state.step += 1
        logs = {
            "loss": accelerator.reduce(loss.detach(), "mean").item(),
            "accuracy": accelerator.reduce(accuracy.detach(), "mean").item(),
            "lr": scheduler.get_last_lr()[0],
        }
        state.losses.append(logs["loss"])
        state.accuracies.append(logs["accuracy"])
        bar.update(1)
        bar.set_postfix(loss=f"{logs['loss']:.4f}", acc=f"{logs['accuracy']:.3f}")
        if state.step % every == 0 or state.step == steps:
            save_checkpoint(accelerator, policy.save_assets, out_dir, state.step, keep_checkpoints)
        if callback is not None:
            callback(state.step, logs)
    bar.close()
    policy.model = accelerator.unwrap_model(model).eval()
    final_dir = out_dir / FINAL
    if accelerator.is_main_process:
        policy.save_pretrained(final_dir)
    accelerator.wait_for_everyone()
    elapsed = time.perf_counter() - started
    return TrainResult(policy, state.losses, state.accuracies, start_step, state.step, elapsed, final_dir)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pdvla_generate.vla.train_vla DATA.npz OUT --steps N``; DATA holds images
    ``[N, K, H, W, 3]``, instructions ``[N]``, states ``[N, S]`` and actions ``[N, m, D]``."""
    parser = argparse.ArgumentParser(description="Train a small PD-VLA policy (runs under accelerate launch too).")
    parser.add_argument("data", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--save-every", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", type=Path, default=None, help="VLAConfig JSON (shape fields come from the data)")
    parser.add_argument("--no-resume", action="store_true")
    args = parser.parse_args(argv)
    data = np.load(args.data, allow_pickle=False)
    images, actions, states = data["images"], data["actions"], data["states"] if "states" in data else None
    base = VLAConfig.from_json(args.config.read_text()) if args.config else VLAConfig()
    config = base.replace(
        chunk_size=actions.shape[1],
        action_dim=actions.shape[2],
        state_dim=0 if states is None else states.shape[1],
        num_images=images.shape[1],
        camera_names=None if images.shape[1] != base.num_images else base.camera_names,
    )
    dataset = samples_from_arrays(images, [str(t) for t in data["instructions"]], states, actions)
    result = train(
        config, dataset, args.out, args.steps, args.lr, args.batch_size, not args.no_resume,
        seed=args.seed, save_every=args.save_every,
    )  # fmt: skip
    summary = {"steps": result.steps, "final_loss": result.losses[-1] if result.losses else None}
    print(json.dumps({**summary, "time_s": round(result.time_s, 2), "policy": str(result.final_dir)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
