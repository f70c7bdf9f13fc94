"""Pre/post-processing pipelines for ``pdvla``: batching and device moves only.

No normalisation steps: the policy bins actions and states itself with the statistics saved in its
config, so LeRobot's normaliser would only normalise twice.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_pdvla import PDVLAConfig

__all__ = ["make_pdvla_pre_post_processors"]


def make_pdvla_pre_post_processors(
    config: PDVLAConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device], output_steps=[steps.to_cpu]
    )
