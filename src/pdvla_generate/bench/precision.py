"""``pdvla bench precision``: what a bfloat16 user gets, in closed loop, against bf16 AR and fp32 AR.

"Exact" is a float32/float64 promise: in bfloat16, Jacobi's window and AR's one-token pass round
differently, so now and then their argmaxes part (often at an exact bf16 tie) and the chunk differs. This
benchmark measures how often, where it matters: on the observations a policy meets in closed loop.

Each arm is a dtype, a decoder, eager or compiled, and optionally the LM head in float32
(``precision.float32_logits``), run on the same seeds, interleaved seed by seed. An arm with a reference
decodes every ``--shadow-every``-th observation it queried a second time with that reference (a separate
policy object: Jacobi against AR of the same dtype, head and compilation; bf16 AR against fp32 AR), and
counts the chunks whose tokens differ: the flip rate, with a 95% Wilson interval. Success gets the same
interval. Results are written after every seed (``precision_<env>.json``, ``.md``, ``.png``), so an
interrupted run keeps the seeds it finished (``"complete": false``).
"""

from __future__ import annotations

import argparse
import re
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..io import atomic_save_figure, atomic_write_json, atomic_write_text
from ..machine import machine_info
from ..policies import checkpoint_path, display_path
from .tables import markdown_rows, wilson_interval

__all__ = ["Arm", "DEFAULT_ARMS", "first_difference", "main", "markdown_table", "parse_arm", "run"]

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DEFAULT_ARMS = (
    "fp32-ar", "bf16-ar", "bf16-jacobi", "bf16-ar-f32head", "bf16-jacobi-f32head", "bf16-ar-compiled",
    "bf16-jacobi-compiled",
)  # fmt: skip
DEFAULT_POLICY = {"so101": "so101_pdvla_dagger", "aloha": "aloha_pdvla"}
_ARM = re.compile(r"(fp32|bf16)-(ar|jacobi)(-f32head)?(-compiled)?")


@dataclass(frozen=True)
class Arm:
    """One decoder: ``<fp32|bf16>-<ar|jacobi>[-f32head][-compiled]``."""

    dtype: str
    decoding: str
    float32_logits: bool = False
    compiled: bool = False

    @property
    def name(self) -> str:
        tail = ("-f32head" if self.float32_logits else "") + ("-compiled" if self.compiled else "")
        return f"{self.dtype}-{'ar' if self.decoding == 'autoregressive' else 'jacobi'}{tail}"

    @property
    def reference(self) -> Arm | None:
        """What its chunks are checked against: Jacobi against AR of the same kind, bf16 AR against fp32 AR."""
        if self.decoding == "jacobi":
            return Arm(self.dtype, "autoregressive", self.float32_logits, self.compiled)
        if self.dtype == "bf16":
            return Arm("fp32", "autoregressive")
        return None


def parse_arm(text: str) -> Arm:
    match = _ARM.fullmatch(text.strip())
    if match is None:
        raise argparse.ArgumentTypeError(
            f"arm {text!r}: write <fp32|bf16>-<ar|jacobi>[-f32head][-compiled], e.g. bf16-jacobi-f32head"
        )
    dtype, kind, head, compiled = match.groups()
    return Arm(dtype, "autoregressive" if kind == "ar" else "jacobi", bool(head), bool(compiled))


def _arms(text: str) -> list[Arm]:
    arms = [parse_arm(t) for t in text.split(",") if t.strip()]
    if not arms or len({a.name for a in arms}) != len(arms):
        raise argparse.ArgumentTypeError(f"--arms needs distinct arms, got {text!r}")
    return arms


class Policies:
    """One LeRobot policy object per (arm, role): arms never share decoding state, queues or compiled graphs."""

    def __init__(self, path: Path, init: str, refine: str) -> None:
        from ..policies import load_lerobot_policy

        self.path, self.init, self.refine = path, init, refine
        self._load = load_lerobot_policy
        self._made: dict[tuple[str, str], Any] = {}

    def get(self, arm: Arm, role: str) -> Any:
        key = (arm.name, role)
        if key not in self._made:
            policy = self._load(self.path)
            policy.to(DTYPES[arm.dtype])
            cfg = policy.config
            cfg.decoding, cfg.compile, cfg.float32_logits = arm.decoding, arm.compiled, arm.float32_logits
            cfg.horizon, cfg.horizon_auto, cfg.per_row = None, False, True
            jacobi = arm.decoding == "jacobi"
            cfg.init, cfg.refine = (self.init, self.refine) if jacobi else ("random", "none")
            policy.call_log = []
            self._made[key] = policy
        return self._made[key]


def _tokens(policy: Any) -> np.ndarray:
    return np.asarray(policy.call_log[-1]["token_ids"])


def _compute_s(stats: dict[str, Any]) -> float:
    return stats["prefill_time_s"] + stats["decode_time_s"] + stats["detokenize_time_s"]


