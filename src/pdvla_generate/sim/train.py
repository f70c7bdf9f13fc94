"""Training the small VLA on recorded LeRobotDatasets and exporting it as a LeRobot ``pdvla`` checkpoint.

``pdvla sim train`` runs the package's accelerate trainer; the export (``config.json`` + ``model.safetensors``
and the processors) is what ``lerobot-eval --policy.path`` loads, and ``pdvla sim distill`` exports the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..policies import load_vla

__all__ = ["export_lerobot", "pdvla_config", "train_policy"]


def train_policy(
    dataset_roots: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    steps: int,
    chunk_size: int = 5,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 0.01,
    vla_overrides: dict[str, Any] | None = None,
    seed: int = 0,
    init_from: str | Path | None = None,
    state_noise: float = 0.0,
) -> Path:
    """Train the small VLA on LeRobotDatasets (same features and task; e.g. clean and DART demonstrations)
    and export it as a LeRobot checkpoint; returns its folder. ``init_from``: fine-tune that trained
    policy (either folder kind; its vocabulary and statistics are kept) instead of a fresh one.
    ``state_noise``: std of the Gaussian noise added to the robot's joint state (``observation.state``,
    not the object's ``environment_state``) in every training batch (see ``TrainingCollator``)."""
    from ..vla.configuration_vla import VLAConfig
    from ..vla.train_vla import VLADataset, train
    from .record import load_lerobot_dataset, samples_from_lerobot

    roots = [dataset_roots] if isinstance(dataset_roots, (str, Path)) else list(dataset_roots)
    datasets = [load_lerobot_dataset(root) for root in roots]
    dataset = datasets[0]
    samples = VLADataset([s for d in datasets for s in samples_from_lerobot(d, chunk_size).samples])
    cameras = tuple(k.rsplit(".", 1)[-1] for k in dataset.meta.camera_keys)
    state = samples.states()
    config = VLAConfig(
        chunk_size=chunk_size,
        action_dim=samples.actions().shape[-1],
        state_dim=0 if state is None else state.shape[1],
        num_images=len(cameras),
        camera_names=cameras,
        zero_bin=True,
        seed=seed,
    ).replace(**(vla_overrides or {}))
    noise = pdvla_config(dataset, state_noise=state_noise).state_noise_std()
    start = None
    if init_from is not None:
        start = load_vla(init_from)[0]
    result = train(
        config, samples, out_dir, steps, lr, batch_size, seed=seed, weight_decay=weight_decay,
        warmup_steps=min(100, steps // 10), save_every=max(1, steps // 5), policy=start, state_noise=noise,
    )  # fmt: skip
    return export_lerobot(result.policy, datasets, Path(out_dir) / "lerobot", state_noise=state_noise)


def pdvla_config(datasets: Any, **config: Any) -> Any:
    """The ``PDVLAConfig`` of a policy for LeRobotDatasets' features (the first's) and tasks (all of theirs, in
    order: datasets recorded apart may hold different tasks); ``config``: its other fields."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from ..lerobot.configuration_pdvla import PDVLAConfig

    datasets = datasets if isinstance(datasets, (list, tuple)) else [datasets]
    features = dataset_to_policy_features(datasets[0].meta.features)
    outputs = {k: f for k, f in features.items() if k == "action"}
    inputs = {k: f for k, f in features.items() if k != "action"}
    tasks = list(dict.fromkeys(str(t) for d in datasets for t in d.meta.tasks.index))
    return PDVLAConfig(input_features=inputs, output_features=outputs, tasks=tasks, device="cpu", **config)


def export_lerobot(vla: Any, dataset: Any, folder: str | Path, **config: Any) -> Path:
    """A LeRobot ``pdvla`` checkpoint of a trained ``VLAPolicy`` (written to a temp folder, then renamed);
    ``dataset``: the LeRobotDataset(s) it was trained on."""
    from ..io import atomic_directory
    from ..lerobot.modeling_pdvla import PDVLAPolicy
    from ..lerobot.processor_pdvla import make_pdvla_pre_post_processors

    policy = PDVLAPolicy.from_vla(vla, pdvla_config(dataset, **config))
    with atomic_directory(folder) as tmp:
        policy.save_pretrained(tmp)
        for pipeline in make_pdvla_pre_post_processors(policy.config):
            pipeline.save_pretrained(tmp)
    return Path(folder)
