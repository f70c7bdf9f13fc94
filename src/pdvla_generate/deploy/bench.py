"""``pdvla deploy bench``: AR against Jacobi through LeRobot's deployment tools, at the robot's real rate.

Two deployments of one policy on the sim robot (``--robot.type=pdvla_sim``, wall-clock paced):

* ``sync``: ``lerobot-rollout --inference.type=sync`` (through :mod:`.rollout`, for its latency probe);
* ``async``: LeRobot's policy server (our launcher, :mod:`.server`, given the decoder as ``--policy.*``) and
  robot client (:mod:`.client`), two processes talking gRPC over 127.0.0.1, LeRobot's default client settings.

For each, the same seeds run with greedy autoregressive decoding and with Jacobi (warm start + n-gram
pool: exact, so the chunks are the same tokens; only their timing differs), in blocks of seeds that
alternate between the two so drifting machine load hits both alike. Per deployment and decoder:
success, the latency from observation to chunk (median, p90), the control rate achieved (actions
applied per second), and the stalls (ticks the robot held still because no action was there).

Writes ``deployment.json`` (machine, settings, every episode and latency), ``deployment.md`` and
``deployment_latency.png``, each atomically. Every run's own records stay under ``--work-dir``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..io import atomic_save_figure, atomic_write_json, atomic_write_text
from ..policies import display_path

__all__ = [
    "DECODERS",
    "MODES",
    "Deployment",
    "build_report",
    "free_port",
    "main",
    "markdown_table",
    "resumed_runs",
    "summarize",
    "wait_for_port",
]

DECODERS: dict[str, dict[str, Any]] = {
    "AR": {"decoding": "autoregressive"},
    "Jacobi": {"decoding": "jacobi", "init": "warm_start", "refine": "ngram"},
}
MODES = ("sync", "async")


def _python(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


@dataclass(frozen=True)
class Deployment:
    """One run: a policy and decoder on the sim robot, ``episodes`` seeds from ``seed``, records in ``record_dir``."""

    policy: Path
    decoder: dict[str, Any]
    sim: str
    fps: int
    chunk: int
    seed: int
    episodes: int
    record_dir: Path
    env: dict[str, str]
    episode_ticks: int = 0

    def robot_args(self) -> list[str]:
        return ["--robot.type=pdvla_sim", f"--robot.sim={self.sim}", f"--robot.seed={self.seed}",
                f"--robot.episodes={self.episodes}", f"--robot.episode_ticks={self.episode_ticks}",
                f"--robot.record_dir={self.record_dir}"]  # fmt: skip

    def decoder_args(self) -> list[str]:
        return [f"--policy.{key}={value}" for key, value in self.decoder.items()]

    def logged(self, stage: str, command: list[str]) -> None:
        with open(self.record_dir / f"{stage}.log", "w") as log:
            subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=self.record_dir)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for_port(port: int, process: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the policy server exited with code {process.returncode} before listening")
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"the policy server did not listen on 127.0.0.1:{port} in {timeout_s:.0f} s")


def run_sync(run: Deployment) -> list[float]:
    """``lerobot-rollout --inference.type=sync`` (with the latency probe); the chunk latencies (s)."""
    run.logged("rollout", _python("pdvla_generate.deploy.rollout", *run.robot_args(), f"--policy.path={run.policy}",
                               *run.decoder_args(), f"--fps={run.fps}", "--return_to_initial_position=false",
                               "--play_sounds=false"))  # fmt: skip
    return _read(run.record_dir / "rollout.json", "latency_s")


def run_async(run: Deployment) -> list[float]:
    """The policy server and robot client over 127.0.0.1; the latencies (s) the client saw."""
    port = free_port()
    command = _python("pdvla_generate.deploy.server", f"--port={port}", f"--fps={run.fps}", *run.decoder_args(),
                      f"--checkpoint_dir={Path(run.policy).parent}")
    with open(run.record_dir / "server.log", "w") as server_log:
        server = subprocess.Popen(command, stdout=server_log, stderr=subprocess.STDOUT, env=run.env,
                                  cwd=run.record_dir)  # LeRobot's own logs/ go beside the run's records
        try:
            wait_for_port(port, server)
            run.logged("client", _python("pdvla_generate.deploy.client", *run.robot_args(),
                                      f"--server_address=127.0.0.1:{port}", "--policy_type=pdvla",
                                      f"--pretrained_name_or_path={run.policy}", f"--actions_per_chunk={run.chunk}",
                                      f"--fps={run.fps}", f"--record_dir={run.record_dir}"))  # fmt: skip
        finally:
            server.terminate()
            server.wait(timeout=30)
    return _read(run.record_dir / "client.json", "latency_s")


def _quantile(values: Sequence[float], q: float) -> float | None:
    return float(np.quantile(values, q)) if len(values) else None


def summarize(episodes: Sequence[dict[str, Any]], latency_s: Sequence[float], fps: float) -> dict[str, Any]:
    """Success, latency (ms), achieved rate and stalls of one deployment and decoder. An episode's
    ``wall_s`` runs from its first step to its last; its ticks span one more tick's time."""
    ticks = sum(e["ticks"] for e in episodes)
    stalls = sum(e["stalls"] for e in episodes)
    wall = sum(e["wall_s"] + 1 / fps for e in episodes)
    ages = [e["frame_age_ms"] for e in episodes if e.get("frame_age_ms") is not None]
    return {
        "episodes": len(episodes),
        "success": float(np.mean([e["success"] for e in episodes])) if episodes else None,
        "chunks": len(latency_s),
        "latency_ms_p50": None if not latency_s else 1000 * _quantile(latency_s, 0.5),
        "latency_ms_p90": None if not latency_s else 1000 * _quantile(latency_s, 0.9),
        "latency_ms_max": None if not latency_s else 1000 * max(latency_s),
        "achieved_hz": (ticks - stalls) / wall if wall else None,
        "stall_fraction": stalls / ticks if ticks else None,
        "frame_age_ms_p50": float(np.median(ages)) if ages else None,
    }