@dataclass
class ArmLog:
    """What one arm's episodes and its reference's re-decodes left."""

    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    passes: list[int] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    reference_s: list[float] = field(default_factory=list)
    first_flip_positions: list[int] = field(default_factory=list)  # each flipped chunk's first differing token
    compared: int = 0
    flipped: int = 0
    flipped_episodes: int = 0


def first_difference(a: np.ndarray, b: np.ndarray) -> int | None:
    """Index of the first token where two chunks' ids differ (the shorter length if one is a prefix of the
    other); None when they are the same chunk."""
    a, b = np.asarray(a).reshape(-1), np.asarray(b).reshape(-1)
    n = min(len(a), len(b))
    diff = np.flatnonzero(a[:n] != b[:n])
    if len(diff):
        return int(diff[0])
    return None if len(a) == len(b) else n


def _episode(policies: Policies, arm: Arm, log: ArmLog, env: Any, seed: int, every: int) -> None:
    from ..sim.evaluate import rollout

    policy = policies.get(arm, "arm")
    reference = None if arm.reference is None else policies.get(arm.reference, f"reference of {arm.name}")
    queries, flips = [0], [0]

    def compare(batch: dict[str, Any]) -> None:
        queries[0] += 1
        if reference is None or (queries[0] - 1) % every:
            return
        with torch.no_grad():
            reference.predict_action_chunk(batch)
        log.compared += 1
        log.reference_s.append(_compute_s(reference.call_log[-1]))
        where = first_difference(_tokens(policy), _tokens(reference))
        if where is not None:
            log.flipped += 1
            flips[0] += 1
            log.first_flip_positions.append(where)

    result = rollout(policy, env, seed, on_query=compare)
    log.successes.append(bool(result.success))
    log.lengths.append(result.length)
    log.passes += [c["forward_passes"] for c in result.chunks]
    log.compute_s += [_compute_s(c) for c in result.chunks]
    log.flipped_episodes += flips[0] > 0
    policy.call_log.clear()
    if reference is not None:
        reference.call_log.clear()


def _warm_up(policies: Policies, arms: Sequence[Arm], env: Any, seed: int) -> dict[str, float]:
    """Compile each compiled decoder (arm or reference) on one untimed chunk, outside the episodes."""
    from ..sim.evaluate import policy_batch

    seconds = {}
    for arm in arms:
        for role, which in (("arm", arm), (f"reference of {arm.name}", arm.reference)):
            if which is None or not which.compiled:
                continue
            policy = policies.get(which, role)
            obs, _ = env.reset(seed=seed)
            start = time.perf_counter()
            with torch.no_grad():
                policy.predict_action_chunk(policy_batch(obs, env.task))
            seconds[f"{arm.name}: {role}"] = time.perf_counter() - start
            policy.reset()
            policy.forget()
            policy.call_log.clear()
    return seconds


def record(arm: Arm, log: ArmLog, seeds: Sequence[int]) -> dict[str, Any]:
    n, k = len(log.successes), sum(log.successes)
    low, high = wilson_interval(k, n)
    out: dict[str, Any] = {
        "arm": arm.name,
        "dtype": arm.dtype,
        "decoding": arm.decoding,
        "float32_logits": arm.float32_logits,
        "compiled": arm.compiled,
        "episodes": n,
        "seeds": list(seeds[:n]),
        "success_rate": k / n if n else None,
        "success_ci95": [low, high],
        "successes": log.successes,
        "avg_episode_length": float(np.mean(log.lengths)) if n else None,
        "chunks": len(log.passes),
        "forward_passes_per_chunk": float(np.mean(log.passes)) if log.passes else None,
        "chunk_compute_ms_median": 1e3 * statistics.median(log.compute_s) if log.compute_s else None,
        "hz": sum(log.lengths) / sum(log.compute_s) if log.compute_s else None,
        "reference": None if arm.reference is None else arm.reference.name,
    }
    if arm.reference is not None:
        flip_low, flip_high = wilson_interval(log.flipped, log.compared)
        out.update(
            compared_chunks=log.compared,
            flipped_chunks=log.flipped,
            flip_rate=log.flipped / log.compared if log.compared else None,
            flip_rate_ci95=[flip_low, flip_high],
            episodes_with_a_flip=log.flipped_episodes,
            first_flip_positions=log.first_flip_positions,
            reference_chunk_compute_ms_median=1e3 * statistics.median(log.reference_s) if log.reference_s else None,
        )
    return out


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    header = ("arm", "episodes", "success [95% CI]", "passes/chunk", "chunk ms (median)", "Hz", "checked against",
              "flipped chunks", "flip rate [95% CI]", "episodes with a flip")  # fmt: skip
    rows = []
    for r in records:
        ci = r["success_ci95"]
        success = f"{r['success_rate']:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if r["episodes"] else "-"
        flips = ("-",) * 3
        if r["reference"] is not None and r["compared_chunks"]:
            fl, fh = r["flip_rate_ci95"]
            flips = (f"{r['flipped_chunks']} / {r['compared_chunks']}", f"{r['flip_rate']:.3f} [{fl:.3f}, {fh:.3f}]",
                     f"{r['episodes_with_a_flip']} / {r['episodes']}")  # fmt: skip
        speed = [_cell(r[k], f) for k, f in (("forward_passes_per_chunk", ".2f"), ("chunk_compute_ms_median", ".1f"),
                                             ("hz", ".1f"))]  # fmt: skip
        rows.append((r["arm"], str(r["episodes"]), success, *speed, r["reference"] or "-", *flips))
    return markdown_rows(header, rows)


