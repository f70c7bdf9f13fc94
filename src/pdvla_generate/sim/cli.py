"""``pdvla sim {record,dagger,train,distill,train-guess,eval,demo}``: demonstrations, training, AR-vs-Jacobi evaluation.

    pdvla sim record --env so101 --episodes 400 --out data/so101_pick_place
    pdvla sim record --env metaworld --tasks mt10 --episodes 30 --out data/metaworld_mt10
    pdvla sim record --env libero --tasks libero_object --episodes 20 --first-seed 10 --out data/libero_object
    pdvla sim dagger --policy runs/so101/lerobot --episodes 100 --out data/so101_dagger
    pdvla sim train --dataset data/so101_pick_place --out runs/so101 --steps 3000
    pdvla sim distill --policy runs/so101/lerobot --dataset data/so101_pick_place --out runs/so101_distill
    pdvla sim train-guess --policy runs/so101/lerobot --dataset data/so101_pick_place
    pdvla sim eval --run so101=runs/so101/lerobot --run aloha=runs/aloha/lerobot --episodes 50
    pdvla sim demo          # the shipped checkpoint, a few episodes per setting, prints the table

``train`` uses the package's accelerate trainer and exports a LeRobot checkpoint
(``<out>/lerobot``: ``config.json`` + ``model.safetensors``) that ``lerobot-eval --policy.path``
loads as well; ``lerobot-train --policy.type=pdvla`` trains the same policy through LeRobot.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..policies import checkpoint_path, display_path, load_lerobot_policy, load_vla
from .options import dataset_root, positive_int
from .tasks import ENVS, sim_env
from .train import export_lerobot, train_policy

__all__ = ["SHIPPED_CHECKPOINT", "main"]

# The best closed-loop policy (DAgger on the stateless labeller); ``so101_pdvla`` is the behaviour-cloned
# one that ``pdvla bench`` and the distilled and draft checkpoints come from.
SHIPPED_CHECKPOINT = checkpoint_path("so101_pdvla_dagger")


# --------------------------------------------------------------------------------------------------
# record
# --------------------------------------------------------------------------------------------------


def print_summary(summary: Any) -> None:
    """A ``RecordSummary`` as JSON on stdout."""
    print(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in vars(summary).items()}, indent=2))


TASKS_HELP = (
    "metaworld: tasks or groups (mt10, easy, reach-v3, ...), comma-separated; libero: a suite, or SUITE/ID,ID "
    "(libero_object/0,3); episodes are per task"
)
MULTI_TASK = ("metaworld", "libero")


def live_envs(args: argparse.Namespace, episodes: int) -> tuple[Callable[[int], Any], range, Callable[[], None]]:
    """The env each seed runs in, the seeds and how to close them: one env (``episodes`` seeds), or for
    Meta-World and LIBERO one per task of ``--tasks`` (``episodes`` per task, seed i on task i % n; LIBERO's
    ``--first-seed`` is the first of its fixed init states)."""
    if args.env in MULTI_TASK:
        try:
            if args.env == "metaworld":
                from .metaworld import TaskCycle

                cycle: Any = TaskCycle(args.tasks or "mt10", args.first_seed, image_size=args.image_size)
            else:
                from .libero import LiberoCycle

                cycle = LiberoCycle(args.tasks or "libero_object", args.first_seed, image_size=args.image_size)
            seeds = cycle.seeds(episodes)
        except ValueError as err:
            raise SystemExit(f"pdvla sim {args.command}: {err}") from err
        return cycle.env_for, seeds, cycle.close
    if args.tasks is not None:
        raise SystemExit(f"--tasks is for --env {' or '.join(MULTI_TASK)}; {args.env} has one task")
    live = sim_env(args.env).make(**({"image_size": args.image_size} if args.env == "so101" else {}))
    return lambda _: live, range(args.first_seed, args.first_seed + episodes), live.close


def record(args: argparse.Namespace) -> None:
    from .record import record_dataset

    env = sim_env(args.env)
    if args.expert != "controller" and args.env != "so101":
        raise SystemExit(f"--expert {args.expert} exists for so101 only")
    options = {"noise": args.noise, "expert": args.expert} if args.env == "so101" else {}
    if args.env == "aloha":  # its expert builds its own envs: a mocap one to plan, the joint one to replay
        collect, seeds, close = env.collect, range(args.first_seed, args.first_seed + args.episodes), lambda: None
    else:
        env_for, seeds, close = live_envs(args, args.episodes)
        collect = lambda s: env.collect(s, env_for(s), **options)  # noqa: E731
    try:
        summary = record_dataset(collect, seeds, args.out, env.repo_id, env.fps, env.robot_type, args.videos)
    finally:
        close()
    print_summary(summary)


def dagger_command(args: argparse.Namespace) -> None:
    """Roll a trained policy out and record its visited states with the expert's labels (DAgger)."""
    from .dagger import dagger_episode
    from .evaluate import Setting, configure
    from .record import record_dataset

    env = sim_env(args.env)
    policy = load_lerobot_policy(args.policy)
    configure(policy, Setting("jacobi", None, "warm_start", args.n_action_steps))  # the AR actions, faster
    env_for, seeds, close = live_envs(args, args.episodes)
    try:
        summary = record_dataset(
            lambda s: dagger_episode(policy, env_for(s), s, args.beta), seeds, args.out, env.repo_id, env.fps,
            env.robot_type, keep_failed=True,
        )  # fmt: skip
    finally:
        close()
    print_summary(summary)