def markdown_table(report: dict[str, Any]) -> str:
    rate = report["settings"]["fps"]
    lines = [
        f"Sim robot `{report['settings']['sim']}` at its real rate ({rate} Hz), policy "
        f"`{report['settings']['policy']}`, seeds {report['settings']['seeds'][0]}..{report['settings']['seeds'][-1]}; "
        f"{report['machine']['cpu_count']} CPU cores, {report['machine']['torch_threads']} torch thread per process.",
        "",
        "| deployment | decoder | episodes | success | latency p50 (ms) | p90 (ms) | achieved Hz | stalls "
        "| frame age (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(value: float | None, digits: int = 1) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    for row in report["summary"]:
        lines.append(
            f"| {row['mode']} | {row['decoder']} | {row['episodes']} | {cell(row['success'], 2)} | "
            f"{cell(row['latency_ms_p50'])} | {cell(row['latency_ms_p90'])} | {cell(row['achieved_hz'], 2)} | "
            f"{cell(100 * row['stall_fraction'] if row['stall_fraction'] is not None else None)} % | "
            f"{cell(row['frame_age_ms_p50'])} |"
        )
    return "\n".join(lines) + "\n"


def plot_latency(report: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in MODES if any(r["mode"] == m for r in report["runs"])]
    fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 3.6), squeeze=False)
    for ax, mode in zip(axes[0], modes):
        data, labels = [], []
        for decoder in DECODERS:
            values = [1000 * v for r in report["runs"] if r["mode"] == mode and r["decoder"] == decoder
                      for v in r["latency_s"]]
            if values:
                data.append(values)
                labels.append(f"{decoder} (n={len(values)})")
        ax.violinplot(data, showmedians=True)
        ax.set_xticks(range(1, len(labels) + 1), labels)
        ax.set_ylabel("observation to chunk (ms)")
        ax.set_title(f"{mode}: {report['settings']['sim']} at {report['settings']['fps']} Hz")
        ax.axhline(1000 / report["settings"]["fps"], color="gray", linestyle=":", label="one control tick")
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return atomic_save_figure(fig, path)


def build_report(machine: dict[str, Any], settings: dict[str, Any], modes: Sequence[str],
                 runs: list[dict[str, Any]]) -> dict[str, Any]:  # fmt: skip
    """The JSON record: the machine, the settings, a summary row per deployment and decoder, every run."""
    summary = []
    for mode in modes:
        for decoder in DECODERS:
            mine = [r for r in runs if r["mode"] == mode and r["decoder"] == decoder]
            episodes, latency = [e for r in mine for e in r["episodes"]], [v for r in mine for v in r["latency_s"]]
            summary.append({"mode": mode, "decoder": decoder, **summarize(episodes, latency, settings["fps"])})
    created = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return {"machine": machine, "created": created, "settings": settings, "summary": summary, "runs": runs}


def _command(argv: Sequence[str]) -> str:
    """The command line as records keep it: no absolute path of this machine."""
    def shown(arg: str) -> str:
        key, sep, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
        return key + sep + (display_path(value) if os.path.isabs(value) else value)

    return " ".join(["pdvla deploy bench", *map(shown, argv)])


