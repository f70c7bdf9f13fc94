"""LeRobot's own evaluator on the shipped SO-101 policy in MuJoCo: autoregressive, then Jacobi decoding.

The policy, the env and the processors are built the way ``lerobot-eval`` builds them (the installed
``lerobot_policy_pdvla`` plugin registers ``pdvla``; ``so101_pdvla`` is the SO-101 env with an honest
success flag), and each episode runs through ``lerobot.scripts.lerobot_eval.eval_policy``. Only the
policy config's ``decoding`` changes between the two runs, so the actions must agree on every seed.

    MUJOCO_GL=egl python examples/lerobot_eval_jacobi.py --episodes 5
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy
from lerobot.utils.import_utils import register_third_party_plugins

from pdvla_generate.lerobot import SO101PDVLAEnv
from pdvla_generate.policies import checkpoint_path
from pdvla_generate.sim.evaluate import chunk_compute_s

CHECKPOINT = checkpoint_path("so101_pdvla_dagger")


def run(policy: Any, env: Any, processors: tuple[Any, ...], seeds: range) -> dict[str, Any]:
    """Episodes one seed at a time (``eval_policy`` resets the policy, and so its decode log, per call)."""
    successes, actions, chunks = [], [], []
    for seed in seeds:
        info = eval_policy(env, policy, *processors, n_episodes=1, start_seed=seed, return_episode_data=True)
        successes.append(info["per_episode"][0]["success"])
        actions.append(info["episodes"]["action"].numpy())
        chunks += policy.decode_log
    compute = sum(chunk_compute_s(c) for c in chunks)
    return {
        "success": float(np.mean(successes)),
        "hz": sum(len(a) for a in actions) / compute,
        "passes": float(np.mean([c["forward_passes"] for c in chunks])),
        "actions": actions,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", type=Path, default=CHECKPOINT, help="a pdvla checkpoint folder")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes short (default: the env's)")
    p.add_argument("--n-action-steps", type=int, default=1,
                   help="actions executed per model call: 1 re-plans every step (this policy's best success), "
                        "5 executes whole chunks (faster, less robust)")  # fmt: skip
    args = p.parse_args()
    register_third_party_plugins()
    env_cfg = SO101PDVLAEnv() if args.max_steps is None else SO101PDVLAEnv(episode_length=args.max_steps)
    policy_cfg = PreTrainedConfig.from_pretrained(str(args.policy))
    policy_cfg.pretrained_path = str(args.policy)
    policy_cfg.n_action_steps = args.n_action_steps
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    processors = (
        *make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg),
        *make_pre_post_processors(policy_cfg=policy_cfg, pretrained_path=str(args.policy)),
    )
    env = make_env(env_cfg, n_envs=1)[env_cfg.type][0]
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    n_tokens = policy.config.chunk_size * policy.config.action_dim + 1
    results = {}
    try:
        with torch.no_grad():
            for name, decoding, init, refine in [
                ("AR", "autoregressive", "random", "none"),
                (f"Jacobi h{n_tokens} warm start + n-gram", "jacobi", "warm_start", "ngram"),
            ]:
                policy.config.decoding, policy.config.horizon = decoding, n_tokens
                policy.config.init, policy.config.refine = init, refine
                results[name] = run(policy, env, processors, seeds)
    finally:
        env.close()
    ar = results["AR"]
    print(f"\n{len(seeds)} episodes, seeds {seeds.start}-{seeds.stop - 1}, {args.n_action_steps} action(s) per call")
    print("| setting | success | Hz | passes/chunk | same actions as AR |\n|---|---|---|---|---|")
    for name, r in results.items():
        same = all(np.array_equal(a, b) for a, b in zip(r["actions"], ar["actions"], strict=True))
        print(f"| {name} | {r['success']:.2f} | {r['hz']:.1f} | {r['passes']:.2f} | {same} |")
        if not same:
            raise SystemExit(f"{name}: the actions differ from AR: please report this")


if __name__ == "__main__":
    main()