# --------------------------------------------------------------------------------------------------
# train and export
# --------------------------------------------------------------------------------------------------


def export_command(args: argparse.Namespace) -> None:
    """a LeRobotDataset as one .npz (train_vla's arrays, episode and frame indices), for another transformers"""
    from .record import export_arrays, load_lerobot_dataset

    out = export_arrays(load_lerobot_dataset(args.dataset), args.out, args.chunk_size)
    print(f"{out}: python -m pdvla_generate.vla.train_vla {out} <out>; pdvla bench --dataset {out}")


def train_command(args: argparse.Namespace) -> None:
    overrides = json.loads(args.vla_config) if args.vla_config else None
    folder = train_policy(
        args.dataset, args.out, args.steps, args.chunk_size, args.batch_size, args.lr, args.weight_decay, overrides,
        args.seed, args.init_from, args.state_noise,
    )  # fmt: skip
    print(f"LeRobot checkpoint: {folder}")
    print(f"  lerobot-eval --policy.path={folder} --env.type=<so101|aloha|metaworld|libero>_pdvla")


def distill_command(args: argparse.Namespace) -> None:
    """Consistency distillation of a trained policy on its own Jacobi trajectories, exported like train."""
    from ..vla.distill_vla import distill
    from .record import lerobot_frames, load_lerobot_dataset

    vla, state_keys, camera_keys = load_vla(args.policy)
    dataset = load_lerobot_dataset(args.dataset)
    frames = lerobot_frames(dataset, vla.config.chunk_size, state_keys, camera_keys, every=args.every)
    samples = [sample for _, _, sample in frames]
    result = distill(vla, samples, args.out, args.steps, args.lr, args.batch_size, args.ar_weight, args.seed)
    folder = export_lerobot(result.policy, dataset, Path(args.out) / "lerobot")
    print(f"distilled in {result.time_s / 60:.1f} min; LeRobot checkpoint: {folder}")