SAME_BENCH = ("policy", "sim", "fps", "seeds", "block", "episode_ticks", "decoders")


def resumed_runs(partial: Path, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The finished runs of a cut-off bench, if it measured the same thing (else a clear error, nothing kept)."""
    if not partial.exists():
        return []
    earlier = json.loads(partial.read_text())
    differ = [key for key in SAME_BENCH if earlier["settings"].get(key) != settings[key]]
    if differ:
        raise SystemExit(f"--resume: {partial} was a bench with other {differ}; "
                         "run without --resume to start again, or with the settings it had")  # fmt: skip
    return earlier["runs"]


def _read(path: Path, key: str) -> list:
    return json.loads(path.read_text())[key] if path.exists() else []


def main(argv: Sequence[str] | None = None) -> None:
    from ..policies import checkpoint_path
    from .sim_specs import SIM_SPECS

    parser = argparse.ArgumentParser(prog="pdvla deploy bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", default="so101_pdvla_dagger", help="a shipped checkpoint's name or a folder")
    parser.add_argument("--sim", default="so101", choices=sorted(SIM_SPECS))
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=9000)
    parser.add_argument("--block", type=int, default=10, help="seeds per run; runs alternate AR and Jacobi")
    parser.add_argument("--modes", default="sync,async", help="comma-separated, of: " + ", ".join(MODES))
    parser.add_argument("--out", default="benchmarks/results", help="deployment.{json,md} and the plot go here")
    parser.add_argument("--work-dir", default="outputs/deployment", help="each run's records and logs")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (OMP_NUM_THREADS)")
    parser.add_argument("--episode-ticks", type=int, default=0, help="end episodes after N ticks (0: the task's limit)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the runs that a cut-off bench with the same settings finished")
    args = parser.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        parser.error(f"unknown --modes {unknown}; choose from {list(MODES)}")
    if args.seeds < 1 or args.block < 1:
        parser.error("--seeds and --block must be >= 1")
    if args.episode_ticks < 0:
        parser.error("--episode-ticks must be >= 0")

    policy = (Path(args.policy) if Path(args.policy).is_dir() else checkpoint_path(args.policy)).resolve()
    config = json.loads((policy / "config.json").read_text())
    fps = SIM_SPECS[args.sim]().fps
    work = Path(args.work_dir).resolve()  # each run's processes work inside its own folder
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads),
           "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    blocks = [seeds[i : i + args.block] for i in range(0, len(seeds), args.block)]
    jobs = [(mode, block, decoder) for mode in modes for block in blocks for decoder in DECODERS]

    from ..machine import machine_info

    machine = {**machine_info(), "torch_threads": args.threads}
    settings = {"policy": policy.name, "sim": args.sim, "fps": fps, "seeds": seeds, "block": args.block,
                "episode_ticks": args.episode_ticks or None, "decoders": DECODERS,
                "client": "LeRobot defaults (chunk_size_threshold 0.5, weighted_average)",
                "command": _command(sys.argv[1:] if argv is None else argv)}  # fmt: skip
    partial = work / "deployment.partial.json"
    runs = resumed_runs(partial, settings) if args.resume else []
    done = {(r["mode"], r["decoder"], tuple(r["seeds"])) for r in runs}
    jobs = [job for job in jobs if (job[0], job[2], tuple(job[1])) not in done]
    if runs:
        print(f"resuming: {len(runs)} runs kept from {display_path(str(partial))}, {len(jobs)} to go")
    for mode, block, decoder in tqdm(jobs, desc="deployment runs", unit="run"):
        record_dir = work / f"{mode}_{decoder}_{block[0]}"
        if record_dir.exists():
            shutil.rmtree(record_dir)
        record_dir.mkdir(parents=True)
        run = Deployment(policy, DECODERS[decoder], args.sim, fps, int(config["chunk_size"]), block[0], len(block),
                         record_dir, env, args.episode_ticks)  # fmt: skip
        latency = run_sync(run) if mode == "sync" else run_async(run)
        episodes = _read(record_dir / "episodes.json", "episodes")
        if len(episodes) != len(block):
            raise RuntimeError(f"{record_dir}: {len(episodes)} of {len(block)} episodes recorded; see its logs")
        runs.append({"mode": mode, "decoder": decoder, "seeds": block, "episodes": episodes, "latency_s": latency})
        atomic_write_json(partial, build_report(machine, settings, modes, runs))  # so far

    report = build_report(machine, settings, modes, runs)
    out = Path(args.out)
    atomic_write_json(out / "deployment.json", report)
    atomic_write_text(out / "deployment.md", markdown_table(report))
    plot_latency(report, out / "deployment_latency.png")
    print(markdown_table(report))
