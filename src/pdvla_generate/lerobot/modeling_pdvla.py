"""``PDVLAPolicy``: the package's small VLA as a LeRobot policy, decoded with PD-VLA.

It follows LeRobot's chunking convention: ``select_action`` pops from a queue of ``n_action_steps``
actions and refills it from ``predict_action_chunk`` when empty. Decoding (``jacobi`` or
``autoregressive``), the Jacobi horizon and the initial guess (including a warm start from the
previous chunk) come from the config and never change the actions, only the time to get them.
Every chunk's decoding counters are appended to ``decode_log`` for evaluation.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from ..actions import ActionNormalizer
from ..guess_head import GuessHead, GuessHeadError
from ..guesses import NgramPool
from ..precision import float32_logits
from ..vla.modeling_vla import HEAD_INITS, VLAPolicy, shifted_chunk
from ..vla.train_vla import TrainingCollator, VLASample, action_loss
from .configuration_pdvla import PDVLAConfig

__all__ = ["PDVLAPolicy", "stats_lists"]

_STAT_KEYS = ("q01", "q99", "mean", "std", "min", "max")


def stats_lists(stats: Mapping[str, Any] | None, keys: list[str]) -> dict[str, list[float]] | None:
    """LeRobot dataset statistics of ``keys`` (concatenated per statistic) as plain lists for the config."""
    if not stats or not all(k in stats for k in keys) or not keys:
        return None
    return {
        s: np.concatenate([np.asarray(stats[k][s], dtype=np.float64).reshape(-1) for k in keys]).tolist()
        for s in _STAT_KEYS
        if all(s in stats[k] for k in keys)
    }


class PDVLAPolicy(PreTrainedPolicy):
    config_class = PDVLAConfig
    name = "pdvla"

    def __init__(
        self,
        config: PDVLAConfig,
        dataset_stats: Mapping[str, Any] | None = None,
        dataset_meta: Any = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        if config.action_stats is None:
            config.action_stats = stats_lists(dataset_stats, [ACTION])
            config.state_stats = stats_lists(dataset_stats, config.state_keys)
        if not config.tasks and dataset_meta is not None:
            config.tasks = [str(t) for t in dataset_meta.tasks.index]
        if config.action_stats is None:
            raise ValueError(
                "pdvla needs the dataset's action statistics: train it on a dataset (lerobot-train --dataset...) "
                "or load a checkpoint (--policy.path=...)"
            )
        vla_config = config.vla_config()
        normalizer = ActionNormalizer.from_stats(config.action_stats, mode=config.normalizer_mode)
        state_normalizer = ActionNormalizer.from_stats(config.state_stats) if config.state_stats else None
        texts = [*config.tasks, config.instruction]
        self.vla = VLAPolicy.create(vla_config, normalizer, state_normalizer, texts=texts)
        self.model = self.vla.model
        self.collate = TrainingCollator(self.vla)
        # torch's global generator: lerobot-train seeds it and restores it on --resume
        self.noisy_collate = TrainingCollator(self.vla, config.state_noise_std(), seed=None)
        self.call_log: list[dict[str, Any]] | None = None  # set to [] to keep every call's stats and token ids
        self.reset()

    # ---------------------------------------------------------------- LeRobot interface

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._previous: np.ndarray | None = None
        self.executed_steps: int | None = None  # set by a caller that knows (the async server); else n_action_steps
        self.decode_log: list[dict[str, Any]] = []
        coeff = self.config.temporal_ensemble_coeff
        self._ensembler = None if coeff is None else ACTTemporalEnsembler(coeff, self.config.chunk_size)
        self._log_line({"event": "reset"})

    def _log_line(self, entry: dict[str, Any]) -> None:
        """One line of ``config.call_log_path`` (appended and flushed: a crash loses no earlier line)."""
        if self.config.call_log_path:
            with open(self.config.call_log_path, "a", encoding="utf-8") as log:
                log.write(json.dumps(entry, default=_plain) + "\n")

    def forget(self) -> None:
        """Drop the n-gram memory too (``reset`` keeps it across episodes, as a deployed policy would)."""
        self._pool = None

    @property
    def ngram_pool(self) -> NgramPool | None:
        """The n-gram memory of ``refine="ngram"`` / ``"recycle"`` (None until a chunk is decoded with it)."""
        return getattr(self, "_pool", None)

    @ngram_pool.setter
    def ngram_pool(self, pool: NgramPool | None) -> None:
        self._pool = pool

    def _refiner(self) -> NgramPool | None:
        if self.config.refine == "none" or self.config.decoding != "jacobi":
            return None
        recycle = self.config.refine == "recycle"  # rejection recycling: every pass's outputs join the pool
        if getattr(self, "_pool", None) is None or self._pool.trajectories != recycle:
            self._pool = NgramPool(trajectories=recycle)
        return self._pool

    def _samples(self, batch: Mapping[str, Any], actions: Tensor | None = None) -> list[VLASample]:
        """Per-row images (CHW float tensors), instruction, concatenated state and (for training) chunk."""
        size = len(batch[self.config.camera_keys[0]])
        rows = []
        tasks, states = self._tasks(batch, size), self._states(batch, size)
        for i in range(size):
            images = [batch[k][i] for k in self.config.camera_keys]
            chunk = None if actions is None else actions[i].detach().cpu().numpy().astype(np.float64)
            rows.append(VLASample(images, tasks[i], None if states is None else states[i], chunk))
        return rows

    def _tasks(self, batch: Mapping[str, Any], size: int) -> list[str]:
        """The batch's instructions; an empty one (``lerobot-rollout`` without ``--task``) is the policy's
        own when it was trained on a single task."""
        tasks = batch.get("task") or [self.config.instruction] * size
        if isinstance(tasks, str):  # LeRobot's async server passes the client's task as one string
            tasks = [tasks] * size
        only = self.config.tasks[0] if len(self.config.tasks) == 1 else ""
        return [str(task) or self.config.instruction or only for task in tasks]

    def _states(self, batch: Mapping[str, Any], size: int) -> np.ndarray | None:
        """``state_keys`` concatenated. A robot reports every float in ``observation.state`` (LeRobot's
        robots have no environment-state key), so the concatenation may arrive already made."""
        keys = self.config.state_keys
        if not keys:
            return None
        present = [k for k in keys if k in batch]
        if not present:
            raise KeyError(f"the batch has none of the policy's state inputs {keys}; it has {sorted(batch)}")
        states = torch.cat([batch[k].float().reshape(size, -1) for k in present], -1).cpu().numpy()
        if states.shape[1] != self.config.state_dim:
            widths = {k: int(self.config.input_features[k].shape[0]) for k in keys}
            raise ValueError(
                f"the state inputs {present} hold {states.shape[1]} values per row; the policy reads "
                f"{self.config.state_dim} ({widths}, concatenated in this order)"
            )
        return states

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Any]]:
        """Cross-entropy on the action tokens and the end token of each chunk (noisy state in training)."""
        collate = self.noisy_collate if self.training else self.collate
        inputs = collate(self._samples(batch, batch[ACTION]))
        labels = inputs.pop("labels")
        device = next(self.model.parameters()).device
        logits = self.model(**{k: v.to(device) for k, v in inputs.items()}).logits
        loss, accuracy = action_loss(logits, labels)
        return loss, {"token_accuracy": float(accuracy)}

    def _warm_start(self) -> np.ndarray | None:
        """The previous chunk shifted by the executed steps, the new steps held or extrapolated
        (``head_warm_start``: its unexecuted steps only, the head guesses the rest). The robot ran
        ``n_action_steps`` of it when ``select_action`` drives the policy; LeRobot's async server asks for
        a chunk sooner (its client's queue is part full) and says how many through ``executed_steps``."""
        if "warm_start" not in self.config.init or self._previous is None:
            return None
        executed = self.config.n_action_steps if self.executed_steps is None else self.executed_steps
        if self.config.init == "head_warm_start":
            tail = self._previous[:, executed:]
            return tail if tail.shape[1] else None
        extrapolate = self.config.init == "warm_start_extrapolate"
        return shifted_chunk(self._previous, executed, extrapolate=extrapolate)

    def _left_over(self, left: Tensor) -> np.ndarray | None:
        """RTC's unexecuted actions ``[T, D]`` as the warm start (``[1, m, D]``, the last one held; the
        head guesses past them for ``head_warm_start``). RTC pads a short left-over with zero rows."""
        if "warm_start" not in self.config.init:
            return None
        rows = left.detach().float().cpu().numpy().reshape(-1, self.config.action_dim).astype(np.float64)
        while len(rows) and not rows[-1].any():  # RTC's zero padding, not actions
            rows = rows[:-1]
        rows = rows[: self.config.chunk_size]
        if not len(rows):
            return None
        if self.config.init == "head_warm_start":
            return rows[None]
        return np.concatenate([rows, np.repeat(rows[-1:], self.config.chunk_size - len(rows), 0)])[None]

    def supports_rtc(self) -> bool:
        """LeRobot's RTC engine (``lerobot-rollout --inference.type=rtc``) may drive this policy: it decodes
        in a background thread and replaces the queue past the inference delay. RTC's guidance is for
        denoising policies; here the unexecuted previous actions only seed the Jacobi guess, so the
        chunk stays the greedy one."""
        return True

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        **kwargs: Any,
    ) -> Tensor:
        """Action chunks ``[B, chunk_size, action_dim]`` in the dataset's units (``inference_delay`` is
        accepted for RTC and does not change them)."""
        samples = self._samples(batch)
        float32_logits(self.model, self.config.float32_logits)
        init = "random" if self.config.init.startswith("warm_start") else self.config.init
        warm_start = self._warm_start() if prev_chunk_left_over is None else self._left_over(prev_chunk_left_over)
        pool = self._refiner()
        actions, stats = self.vla.predict_action_chunks(
            [s.images for s in samples],
            [s.instruction for s in samples],
            None if samples[0].state is None else np.stack([s.state for s in samples]),
            decoding=self.config.decoding,
            horizon="auto" if self.config.horizon_auto else self.config.horizon,
            per_row=self.config.per_row,
            init=init,
            warm_start=warm_start,
            seed=self.config.seed,
            on_malformed=self.config.on_malformed,
            refine=pool,
            compile=self.config.compile,
            acceptance=self.vla.acceptance_rule(self.config.bin_tolerance, self.config.early_exit),
        )
        if pool is not None:
            for row in stats["token_ids"]:
                pool.observe(row.tolist())
        self._previous = actions
        self.decode_log.append({k: v for k, v in stats.items() if not isinstance(v, np.ndarray)})
        if self.call_log is not None:  # across episodes (decode_log is this episode's), e.g. for benchmarks
            self.call_log.append(stats)
        self._log_line({"event": "chunk", "tasks": [s.instruction for s in samples], **stats})
        device = batch[self.config.camera_keys[0]].device
        return torch.as_tensor(actions, dtype=torch.float32, device=device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_action_chunk(batch))
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()

    @property
    def queue_empty(self) -> bool:
        """True when the next ``select_action`` will run the model (and so needs a fresh observation)."""
        return self._ensembler is not None or not self._queue

    # ---------------------------------------------------------------- the guess head beside the weights

    @classmethod
    def _load_as_safetensor(cls, model: Any, model_file: str, map_location: str, strict: bool) -> Any:
        """LeRobot's loader, then the guess head saved beside ``model.safetensors`` (if any)."""
        policy = super()._load_as_safetensor(model, model_file, map_location, strict)
        folder = Path(model_file).parent
        if GuessHead.exists(folder):
            policy.vla.load_guess_head(folder)
        elif policy.config.init in HEAD_INITS:
            raise GuessHeadError(
                f"{folder} has init={policy.config.init!r} but no guess head: train one with "
                f"`pdvla sim train-guess --policy {folder} --dataset ...`, or pick another --policy.init"
            )
        return policy

    def _save_pretrained(self, save_directory: Path, *args: Any, **kwargs: Any) -> None:
        super()._save_pretrained(save_directory, *args, **kwargs)
        if self.vla.guess_head is not None:
            self.vla.guess_head.save(save_directory)

    # ---------------------------------------------------------------- from the package's own trainer

    @classmethod
    def from_vla(cls, vla: VLAPolicy, config: PDVLAConfig) -> PDVLAPolicy:
        """Wrap a ``VLAPolicy`` trained by ``pdvla_generate.vla.train_vla``: same weights, tokenizer, statistics.

        ``config`` needs the features and ``tasks`` (the training instructions, from which the
        tokenizer is rebuilt and checked); shape and size fields are taken from the trained policy.
        """
        vc = vla.config
        fields = ("chunk_size", "n_bins", "zero_bin", "state_bins", "normalizer_mode", "image_size", "patch_size")
        sizes = ("text_hidden_size", "text_intermediate_size", "text_layers", "text_heads", "vision_hidden_size")
        for name in (*fields, *sizes, "text_backbone", "vision_layers", "seed"):
            setattr(config, name, getattr(vc, name))
        config.n_action_steps = min(config.n_action_steps, vc.chunk_size)
        config.action_stats = _normalizer_lists(vla.normalizer)
        config.state_stats = None if vla.state_normalizer is None else _normalizer_lists(vla.state_normalizer)
        policy = cls(config)
        if policy.vla.tokenizer.get_vocab() != vla.tokenizer.get_vocab():
            raise ValueError(
                "the rebuilt tokenizer differs from the trained one: pass the training tasks in config.tasks"
            )
        policy.model.load_state_dict(vla.model.state_dict())
        return policy


def _plain(value: Any) -> Any:
    """JSON for the call log: arrays and numpy scalars as lists and numbers."""
    return value.tolist() if isinstance(value, (np.ndarray, np.generic)) else str(value)


def _normalizer_lists(normalizer: ActionNormalizer) -> dict[str, list[float]]:
    """A normaliser's statistics (and its mask, when some dimension is left alone) as config lists."""
    lists = {k: v.tolist() for k, v in normalizer.stats.items()}
    if not normalizer.mask.all():
        lists["mask"] = normalizer.mask.astype(float).tolist()
    return lists