def train_guess_command(args: argparse.Namespace) -> None:
    """Train a guess head on the frozen policy's own greedy chunks and save it beside the policy."""
    from ..guess_head import KINDS, model_fingerprint
    from ..io import atomic_write_json, atomic_write_text
    from ..vla.train_guess_head import GuessTargets, cached_targets, collect_targets, fit_guess_head, kinds_table
    from .record import lerobot_frames, load_lerobot_dataset

    kinds = [k for k in args.kinds.split(",") if k]
    unknown = [k for k in kinds if k not in KINDS]
    if not kinds or unknown:
        raise SystemExit(f"--kinds {args.kinds!r}: give one or more of {', '.join(KINDS)}, comma-separated")
    if not args.dataset and not args.rollouts:
        raise SystemExit("pdvla sim train-guess needs observations: --dataset ROOT (repeatable), --rollouts N, or both")
    vla, state_keys, camera_keys = load_vla(args.policy)
    work = args.work_dir or Path("outputs") / "train_guess" / Path(args.policy).name
    fingerprint = model_fingerprint(vla.model)
    parts, datasets = [], [display_path(d) for d in args.dataset or []]
    if args.dataset:
        samples, groups = [], []
        for index, root in enumerate(args.dataset):
            dataset = load_lerobot_dataset(root)
            frames = lerobot_frames(dataset, vla.config.chunk_size, state_keys, camera_keys, every=args.every)
            for episode, _, sample in frames:
                samples.append(sample)
                groups.append(index * 1_000_000 + episode)
        if not samples:
            raise SystemExit(f"--dataset {args.dataset} gave no frames")
        key = {"base_model": fingerprint, "datasets": datasets, "every": args.every,
               "labels": "greedy under the action grammar"}  # fmt: skip
        parts.append(cached_targets(work / "targets.safetensors", key, lambda: collect_targets(vla, samples, groups)))
    if args.rollouts:
        from .guess_rollouts import DRIVER, rollout_targets

        seeds = range(args.first_seed, args.first_seed + args.rollouts)
        datasets.append(f"{args.env} rollouts, seeds {seeds.start}-{seeds.stop - 1}")
        key = {"base_model": fingerprint, "env": args.env, "seeds": [seeds.start, seeds.stop], "driver": DRIVER.label}
        policy = load_lerobot_policy(args.policy)
        collect = lambda: rollout_targets(policy, sim_env(args.env).make, seeds)  # noqa: E731
        rolled = cached_targets(work / "rollout_targets.safetensors", key, collect)
        parts.append(GuessTargets(rolled.hidden, rolled.tokens, rolled.group + 1_000_000_000))  # apart from datasets
    targets = GuessTargets.concat(parts)
    head, rows = fit_guess_head(
        vla, targets, work, kinds, args.held_out, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        widths={"mlp": args.width, "decoder": args.decoder_width}, seed=args.seed, resume=not args.no_resume,
        first_token=args.first_token, ordinal=args.ordinal,
    )  # fmt: skip
    out = args.out or Path(args.policy)
    head.save(out)
    report = {"policy": display_path(args.policy), "datasets": datasets, "kinds": rows,
              "chosen": head.config.kind}  # fmt: skip
    atomic_write_json(work / "guess_head_kinds.json", report)
    atomic_write_text(work / "guess_head_kinds.md", kinds_table(rows))
    print(kinds_table(rows))
    print(f"guess head ({head.config.kind}) saved in {display_path(out)}; use it with --policy.init=head")


# --------------------------------------------------------------------------------------------------
# evaluate
# --------------------------------------------------------------------------------------------------


