"""DAgger: label the states a trained policy reaches with the expert, and train on them too.

A cloned policy fails on states its demonstrations never show: one early error (a y offset the
expert would have corrected) takes it off the expert's path, where every next error grows. DART
noise only widens the path around the expert's own motion; DAgger (Ross et al., 2011) records the
policy's *own* visited states with the expert's action for each, so the next policy learns to
recover from exactly the mistakes the last one made. It needs an expert that can label any state:
``TaskEnv.expert_label`` (SO-101: :func:`..so101.pick_place_label`).

Each step executes the expert's label with probability ``beta`` and the policy's action otherwise
(``beta`` = 0: pure on-policy states), so a rollout cannot stall forever in a state the policy
does not get out of. Every frame keeps the expert's label, failed rollouts included: their labels
are the point.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .episodes import ACTION, Episode, observation_frame
from .evaluate import policy_batch

__all__ = ["dagger_episode", "mix_actions"]


def mix_actions(policy_action: np.ndarray, label: np.ndarray, beta: float, rng: np.random.Generator) -> np.ndarray:
    """What to execute: the expert's ``label`` with probability ``beta``, else the policy's action."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta is a probability (0 = policy only, 1 = expert only), got {beta}")
    return label if rng.random() < beta else policy_action


def dagger_episode(policy: Any, env: Any, seed: int, beta: float = 0.0) -> Episode:
    """One rollout from reset ``seed`` whose frames hold the visited observations and the expert's labels.

    ``success`` is the rollout's own outcome (what the mixed actions reached), for the summary only.
    """
    rng = np.random.default_rng(seed)
    policy.reset()
    obs, _ = env.reset(seed=seed)
    episode = Episode(env.task_description, seed)
    done = False
    while not done:
        label = np.asarray(env.expert_label(), dtype=np.float32)
        with torch.no_grad():
            action = policy.select_action(policy_batch(obs, env.task_description))[0].cpu().numpy()
        episode.frames.append({**observation_frame(obs), ACTION: label})
        obs, _, terminated, truncated, info = env.step(mix_actions(action, label, beta, rng))
        episode.success = episode.success or bool(info["is_success"])
        done = terminated or truncated
    return episode
