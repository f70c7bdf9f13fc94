"""``pdvla bench``: decoding speed of the trained VLA on observations replayed from a recorded dataset.

Every decoder (transformers' greedy loop, Jacobi for each horizon and initial guess, transformers'
prompt-lookup decoding, transformers' assisted generation with a smaller draft VLA) decodes the
same observations, interleaved so that drifts in machine load hit all of them alike. Each chunk is
timed from the prompt to the parsed actions (prefill + decoding + detokenising, the policy's
compute); the report gives per-decoder medians, ratios to AR and whether the tokens equal AR's on
every observation. The warm start uses the previous chunk of the same episode, shifted by the
steps a policy executes between calls (``--executed``, default the whole chunk).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import statistics
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..guesses import NgramPool, StepExtrapolation
from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info, timed
from ..shipped import checkpoint_path, display_path
from ..sim.cli import dataset_root
from ..vla.modeling_vla import VLAPolicy, _ForwardClock, shifted_chunk, warm_start_ids
from .methods import Assisted, Context, Decoder, Greedy, Jacobi, PromptLookup
from .scaling import window_sizes

__all__ = ["Observation", "Trial", "load_policy", "replay_observations", "run", "summarise", "warm_starts", "main"]

SHIPPED = checkpoint_path("so101_pdvla")
SHIPPED_DRAFT = checkpoint_path("so101_pdvla_draft")
POLICY_NAME = "pdvla_small_vla"


@dataclass
class Observation:
    episode: int
    frame: int
    images: list[Any]
    instruction: str
    state: np.ndarray | None


@dataclass
class Trial:
    tokens: list[int]
    seconds: float
    target_passes: int  # target-model forward calls after the one that reads the prompt
    draft_passes: int
    iterations: list[int]
    fixed_tokens: int | None
    windows: list[int]  # tokens fed per target pass (Jacobi), for the scaling projection
    valid: bool


@dataclass
class Results:
    decoders: list[Decoder]
    trials: dict[str, list[Trial]] = field(default_factory=dict)
    first_call_s: dict[str, float] = field(default_factory=dict)  # warm-up: compilation included


# --------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------


def load_policy(path: str | Path) -> tuple[VLAPolicy, list[str], list[str]]:
    """A ``VLAPolicy`` with the dataset keys it reads: from its own folder or from a LeRobot checkpoint."""
    path = Path(path)
    if (path / "vla_config.json").exists():
        from ..sim.episodes import ENV_STATE, IMAGE_PREFIX, STATE

        policy = VLAPolicy.from_pretrained(path)
        cameras = [IMAGE_PREFIX + name for name in policy.config.camera_names]
        return policy, [STATE, ENV_STATE] if policy.config.state_dim else [], cameras
    if (path / "config.json").exists():
        try:
            from ..lerobot.modeling_pdvla import PDVLAPolicy
        except ImportError as err:
            raise SystemExit(
                f"{path} is a LeRobot checkpoint, which needs lerobot to load ({err}); "
                "run `bash scripts/sim_venv.sh` and use .venv-sim/bin/pdvla, or pass a VLAPolicy folder"
            ) from err
        wrapped = PDVLAPolicy.from_pretrained(str(path))
        return wrapped.vla, list(wrapped.config.state_keys), list(wrapped.config.camera_keys)
    raise SystemExit(f"{path}: no vla_config.json (VLAPolicy folder) or config.json (LeRobot checkpoint) in it")


def replay_observations(
    dataset_root: str | Path,
    chunk_size: int,
    state_keys: Sequence[str],
    camera_keys: Sequence[str],
    episodes: int,
    per_episode: int,
    every: int,
) -> list[Observation]:
    """Every ``every``-th frame (a policy's query times) of the first episodes of a LeRobotDataset, or of the
    ``.npz`` that ``pdvla sim export-arrays`` wrote from one (no lerobot needed)."""
    if Path(dataset_root).suffix == ".npz":
        return _replay_arrays(dataset_root, episodes, per_episode, every)
    try:
        from ..sim.record import lerobot_frames, load_lerobot_dataset
    except ImportError as err:  # pragma: no cover - the sim extra is missing
        raise SystemExit(f"replaying a LeRobotDataset needs lerobot ({err}); use .venv-sim/bin/pdvla") from err
    try:
        dataset = load_lerobot_dataset(dataset_root)
    except FileNotFoundError as err:
        raise SystemExit(
            f"--dataset: {err}. Record one with `pdvla sim record --env so101 --episodes 8 --first-seed 5000 "
            f"--out {dataset_root}`"
        ) from err
    missing = [k for k in [*state_keys, *camera_keys] if k not in dataset.meta.features]
    if missing:
        raise SystemExit(f"--dataset {dataset_root} lacks the features the policy reads: {missing}")
    chosen = sorted({int(e) for e in dataset.hf_dataset.with_format(None)["episode_index"]})[:episodes]
    frames = lerobot_frames(dataset, chunk_size, state_keys, camera_keys, chosen, every, per_episode)
    return [Observation(ep, frame, s.images, s.instruction, s.state) for ep, frame, s in frames]


def _replay_arrays(path: str | Path, episodes: int, per_episode: int, every: int) -> list[Observation]:
    from ..sim.record import load_arrays

    try:
        data = load_arrays(path)
    except (OSError, ValueError) as err:
        raise SystemExit(f"--dataset: {err}") from err
    chosen = sorted(set(data["episode_index"].tolist()))[:episodes]
    out = []
    for episode in chosen:
        rows = np.flatnonzero((data["episode_index"] == episode) & (data["frame_index"] % every == 0))[:per_episode]
        for row in rows:
            state = data["states"][row] if "states" in data else None
            text = str(data["instructions"][row])
            out.append(Observation(int(episode), int(data["frame_index"][row]), list(data["images"][row]), text, state))
    return out


def check_draft(policy: VLAPolicy, draft: VLAPolicy) -> None:
    """Assisted generation needs the draft to read the same prompt and speak the same vocabulary."""
    if draft.tokenizer.get_vocab() != policy.tokenizer.get_vocab():
        raise SystemExit("the draft VLA has another vocabulary: train it on the same dataset (same tasks)")
    for name in ("image_size", "patch_size", "num_images", "state_bins", "chunk_size", "action_dim"):
        if getattr(draft.config, name) != getattr(policy.config, name):
            raise SystemExit(
                f"the draft VLA's {name} ({getattr(draft.config, name)}) differs from the target's "
                f"({getattr(policy.config, name)}): its prompts would not line up"
            )


def warm_starts(policy: VLAPolicy, previous: list[int], executed: int) -> dict[str, torch.LongTensor]:
    """Guesses from the previous chunk's tokens shifted by ``executed`` steps, per warm-start init
    (``warm_start``: new steps hold the last action; ``warm_start_extrapolate``: they continue it);
    empty when the previous chunk was malformed."""
    actions, valid, _ = policy.decode_tokens(np.asarray([previous], dtype=np.int64))
    if not valid.all():
        return {}
    fmt = policy.chunk_format
    guesses = {}
    for init, extrapolate in (("warm_start", False), ("warm_start_extrapolate", True)):
        chunk = shifted_chunk(actions, executed, extrapolate=extrapolate)
        ids = warm_start_ids(policy.encode_actions(chunk), fmt.chunk_size, fmt.end_token_id)
        guesses[init] = torch.as_tensor(ids, dtype=torch.long)
    if executed < fmt.chunk_size:  # head_warm_start: only the unexecuted steps, the head guesses the rest
        guesses["head_warm_start"] = torch.as_tensor(policy.encode_actions(actions[:, executed:]).reshape(1, -1))
    return guesses


# --------------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------------


def run_trial(policy: VLAPolicy, inputs: dict[str, torch.Tensor], decoder: Decoder, context: Context) -> Trial:
    """One chunk: generate with the decoder's keywords, then parse the actions; the clock covers both."""
    prompt_length = inputs["input_ids"].shape[1]
    n_tokens = policy.chunk_format.n_action_tokens + 1
    kwargs = dict(max_new_tokens=n_tokens, do_sample=False, return_dict_in_generate=True, **decoder.kwargs(context))
    if hasattr(kwargs.get("refine"), "observe"):  # every trial starts from the same memory
        kwargs["refine"] = copy.deepcopy(kwargs["refine"])
    draft = decoder.draft_model()
    compiled = getattr(decoder, "compiled", False)  # a forward hook would break a compiled graph: count from outputs

    def chunk() -> tuple[Any, np.ndarray]:
        out = policy.model.generate(**inputs, **kwargs)
        new = out.sequences[:, prompt_length:].cpu().numpy()
        return out, policy.decode_tokens(new)[1]

    with torch.no_grad(), contextlib.nullcontext() if compiled else _ForwardClock(policy.model) as target:
        if draft is not None:
            with _ForwardClock(draft) as drafted:
                (out, valid), seconds = timed(chunk, policy.device)
            draft_passes = drafted.calls
        else:
            (out, valid), seconds = timed(chunk, policy.device)
            draft_passes = 0
    tokens = out.sequences[0, prompt_length:].tolist()
    stats = getattr(out, "jacobi", None)
    if stats is not None:
        passes = stats.forward_passes
    else:
        passes = len(tokens) - 1 if compiled else target.calls - 1
    return Trial(
        tokens=tokens,
        seconds=seconds,
        target_passes=passes,
        draft_passes=draft_passes,
        iterations=list(stats.iterations) if stats else [passes],
        fixed_tokens=stats.fixed_tokens if stats else None,
        windows=window_sizes(stats.accepted_per_iteration, stats.horizon, len(tokens)) if stats else [1] * passes,
        valid=bool(valid.all()),
    )


def run(
    policy: VLAPolicy,
    observations: Sequence[Observation],
    decoders: Sequence[Decoder],
    repeats: int = 3,
    executed: int | None = None,
    warmup: int = 1,
    progress: bool = True,
) -> Results:
    """Every decoder on every observation, ``repeats`` times, interleaved; AR runs first on each."""
    ar = [Greedy(), *[d for d in decoders if d.method == "autoregressive" and d.label != "AR"]]
    decoders = [*ar, *[d for d in decoders if d.method != "autoregressive"]]
    executed = policy.config.chunk_size if executed is None else executed
    results = Results(decoders, {d.label: [] for d in decoders})
    action_ids = torch.as_tensor(policy.action_tokenizer.action_token_ids)
    previous: tuple[int, list[int]] | None = None
    device, dtype = policy.device, next(policy.model.parameters()).dtype
    with tqdm(total=len(observations) * repeats * len(decoders), desc="bench", disable=not progress) as bar:
        for index, obs in enumerate(observations):
            batch = policy.processor([obs.images], [obs.instruction], None if obs.state is None else obs.state[None])
            inputs = {k: batch[k].to(device) for k in ("input_ids", "attention_mask")}
            inputs["pixel_values"] = batch["pixel_values"].to(device=device, dtype=dtype)
            warm = warm_starts(policy, previous[1], executed) if previous and previous[0] == obs.episode else {}
            context = Context(action_ids, warm, policy.guess_head, seed=index, device=device)
            if index < warmup:
                for decoder in decoders:
                    seconds = run_trial(policy, inputs, decoder, context).seconds
                    results.first_call_s.setdefault(decoder.label, seconds)
            for _ in range(repeats):
                for decoder in decoders:
                    results.trials[decoder.label].append(run_trial(policy, inputs, decoder, context))
                    bar.update()
            previous = (obs.episode, results.trials["AR"][-1].tokens)
            for decoder in decoders:  # n-gram pools remember each chunk, as a policy's pool would
                if hasattr(getattr(decoder, "refine", None), "observe"):
                    decoder.refine.observe(previous[1])
    return results


# --------------------------------------------------------------------------------------------------
# reporting
# --------------------------------------------------------------------------------------------------


def _spread(values: Sequence[float]) -> dict[str, float]:
    return {
        "min": min(values),
        "mean": statistics.mean(values),
        "median": statistics.median(values),
        "max": max(values),
    }


def _options(decoder: Decoder) -> str:
    if isinstance(decoder, Jacobi):
        return "-" if decoder.refine is None else f"refine={decoder.refine_name}"
    if isinstance(decoder, PromptLookup):
        return f"num_tokens={decoder.num_tokens},max_ngram={decoder.max_ngram}"
    if isinstance(decoder, Assisted):
        return f"draft={decoder.name}"
    return "-"


def summarise(results: Results, executed: int, repeats: int, variant: str = "base") -> list[dict[str, Any]]:
    """One contract record per decoder (see the benchmarks issue): speed spread, passes, Hz, exactness."""
    ar = results.trials["AR"]
    ar_ms = 1000.0 * statistics.median(t.seconds for t in ar)
    fast_ar = results.trials.get("AR compiled")
    fast_ar_ms = 1000.0 * statistics.median(t.seconds for t in fast_ar) if fast_ar else None
    records = []
    for decoder in results.decoders:
        trials = results.trials[decoder.label]
        ms = 1000.0 * statistics.median(t.seconds for t in trials)
        same = [t.tokens == a.tokens for t, a in zip(trials, ar)]
        windows = Counter(w for t in trials for w in t.windows)
        fixed = [t.fixed_tokens for t in trials if t.fixed_tokens is not None]
        records.append(
            {
                "policy": POLICY_NAME,
                "model_variant": variant,
                "method": decoder.method,
                "horizon": decoder.horizon,
                "init": decoder.init,
                "options": _options(decoder),
                "label": decoder.label,
                "tokens_per_s": _spread([len(t.tokens) / t.seconds for t in trials]),
                "forward_passes_per_chunk": statistics.mean(t.target_passes for t in trials),
                "draft_forward_passes_per_chunk": (
                    statistics.mean(t.draft_passes for t in trials) if decoder.draft_model() is not None else None
                ),
                "iterations": statistics.mean(statistics.mean(t.iterations) for t in trials),
                "fixed_tokens": statistics.mean(fixed) if fixed else None,
                "ms_per_chunk": ms,
                "hz": executed * 1000.0 / ms,
                "speedup_vs_ar": ar_ms / ms,
                "compiled": bool(getattr(decoder, "compiled", False)),
                "speedup_vs_compiled_ar": fast_ar_ms / ms if fast_ar_ms else None,
                "first_call_s": results.first_call_s.get(decoder.label),
                "exact": all(same),
                "exact_fraction": sum(same) / len(same),
                "malformed_fraction": sum(not t.valid for t in trials) / len(trials),
                "samples": len(trials) // repeats,
                "repeats": repeats,
                "pass_windows": {str(w): c / len(trials) for w, c in sorted(windows.items())},
            }
        )
    return records


def ours(records: Sequence[dict[str, Any]], variant: str | None = None) -> list[dict[str, Any]]:
    """The small VLA's records, of one model variant if given (the file may hold pi0_fast's too)."""
    mine = [r for r in records if r.get("policy", POLICY_NAME) == POLICY_NAME]
    return [r for r in mine if variant is None or r.get("model_variant", "base") == variant]


def _exact(record: dict[str, Any]) -> str:
    return "yes" if record["exact"] else f"no ({100 * record['exact_fraction']:.0f}% equal)"


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    compiled = any(r.get("compiled") for r in ours(records))
    extra = (" vs AR compiled | first call s |", "---|---|") if compiled else ("", "")
    head = (
        "| decoder | passes/chunk | draft passes | iterations/block | fixed tokens | ms/chunk | "
        f"tokens/s min / mean / max | Hz | vs AR |{extra[0]} exact |\n"
        f"|---|---|---|---|---|---|---|---|---|{extra[1]}---|\n"
    )

    def opt(value: float | None, fmt: str = ".2f") -> str:
        return "-" if value is None else format(value, fmt)

    body = "".join(
        f"| {r['label']} | {r['forward_passes_per_chunk']:.2f} | {opt(r['draft_forward_passes_per_chunk'], '.1f')} | "
        f"{r['iterations']:.2f} | {opt(r['fixed_tokens'])} | {r['ms_per_chunk']:.2f} | "
        f"{r['tokens_per_s']['min']:.0f} / {r['tokens_per_s']['mean']:.0f} / {r['tokens_per_s']['max']:.0f} | "
        f"{r['hz']:.1f} | {r['speedup_vs_ar']:.2f}x |{_compiled_cells(r) if compiled else ''} {_exact(r)} |\n"
        for r in ours(records)
    )
    return head + body


def _compiled_cells(record: dict[str, Any]) -> str:
    ratio, first = record.get("speedup_vs_compiled_ar"), record.get("first_call_s")
    return f" {'-' if ratio is None else f'{ratio:.2f}x'} | {'-' if first is None else f'{first:.1f}'} |"


def horizon_table(records: Sequence[dict[str, Any]], init: str = "random") -> str:
    """The paper's decoding-horizon table: horizon against fixed tokens, speed and Hz (one init)."""
    plain = [r for r in ours(records) if r.get("options", "-") == "-" and not r.get("compiled")]  # eager, unrefined
    rows = [r for r in plain if r["method"] == "autoregressive" or (r["method"] == "jacobi" and r["init"] == init)]
    head = "| horizon | fixed tokens | tokens/s (mean) | Hz | passes/chunk |\n|---|---|---|---|---|\n"
    body = "".join(
        f"| {'AR' if r['method'] == 'autoregressive' else r['horizon']} | {r['fixed_tokens'] or 0:.2f} | "
        f"{r['tokens_per_s']['mean']:.0f} | {r['hz']:.1f} | {r['forward_passes_per_chunk']:.2f} |\n"
        for r in rows
    )
    return head + body


def write_report(report: dict[str, Any], out: Path, variant: str = "base") -> list[Path]:
    """JSON, Markdown and the two PNGs, each written atomically. The file's records of other policies
    and other model variants are kept; the Markdown has one section per variant."""
    from .plots import plot_decoding_speed

    if out.exists():
        previous = json.loads(out.read_text()).get("runs", [])
        report["runs"] = [*report["runs"], *(r for r in previous if not ours([r], variant))]
    paths = [atomic_write_json(out, report)]
    text = f"Machine: {report['machine']}\n\nModel: {report['model']}\n"
    for name in dict.fromkeys(r.get("model_variant", "base") for r in ours(report["runs"])):
        rows = ours(report["runs"], name)
        text += f"\n## model_variant = {name}\n\n{markdown_table(rows)}\n"
        text += f"Decoding horizon (init=random, as in the paper):\n\n{horizon_table(rows)}"
    paths.append(atomic_write_text(out.with_suffix(".md"), text))
    stem = out.stem if variant == "base" else f"{out.stem}_{variant}"
    paths += plot_decoding_speed(ours(report["runs"], variant), out.parent, stem)
    return paths


def _int_list(text: str, policy: VLAPolicy) -> list[int]:
    """Horizons, where ``D`` is the action dimension and ``l`` the chunk's generated tokens (m*D + 1)."""
    names = {"D": policy.config.action_dim, "l": policy.chunk_format.n_action_tokens + 1}
    try:
        return [names[h] if h in names else int(h) for h in text.split(",") if h]
    except ValueError as err:
        raise SystemExit(f"--horizons {text!r}: give integers or D / l, comma-separated") from err


def make_refiner(name: str, policy: VLAPolicy) -> Any:
    """A ``guesses.Refiner`` by name: ngram / ngram_traj (lookahead-style pools), extrapolate / hold."""
    fmt, tok = policy.chunk_format, policy.action_tokenizer
    ids = (int(tok.first_action_id), int(tok.vocab_size - 1))
    makers = {
        "ngram": lambda: NgramPool(key_length=2),
        "ngram_traj": lambda: NgramPool(key_length=2, trajectories=True),
        "extrapolate": lambda: StepExtrapolation(fmt.action_dim, fmt.n_action_tokens, ids, fmt.end_token_id, 1),
        "hold": lambda: StepExtrapolation(fmt.action_dim, fmt.n_action_tokens, ids, fmt.end_token_id, 0),
    }
    if name not in makers:
        raise SystemExit(f"unknown refiner {name!r}: use one of {sorted(makers)}")
    return makers[name]()


def variants(text: str, policy: VLAPolicy, horizon: int) -> list[Jacobi]:
    """``init[+refiner]`` items (e.g. ``warm_start+ngram``) as Jacobi decoders of one horizon."""
    out = []
    for item in (v for v in text.split(",") if v):
        init, _, refine = item.partition("+")
        refiner = make_refiner(refine, policy) if refine else None
        out.append(Jacobi(horizon, init, refine=refiner, refine_name=refine or "-"))
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench", description=__doc__)
    p.add_argument("--policy", type=Path, default=SHIPPED, help="VLAPolicy folder or LeRobot pdvla checkpoint")
    p.add_argument(
        "--dataset", type=dataset_root, required=True, help="LeRobotDataset root to replay observations from"
    )
    p.add_argument("--draft", type=Path, default=SHIPPED_DRAFT, help="smaller VLA for assisted generation")
    p.add_argument("--no-draft", action="store_true", help="skip assisted generation")
    p.add_argument("--horizons", default="D,16,l", help="Jacobi block sizes; D and l name the paper's {7, 37}")
    p.add_argument("--inits", default="random,pad,warm_start", help="Jacobi initial guesses")
    p.add_argument(
        "--variants",
        default="warm_start_extrapolate,warm_start+ngram,warm_start+extrapolate,random+ngram,random+extrapolate",
        help="more Jacobi decoders at horizon l: init[+refiner], refiners ngram, ngram_traj, extrapolate, hold; "
        "init head / head_warm_start needs a guess head beside the policy (pdvla sim train-guess)",
    )
    p.add_argument("--prompt-lookup", type=int, default=10, help="prompt_lookup_num_tokens (0 skips it)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--per-episode", type=int, default=6, help="query frames per episode")
    p.add_argument("--executed", type=int, default=None, help="steps executed between calls (default: the chunk)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--compiled",
        action="store_true",
        help="also run transformers' compiled static-cache AR and every Jacobi decoder with compile=True",
    )
    p.add_argument("--model-variant", default="base", help='"base", or "distilled" for a consistency-distilled policy')
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/decoding_speed.json"))
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    policy, state_keys, camera_keys = load_policy(args.policy)
    m = policy.config.chunk_size
    executed = m if args.executed is None else args.executed
    if not 1 <= executed <= m:
        raise SystemExit(f"--executed must be within 1..{m} (the chunk size), got {executed}")
    inits = [init for init in args.inits.split(",") if init]
    decoders: list[Decoder] = [Jacobi(h, init) for h in _int_list(args.horizons, policy) for init in inits]
    decoders += variants(args.variants, policy, policy.chunk_format.n_action_tokens + 1)
    if args.compiled:
        twins = (dataclasses.replace(d, compiled=True, refine=copy.deepcopy(d.refine)) for d in decoders)
        decoders += [Greedy(compiled=True), *twins]
    if args.prompt_lookup:
        decoders.append(PromptLookup(args.prompt_lookup))
    draft_info = None
    if not args.no_draft:
        if not args.draft.exists():
            raise SystemExit(f"--draft {args.draft} does not exist: train one (README, Benchmark) or pass --no-draft")
        draft, _, _ = load_policy(args.draft)
        check_draft(policy, draft)
        decoders.append(Assisted(draft.model, name=args.draft.name))
        draft_info = {"path": display_path(args.draft), "parameters": sum(p.numel() for p in draft.model.parameters())}
    every = executed
    observations = replay_observations(args.dataset, m, state_keys, camera_keys, args.episodes, args.per_episode, every)
    if not observations:
        raise SystemExit(f"--dataset {args.dataset} gave no observations")
    results = run(policy, observations, decoders, args.repeats, executed, progress=not args.no_progress)
    records = [
        {**r, "model_path": display_path(args.policy)}
        for r in summarise(results, executed, args.repeats, args.model_variant)
    ]
    report = {
        "machine": machine_info(),
        "model": {
            "path": display_path(args.policy),
            "parameters": sum(p.numel() for p in policy.model.parameters()),
            "chunk": f"{m} x {policy.config.action_dim} = {policy.chunk_format.n_action_tokens} action tokens + end",
            "draft": draft_info,
        },
        "dataset": {"path": display_path(args.dataset), "observations": len(observations), "executed_steps": executed},
        "runs": records,
    }
    write_report(report, args.out, args.model_variant)
    print(markdown_table(records))
    print(horizon_table(records))
    return records