def run_eval(
    runs: Sequence[tuple[str, str | Path]],
    seeds: Sequence[int],
    out: str | Path,
    settings: Sequence[Any] | None = None,
    append: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate each ``(env, policy folder)`` on the same seeds; one results file for all of them
    (``append``: keep the runs already in ``out/sim_eval.json`` and add these)."""
    from .evaluate import default_settings, evaluate, markdown_table, write_results

    records: list[dict[str, Any]] = []
    run_id = time.strftime("%Y-%m-%dT%H:%M:%S")  # settings of one run share it: compare Hz within a run
    for env_name, policy_path in runs:
        policy = load_lerobot_policy(policy_path)
        cfg = policy.config
        chosen = settings or default_settings(cfg.action_dim, cfg.chunk_size * cfg.action_dim + 1, cfg.chunk_size)
        found = evaluate(policy, sim_env(env_name).make, env_name, chosen, seeds)
        records += [{**r, "policy": display_path(policy_path), "run_id": run_id} for r in found]
    previous = Path(out) / "sim_eval.json"
    kept = json.loads(previous.read_text())["runs"] if append and previous.exists() else []
    write_results([*kept, *records], out)
    print(markdown_table(records))
    broken = [f"{r['env']} {r['setting']}" for r in records
              if r["same_actions_as_ar"] is False and not r.get("approximate")]  # fmt: skip
    if broken:
        raise SystemExit(f"Jacobi actions differ from AR for {broken}")
    return records


def _run_spec(text: str) -> tuple[str, str]:
    env, sep, path = text.partition("=")
    if not sep or env not in ENVS:
        raise argparse.ArgumentTypeError(f"--run takes ENV=CHECKPOINT with ENV in {sorted(ENVS)}, got {text!r}")
    return env, path


def eval_command(args: argparse.Namespace) -> None:
    from .evaluate import Setting

    seeds = range(args.first_seed, args.first_seed + args.episodes)
    settings = None
    if args.settings:
        try:
            settings = [Setting(**item) for item in json.loads(args.settings)]
        except (json.JSONDecodeError, TypeError, ValueError) as err:
            raise SystemExit(
                f"--settings must be a JSON list of settings such as "
                f'[{{"decoding": "jacobi", "init": "warm_start", "refine": "ngram"}}] ({err})'
            ) from err
    run_eval(args.run, seeds, args.out, settings, append=args.append)


DEMO_HEALTHY = (
    "A healthy result on the default 5 seeds (0-4): success 0.40 at c5 and 1.00 at c1 under every decoding "
    "(the 50-seed table in docs/benchmarks.md gives 0.60 at c5), the same actions as AR in every Jacobi row, "
    "and every Jacobi setting faster than AR with the same chunking (about 1.3x for random guesses, 1.4-1.7x "
    "with the warm start, on one thread of this project's 2-core CPU)."
)


def busy_machine() -> str | None:
    """A warning when other work shared the CPU during the run (the 1-minute load average is above the
    cores one thread cannot use), since Hz then says more about the machine than about the decoders."""
    if not hasattr(os, "getloadavg"):
        return None
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    if load <= max(1.0, cores - 0.5):
        return None
    return (
        f"the machine was busy (load average {load:.1f} on {cores} cores): other processes competed for the CPU, "
        "so these Hz and ratios are unreliable (Jacobi's wide passes suffer more than AR's). Rerun on a quiet machine."
    )


def demo_ratios(records: Sequence[dict[str, Any]]) -> list[str]:
    """One line per Jacobi setting: its Hz against AR with the same chunking, as the ratio of the two totals
    and as the median of the per-seed ratios (robust to load that changes during the run); a compiled
    setting is compared with compiled AR."""
    import numpy as np

    ar = {(r["chunk_size"], r.get("compiled", False)): r for r in records if r["decoding"] == "autoregressive"}
    lines = []
    for r in records:
        ref = ar.get((r["chunk_size"], r.get("compiled", False)))  # compiled Jacobi against compiled AR
        if r["decoding"] != "jacobi" or ref is None:
            continue
        per_seed = float(np.median(np.divide(r["episode_hz"], ref["episode_hz"])))
        same = {True: "yes", False: "NO", None: "n/a"}[r["same_actions_as_ar"]]
        lines.append(
            f"  {r['setting']:32s} {r['hz'] / ref['hz']:.2f}x AR ({ref['hz']:.1f} -> {r['hz']:.1f} Hz; per-seed median "
            f"{per_seed:.2f}x), {r['forward_passes_per_chunk']:.1f} vs {ref['forward_passes_per_chunk']:.1f} passes "
            f"per chunk, same actions as AR: {same}"
        )
    return lines


def demo_command(args: argparse.Namespace) -> None:
    """The README's main job: evaluate AR against Jacobi in MuJoCo with the shipped checkpoint."""
    from .evaluate import Setting

    policy = Path(args.policy)
    if not (policy / "config.json").exists():
        raise SystemExit(
            f"no checkpoint at {policy}: `pdvla checkpoints` lists the shipped ones (reinstall pdvla-generate if "
            "they are missing), or train one: pdvla sim record ... && pdvla sim train ..."
        )
    settings = [
        Setting("autoregressive"),
        Setting("jacobi", None, "random"),
        Setting("jacobi", None, "warm_start"),
        Setting("autoregressive", chunk_size=1),  # re-planning every step: the policy's best success rate
        Setting("jacobi", None, "warm_start", 1, "ngram"),
    ]
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    print(
        f"SO-101 pick-and-place, {display_path(policy)}, seeds {seeds.start}-{seeds.stop - 1}: each seed runs under "
        "every setting in turn (interleaved), so other load on the machine hits AR and Jacobi alike."
    )
    records = run_eval([("so101", policy)], seeds, args.out, settings)
    print("Jacobi against AR (Hz counts actions per second of policy compute):")
    print("\n".join(demo_ratios(records)))
    busy = busy_machine()
    if busy:
        print(f"\nWARNING: {busy}")
    out = Path(args.out)
    files = ", ".join(str(out / name) for name in ("sim_eval.json", "sim_eval.md", "sim_eval_success_hz.png",
                                                   "sim_eval_speed.png"))  # fmt: skip
    print(f"\nwrote {files}\n\n{DEMO_HEALTHY}")


def main(argv: Sequence[str] | None = None) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    parser = argparse.ArgumentParser(
        prog="pdvla sim", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("record", help="scripted demonstrations into a LeRobotDataset")
    p.add_argument("--env", default="so101", choices=sorted(ENVS))
    p.add_argument("--episodes", type=positive_int, default=400)
    p.add_argument("--first-seed", type=int, default=1000, help="evaluation uses seeds from 0: keep them apart")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--videos", action="store_true", help="encode cameras as AV1 video instead of PNG frames")
    p.add_argument("--noise", type=float, default=0.0, help="so101: std of noise on the executed motion (DART)")
    p.add_argument("--expert", default="controller", choices=("controller", "labeller"),
                   help="so101: the shipped stateful controller, or the stateless labeller DAgger uses")  # fmt: skip
    p.add_argument("--tasks", default=None, help=TASKS_HELP)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run_fn=record)
    p = sub.add_parser("export-arrays", help=export_command.__doc__)
    p.add_argument("--dataset", type=dataset_root, required=True)
    p.add_argument("--chunk-size", type=positive_int, default=5)
    p.add_argument("--out", type=Path, required=True, help="an .npz file")
    p.set_defaults(run_fn=export_command)
    p = sub.add_parser("dagger", help=dagger_command.__doc__)
    p.add_argument("--env", default="so101", choices=sorted(ENVS))
    p.add_argument("--policy", type=Path, default=SHIPPED_CHECKPOINT, help="the policy whose states to label")
    p.add_argument("--episodes", type=positive_int, default=100)
    p.add_argument("--first-seed", type=int, default=3000, help="keep apart from demonstration and evaluation seeds")
    p.add_argument("--beta", type=float, default=0.0, help="probability of executing the expert's label per step")
    p.add_argument("--n-action-steps", type=int, default=1, help="actions executed per policy call")
    p.add_argument("--image-size", type=int, default=64, help="so101's camera (aloha records at its own size)")
    p.add_argument("--tasks", default=None, help=TASKS_HELP)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run_fn=dagger_command)
    p = sub.add_parser("train", help="train the small VLA (accelerate) and export a LeRobot checkpoint")
    p.add_argument("--dataset", type=dataset_root, action="append", required=True, help="repeatable: several")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--chunk-size", type=int, default=5)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vla-config", default=None, help="JSON of VLAConfig overrides, e.g. '{\"text_layers\": 2}'")
    p.add_argument("--init-from", type=Path, default=None, help="fine-tune this trained policy instead of a fresh one")
    p.add_argument(
        "--state-noise",
        type=float,
        default=0.0,
        help="std of noise on the joint state in training (units of observation.state)",
    )
    p.set_defaults(run_fn=train_command)
    p = sub.add_parser("distill", help=distill_command.__doc__)
    p.add_argument("--policy", type=Path, default=SHIPPED_CHECKPOINT, help="trained policy (either folder kind)")
    p.add_argument("--dataset", type=dataset_root, required=True, help="the demonstrations it was trained on")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--every", type=int, default=8, help="use every k-th frame of each episode")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--ar-weight", type=float, default=1.0, help="weight of the AR loss on the demonstrations")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run_fn=distill_command)
    p = sub.add_parser("train-guess", help=train_guess_command.__doc__)
    p.add_argument("--policy", type=Path, default=SHIPPED_CHECKPOINT, help="trained policy (either folder kind)")
    p.add_argument("--dataset", type=dataset_root, action="append", default=None,
                   help="observations to decode greedily for labels (repeatable)")  # fmt: skip
    p.add_argument("--rollouts", type=int, default=0,
                   help="also learn from N closed-loop episodes of the policy in --env (every chunk)")  # fmt: skip
    p.add_argument("--env", default="so101", choices=sorted(ENVS), help="the env of --rollouts")
    p.add_argument("--first-seed", type=int, default=8000, help="first seed of --rollouts (keep apart from eval's)")
    p.add_argument("--out", type=Path, default=None, help="where the head goes (default: beside the policy)")
    p.add_argument("--work-dir", type=Path, default=None,
                   help="targets cache and resumable checkpoints (default: outputs/train_guess/<policy>)")  # fmt: skip
    p.add_argument("--kinds", default="mlp", help="head shapes to train and compare: linear, mlp, decoder")
    p.add_argument("--steps", type=positive_int, default=2000)
    p.add_argument("--batch-size", type=positive_int, default=256)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=positive_int, default=512, help="hidden width of the mlp head")
    p.add_argument("--decoder-width", type=positive_int, default=128, help="width of the decoder head")
    p.add_argument("--every", type=positive_int, default=1, help="use every k-th frame of each episode")
    p.add_argument("--first-token", action="store_true",
                   help="the head also reads the chunk's first token, which the prefill gives exactly")  # fmt: skip
    p.add_argument("--ordinal", type=float, default=0.0,
                   help="neighbour-bin loss: spread labels over nearby bins, this std in bins (0: off)")  # fmt: skip
    p.add_argument("--held-out", type=float, default=0.15, help="fraction of episodes held out to compare kinds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-resume", action="store_true", help="start over instead of resuming the work dir")
    p.set_defaults(run_fn=train_guess_command)
    p = sub.add_parser("eval", help="closed-loop AR vs Jacobi: sim_eval.json, .md and plots")
    p.add_argument("--run", type=_run_spec, action="append", required=True, metavar="ENV=CHECKPOINT",
                   help="an env and the pdvla LeRobot checkpoint to evaluate in it (repeatable)")  # fmt: skip
    p.add_argument("--episodes", type=positive_int, default=50)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--append", action="store_true", help="add to the runs already in OUT/sim_eval.json")
    p.add_argument("--settings", default=None,
                   help='JSON list of settings (default: AR, Jacobi h{D,16,l}, warm start, chunk 1), e.g. '
                        '\'[{"decoding": "autoregressive"}, {"decoding": "jacobi", "init": "warm_start", '
                        '"refine": "ngram"}]\'')  # fmt: skip
    p.set_defaults(run_fn=eval_command)
    p = sub.add_parser("demo", help=demo_command.__doc__)
    p.add_argument("--policy", type=Path, default=SHIPPED_CHECKPOINT)
    p.add_argument("--episodes", type=positive_int, default=5)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.set_defaults(run_fn=demo_command)
    args = parser.parse_args(argv)
    if args.command in ("eval", "demo"):
        from ..machine import pin_threads

        pin_threads()
    args.run_fn(args)
