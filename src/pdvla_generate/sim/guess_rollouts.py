"""A guess head's training targets straight from the policy's own closed-loop rollouts.

A guess head only has to be right on the states the deployed policy visits, and a recorded dataset
(demonstrations, or DAgger rollouts written to disk and decoded again) reaches them at several times the
cost. Here the policy drives the simulator as it is deployed (its chunking, exact Jacobi decoding), and
every chunk it decodes is one target: the prefill's last hidden state, caught on the LM head's input,
and the decoded tokens, which are greedy decoding's (exact Jacobi returns the AR chunk). Nothing is
written but the targets themselves.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..guesses import prefill_hidden
from ..vla.train_guess_head import GuessTargets
from .evaluate import Setting, configure, policy_batch

__all__ = ["DRIVER", "rollout_targets"]

DRIVER = Setting("jacobi", init="warm_start", refine="ngram")  # exact: every chunk is the greedy one


def _episode(policy: Any, env: Any, seed: int, n_tokens: int) -> tuple[list[torch.Tensor], list[np.ndarray]]:
    """Run one episode; the hidden state and tokens of every well-formed chunk the policy decoded."""
    policy.reset()
    obs, _ = env.reset(seed=seed)
    hidden, tokens, done = [], [], False
    while not done:
        batch, query = policy_batch(obs, env.task_description), policy.queue_empty
        with torch.no_grad(), prefill_hidden(policy.model, query) as caught:
            action = policy.select_action(batch)[0].cpu().numpy()
        if query:
            ids = np.asarray(policy.call_log[-1]["token_ids"])
            if ids.shape[-1] == n_tokens and caught.hidden is not None:
                hidden.append(caught.hidden.float().cpu())
                tokens.append(ids.reshape(1, -1))
        obs, _, terminated, truncated, _ = env.step(action, render=policy.queue_empty)
        done = terminated or truncated
    return hidden, tokens


def rollout_targets(
    policy: Any, make_env: Callable[[], Any], seeds: Sequence[int], progress: bool = True
) -> GuessTargets:
    """Targets of every chunk decoded in one closed-loop episode per seed (grouped by seed, for the split).

    ``policy`` is a LeRobot ``PDVLAPolicy``; it decodes with :data:`DRIVER` at its own ``n_action_steps``.
    """
    n_action_steps = policy.config.n_action_steps
    configure(policy, Setting(DRIVER.decoding, init=DRIVER.init, chunk_size=n_action_steps, refine=DRIVER.refine))
    n_tokens = policy.config.chunk_size * policy.config.action_dim + 1
    policy.call_log = []
    env = make_env()
    hidden: list[torch.Tensor] = []
    tokens: list[np.ndarray] = []
    groups: list[int] = []
    try:
        for seed in tqdm(seeds, desc="on-policy chunks", disable=not progress):
            h, t = _episode(policy, env, int(seed), n_tokens)
            hidden += h
            tokens += t
            groups += [int(seed)] * len(t)
            policy.call_log.clear()
    finally:
        env.close()
        policy.call_log = None
    if not tokens:
        raise ValueError("the policy decoded no well-formed chunk in these rollouts: train the policy first")
    return GuessTargets(
        torch.cat(hidden), torch.as_tensor(np.concatenate(tokens)).long(), torch.tensor(groups, dtype=torch.long)
    )
