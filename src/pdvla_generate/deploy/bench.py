"""``pdvla deploy bench``: AR against Jacobi through LeRobot's deployment tools, at the robot's real rate.

Two deployments of one policy on the sim robot (``--robot.type=pdvla_sim``, wall-clock paced):

* ``sync``: ``lerobot-rollout --inference.type=sync`` (through :mod:`.rollout`, for its latency probe);
* ``rtc``: ``lerobot-rollout --inference.type=rtc``, LeRobot's real-time chunking thread (a new chunk is
  decoded while the queue holds at most ``--rtc-queue-threshold`` actions; the actions that ran during
  decoding are skipped);
* ``async``: LeRobot's policy server (our launcher, :mod:`.server`, given the decoder as ``--policy.*``) and
  robot client (:mod:`.client`), two processes talking gRPC over 127.0.0.1: with our defaults (chunks
  numbered from the next tick, no similarity filter, ``latest_only``) or, ``--lerobot-defaults``, LeRobot's
  (``--lerobot_timing=true``, ``weighted_average``).

For each, the same seeds run with greedy autoregressive decoding and with Jacobi (warm start + n-gram
pool: exact, so the chunks are the same tokens; only their timing differs), in blocks of seeds that
alternate between the two so drifting machine load hits both alike. Per deployment and decoder:
success, the latency from observation to chunk (median, p90), the control rate achieved (actions
applied per second), and the stalls (ticks the robot held still because no action was there).

Writes ``NAME.json`` (``--name``, default ``deployment``: machine, settings, every episode and latency), ``NAME.md`` and
``NAME_latency.png``, each atomically. Every run's own records stay under ``--work-dir``.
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
MODES = ("sync", "rtc", "async")
CLIENTS = {
    False: "ours (chunk_size_threshold 0.5, latest_only, chunks from the next tick, no similarity filter)",
    True: "LeRobot defaults (chunk_size_threshold 0.5, weighted_average, its chunk numbering and similarity filter)",
}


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
    lerobot_defaults: bool = False  # the async pair with LeRobot's timing and blending instead of ours
    rtc_queue_threshold: int = 2
    chunk_size_threshold: float = 0.5  # the async client asks for a chunk once its queue is this full or less

    def robot_args(self) -> list[str]:
        return ["--robot.type=pdvla_sim", f"--robot.sim={self.sim}", f"--robot.seed={self.seed}",
                f"--robot.episodes={self.episodes}", f"--robot.episode_ticks={self.episode_ticks}",
                f"--robot.record_dir={self.record_dir}"]  # fmt: skip

    def decoder_args(self) -> list[str]:
        return [f"--policy.{key}={value}" for key, value in self.decoder.items()]

    def first_episode_s(self) -> float:
        """How long the first episode may take, loading included, before the run counts as stuck."""
        return 180.0 + 3 * (self.episode_ticks or 400) / self.fps

    def logged(self, stage: str, command: list[str]) -> None:
        """Run ``command`` to its end, its output in ``<stage>.log``; a run whose robot never finishes an episode
        is stopped with an error instead of waiting forever."""
        with open(self.record_dir / f"{stage}.log", "w") as log:
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=self.record_dir)
        deadline = time.monotonic() + self.first_episode_s()
        while process.poll() is None:
            if not (self.record_dir / "episodes.json").exists() and time.monotonic() > deadline:
                process.kill()
                process.wait()
                raise RuntimeError(
                    f"{self.record_dir}: no episode finished in {self.first_episode_s():.0f} s, so the robot never got "
                    "an action. With --modes rtc, LeRobot 0.6.1 drops the actions that ran during decoding even when "
                    "none ran: a chunk that takes longer to decode than it lasts is dropped whole, every time"
                )  # fmt: skip
            time.sleep(1.0)
        if process.returncode != 0:
            raise subprocess.CalledProcessError(process.returncode, command)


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


def run_rollout(run: Deployment, mode: str) -> list[float]:
    """``lerobot-rollout --inference.type=sync|rtc`` (with the latency probe); the chunk latencies (s)."""
    inference = [f"--inference.type={mode}"]
    if mode == "rtc":
        inference.append(f"--inference.queue_threshold={run.rtc_queue_threshold}")
    run.logged("rollout", _python("pdvla_generate.deploy.rollout", *run.robot_args(), f"--policy.path={run.policy}",
                               *run.decoder_args(), *inference, f"--fps={run.fps}",
                               "--return_to_initial_position=false", "--play_sounds=false"))  # fmt: skip
    return _read(run.record_dir / "rollout.json", "latency_s")


FAULTS = ("server_restart", "client_kill", "slow_network")
NETWORK_DELAY_S = 0.05  # slow_network: each way, so a round trip costs 100 ms more


def _start_server(run: Deployment, port: int) -> subprocess.Popen:
    stock = ["--lerobot_timing=true"] if run.lerobot_defaults else []
    command = _python("pdvla_generate.deploy.server", f"--port={port}", f"--fps={run.fps}", *run.decoder_args(),
                      f"--checkpoint_dir={Path(run.policy).parent}", *stock)  # fmt: skip
    with open(run.record_dir / "server.log", "a") as server_log:  # a restarted server adds to the same log
        server = subprocess.Popen(command, stdout=server_log, stderr=subprocess.STDOUT, env=run.env,
                                  cwd=run.record_dir)  # LeRobot's own logs/ go beside the run's records
    wait_for_port(port, server)
    return server


def _start_client(run: Deployment, port: int, resume: bool = False) -> subprocess.Popen:
    blend = "weighted_average" if run.lerobot_defaults else "latest_only"
    command = _python("pdvla_generate.deploy.client", *run.robot_args(), f"--robot.resume={str(resume).lower()}",
                      f"--server_address=127.0.0.1:{port}", "--policy_type=pdvla",
                      f"--pretrained_name_or_path={run.policy}", f"--actions_per_chunk={run.chunk}",
                      f"--fps={run.fps}", f"--record_dir={run.record_dir}", f"--aggregate_fn_name={blend}",
                      f"--chunk_size_threshold={run.chunk_size_threshold}")  # fmt: skip
    with open(run.record_dir / "client.log", "a") as log:
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=run.env, cwd=run.record_dir)


def _mid_episode(run: Deployment, process: subprocess.Popen, timeout_s: float = 600.0) -> None:
    """Wait until the first episode is recorded and the second has run 20 ticks (or half of a short one)."""
    deadline = time.monotonic() + timeout_s
    while not (run.record_dir / "episodes.json").exists():
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{run.record_dir}: no episode finished before the fault; see client.log")
        time.sleep(0.1)
    ticks = min(20, run.episode_ticks // 2) if run.episode_ticks else 20
    time.sleep(ticks / run.fps)  # that far into the next episode


def run_async(run: Deployment, fault: str | None = None) -> tuple[list[float], dict[str, Any]]:
    """The policy server and robot client over 127.0.0.1; the latencies (s) the client saw, and what the
    fault did (``server_restart``: killed 20 ticks into the second episode and started again a second
    later; ``client_kill``: the client (and with it the sim robot) killed there and started again with
    ``--robot.resume``, so the episode it was in runs again; ``slow_network``: everything through a
    :class:`~.faults.DelayProxy`)."""
    from contextlib import nullcontext

    from .faults import DelayProxy

    port, events = free_port(), {}
    server = _start_server(run, port)
    client: subprocess.Popen | None = None
    try:
        with DelayProxy(port, NETWORK_DELAY_S) if fault == "slow_network" else nullcontext() as proxy:
            target = port if proxy is None else proxy.port
            client = _start_client(run, target)
            if fault == "server_restart":
                _mid_episode(run, client)
                server.kill()
                server.wait(timeout=30)
                time.sleep(1.0)
                server = _start_server(run, port)
            elif fault == "client_kill":
                _mid_episode(run, client)
                client.kill()
                client.wait(timeout=30)
                events["episodes_kept"] = len(_read(run.record_dir / "episodes.json", "episodes"))
                client = _start_client(run, target, resume=True)
            if client.wait(timeout=3600) != 0:
                raise RuntimeError(f"{run.record_dir}: the client exited with code {client.returncode}; "
                                   "see client.log")  # fmt: skip
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        server.terminate()
        server.wait(timeout=30)
    record = json.loads((run.record_dir / "client.json").read_text())
    events.update(outages_s=record["outages"], client_starts=record.get("starts", 1),
                  stale_chunks=record.get("stale_chunks", 0))  # fmt: skip
    return record["latency_s"], events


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
        f"Async client and server: {report['settings'].get('client', '-')}.",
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
    if report.get("faults"):
        lines += ["", "Faults (async pair, our settings; each run's seeds all recorded, in order):", "",
                  "| fault | decoder | episodes | success | outages (s) | client starts | stalls | latency p50 (ms) |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for row in report["faults"]:
            outages = ", ".join(f"{v:.1f}" for v in row["outages_s"]) or "-"
            lines.append(
                f"| {row['fault']} | {row['decoder']} | {row['episodes']}/{row['planned']} | "
                f"{cell(row['success'], 2)} | {outages} | {row['client_starts']} | "
                f"{cell(100 * row['stall_fraction'])} % | {cell(row['latency_ms_p50'])} |"
            )
    return "\n".join(lines) + "\n"


def plot_latency(report: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in MODES if any(r["mode"] == m and "fault" not in r for r in report["runs"])]
    fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 3.6), squeeze=False)
    for ax, mode in zip(axes[0], modes):
        data, labels = [], []
        for decoder in DECODERS:
            values = [1000 * v for r in report["runs"] if r["mode"] == mode and r["decoder"] == decoder
                      and "fault" not in r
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
    def row(mine: list[dict[str, Any]]) -> dict[str, Any]:
        episodes, latency = [e for r in mine for e in r["episodes"]], [v for r in mine for v in r["latency_s"]]
        return summarize(episodes, latency, settings["fps"])

    summary = [
        {"mode": mode, "decoder": decoder, **row([r for r in runs if (r["mode"], r["decoder"]) == (mode, decoder)
                                                  and "fault" not in r])}
        for mode in modes for decoder in DECODERS
    ]  # fmt: skip
    faults = [
        {"fault": r["fault"], "decoder": r["decoder"], "planned": len(r["seeds"]), **r["events"], **row([r])}
        for r in runs if "fault" in r
    ]  # fmt: skip
    created = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return {"machine": machine, "created": created, "settings": settings, "summary": summary, "faults": faults,
            "runs": runs}  # fmt: skip


def _command(argv: Sequence[str]) -> str:
    """The command line as records keep it: no absolute path of this machine."""
    def shown(arg: str) -> str:
        key, sep, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
        return key + sep + (display_path(value) if os.path.isabs(value) else value)

    return " ".join(["pdvla deploy bench", *map(shown, argv)])


SAME_BENCH = ("policy", "sim", "fps", "seeds", "block", "episode_ticks", "decoders", "client")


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
    parser.add_argument("--out", default="benchmarks/results", help="NAME.{json,md} and the plot go here")
    parser.add_argument("--name", default="deployment", help="the records' file name (NAME.json, NAME.md, "
                        "NAME_latency.png)")  # fmt: skip
    parser.add_argument("--rtc-queue-threshold", type=int, default=2,
                        help="rtc: decode the next chunk once the queue holds at most this many actions")
    parser.add_argument("--work-dir", default="outputs/deployment", help="each run's records and logs")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (OMP_NUM_THREADS)")
    parser.add_argument("--episode-ticks", type=int, default=0, help="end episodes after N ticks (0: the task's limit)")
    parser.add_argument("--lerobot-defaults", action="store_true",
                        help="the async pair with LeRobot's timing and blending (chunk_size_threshold 0.5, "
                             "weighted_average, its similarity filter and chunk numbering) instead of ours")
    parser.add_argument("--chunk-size-threshold", type=float, default=0.5,
                        help="async: the client sends observations once its queue is at most this fraction of a "
                             "chunk (LeRobot's default 0.5; 1.0 keeps the server decoding back to back)")
    parser.add_argument("--faults", default="", help="also async runs (Jacobi) with these faults, comma-separated, of: "
                        + ", ".join(FAULTS))  # fmt: skip
    parser.add_argument("--fault-seeds", type=int, default=3, help="seeds per fault run (the first ones)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the runs that a cut-off bench with the same settings finished")
    args = parser.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        parser.error(f"unknown --modes {unknown}; choose from {list(MODES)}")
    if not modes and not args.faults.strip():
        parser.error("--modes is empty and no --faults are given: nothing to run")
    faults = [f.strip() for f in args.faults.split(",") if f.strip()]
    if sorted(set(faults) - set(FAULTS)):
        parser.error(f"unknown --faults {sorted(set(faults) - set(FAULTS))}; choose from {list(FAULTS)}")
    if faults and not 2 <= args.fault_seeds <= args.seeds:
        parser.error("--fault-seeds must be at least 2 (a fault lands in the second episode) and at most --seeds")
    if args.seeds < 1 or args.block < 1:
        parser.error("--seeds and --block must be >= 1")
    if not 0 <= args.chunk_size_threshold <= 1:
        parser.error("--chunk-size-threshold must be within [0, 1] (a fraction of a chunk)")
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
    jobs = [(mode, block, decoder, None) for mode in modes for block in blocks for decoder in DECODERS]
    jobs += [("async", seeds[: args.fault_seeds], "Jacobi", fault) for fault in faults]  # the decoder we advise

    from ..machine import machine_info

    machine = {**machine_info(), "torch_threads": args.threads}
    settings = {"policy": policy.name, "sim": args.sim, "fps": fps, "seeds": seeds, "block": args.block,
                "episode_ticks": args.episode_ticks or None, "decoders": DECODERS,
                "client": CLIENTS[args.lerobot_defaults].replace("0.5", str(args.chunk_size_threshold), 1),
                "rtc_queue_threshold": args.rtc_queue_threshold,
                "command": _command(sys.argv[1:] if argv is None else argv)}  # fmt: skip
    partial = work / f"{args.name}.partial.json"
    runs = resumed_runs(partial, settings) if args.resume else []
    done = {(r["mode"], r["decoder"], tuple(r["seeds"]), r.get("fault")) for r in runs}
    jobs = [job for job in jobs if (job[0], job[2], tuple(job[1]), job[3]) not in done]
    if runs:
        print(f"resuming: {len(runs)} runs kept from {display_path(str(partial))}, {len(jobs)} to go")
    for mode, block, decoder, fault in tqdm(jobs, desc="deployment runs", unit="run"):
        record_dir = work / f"{mode}_{decoder}_{block[0]}{'_' + fault if fault else ''}"
        if record_dir.exists():
            shutil.rmtree(record_dir)
        record_dir.mkdir(parents=True)
        run = Deployment(policy, DECODERS[decoder], args.sim, fps, int(config["chunk_size"]), block[0], len(block),
                         record_dir, env, args.episode_ticks, args.lerobot_defaults,
                         args.rtc_queue_threshold, args.chunk_size_threshold)  # fmt: skip
        latency, events = run_async(run, fault) if mode == "async" else (run_rollout(run, mode), {})
        episodes = _read(record_dir / "episodes.json", "episodes")
        if len(episodes) != len(block):
            raise RuntimeError(f"{record_dir}: {len(episodes)} of {len(block)} episodes recorded; see its logs")
        runs.append({"mode": mode, "decoder": decoder, "seeds": block, "episodes": episodes, "latency_s": latency,
                     **({"fault": fault, "events": events} if fault else {})})  # fmt: skip
        atomic_write_json(partial, build_report(machine, settings, modes, runs))  # so far

    report = build_report(machine, settings, modes, runs)
    out = Path(args.out)
    atomic_write_json(out / f"{args.name}.json", report)
    atomic_write_text(out / f"{args.name}.md", markdown_table(report))
    if report["summary"]:  # fault runs alone: their table says it all
        plot_latency(report, out / f"{args.name}_latency.png")
    print(markdown_table(report))
