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
import copy
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..guesses import NgramPool, StepExtrapolation
from ..machine import machine_info
from ..policies import checkpoint_path, display_path, load_vla
from ..sim.options import dataset_root
from ..vla.modeling_vla import VLAPolicy
from .methods import Assisted, Decoder, Greedy, Jacobi, PromptLookup
from .replay import replay_observations
from .speed_report import horizon_table, markdown_table, summarise, write_report
from .trials import run

__all__ = ["SHIPPED", "SHIPPED_DRAFT", "check_draft", "main", "make_refiner", "parse_args", "variants"]

SHIPPED = checkpoint_path("so101_pdvla")
SHIPPED_DRAFT = checkpoint_path("so101_pdvla_draft")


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
    policy, state_keys, camera_keys = load_vla(args.policy)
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
        draft, _, _ = load_vla(args.draft)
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