def plot(records: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Success with its interval per arm (left) and the flip rate against the arm's reference (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2), layout="constrained")
    names = [r["arm"] for r in records]
    x = np.arange(len(records))
    rate = np.array([r["success_rate"] or 0.0 for r in records])
    ci = np.array([r["success_ci95"] for r in records]).T
    left.bar(x, rate, color="tab:green")
    left.errorbar(x, rate, yerr=[rate - ci[0], ci[1] - rate], fmt="none", ecolor="k", capsize=4)
    left.set(ylabel="success (95% Wilson interval)", ylim=(0, 1.05))
    left.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
    flipped = [r for r in records if r["reference"] is not None and r["compared_chunks"]]
    fx = np.arange(len(flipped))
    frate = np.array([r["flip_rate"] for r in flipped])
    fci = np.array([r["flip_rate_ci95"] for r in flipped]).T.reshape(2, -1)
    right.bar(fx, frate, color="tab:red")
    right.errorbar(fx, frate, yerr=[frate - fci[0], fci[1] - frate], fmt="none", ecolor="k", capsize=4)
    right.set(ylabel="chunks whose tokens differ from the reference")
    right.set_xticks(fx, [f"{r['arm']}\nvs {r['reference']}" for r in flipped], rotation=35, ha="right", fontsize=7)
    fig.suptitle(title, fontsize=10)
    return atomic_save_figure(fig, path)


def run(
    env_name: str, policy_path: Path, arms: Sequence[Arm], seeds: Sequence[int], out: Path, every: int,
    init: str = "warm_start", refine: str = "ngram",
) -> list[dict[str, Any]]:  # fmt: skip
    """Every arm on every seed, interleaved; the records are rewritten after each seed."""
    from ..sim.tasks import sim_env

    policies = Policies(policy_path, init, refine)
    logs = {a.name: ArmLog() for a in arms}
    env = sim_env(env_name).make()
    stem = out / f"precision_{env_name}"
    header = {
        "machine": machine_info(), "env": env_name, "policy": display_path(policy_path), "jacobi_init": init,
        "jacobi_refine": refine, "shadow_every": every, "regime": "CPU, one thread; bf16 without native bf16 units",
    }  # fmt: skip
    started = time.time()
    header["warmup_s"] = _warm_up(policies, arms, env, int(seeds[0]))
    bar = tqdm(total=len(seeds) * len(arms), desc=f"precision {env_name}")
    records: list[dict[str, Any]] = []
    try:
        for done, seed in enumerate(seeds, 1):
            for arm in arms:
                bar.set_postfix(seed=seed, arm=arm.name)
                _episode(policies, arm, logs[arm.name], env, int(seed), every)
                bar.update()
            records = [record(a, logs[a.name], seeds) for a in arms]
            payload = {**header, "complete": done == len(seeds), "elapsed_s": time.time() - started, "arms": records}
            atomic_write_json(stem.with_suffix(".json"), payload)
            atomic_write_text(stem.with_suffix(".md"), markdown_table(records))
        plot(records, stem.with_suffix(".png"), f"{env_name} ({display_path(policy_path)}): bf16 against fp32")
    finally:
        bar.close()
        env.close()
    return records


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(prog="pdvla bench precision", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="so101", choices=sorted(DEFAULT_POLICY))
    p.add_argument("--policy", type=Path, default=None, help="a pdvla checkpoint (default: the env's shipped one)")
    p.add_argument("--arms", type=_arms, default=list(map(parse_arm, DEFAULT_ARMS)),
                   help=f"comma-separated (default: {','.join(DEFAULT_ARMS)})")  # fmt: skip
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--shadow-every", type=int, default=1, help="re-decode every k-th queried observation")
    p.add_argument("--init", default="warm_start", help="Jacobi's init (the policy config's names)")
    p.add_argument("--refine", default="ngram", choices=("none", "ngram"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = p.parse_args(argv)
    if args.episodes < 1 or args.shadow_every < 1:
        p.error("--episodes and --shadow-every must be >= 1")
    policy = args.policy or checkpoint_path(DEFAULT_POLICY[args.env])
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    args.out.mkdir(parents=True, exist_ok=True)
    records = run(args.env, policy, args.arms, seeds, args.out, args.shadow_every, args.init, args.refine)
    print(markdown_table(records))
    return records
