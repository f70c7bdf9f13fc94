"""Plant known engine bugs in a copy of the package and check that the tests catch each one.

For every mutant: copy ``src/`` into a temporary folder, apply one textual patch, and run a short,
targeted pytest selection with ``PYTHONPATH=<tmp>/src`` ahead of the editable install (the tests'
conftest refuses to run unless the mutated copy is the package imported). A mutant is *killed* when
at least one test fails. The table goes to stdout and to ``benchmarks/results/mutation_check.{json,md}``.

    .venv/bin/python scripts/mutation_check.py            # stop each run at its first failure (-x)
    .venv/bin/python scripts/mutation_check.py --count    # run each selection whole: how many tests fail
    .venv/bin/python scripts/mutation_check.py --only batch-commits-max

A developer tool, not part of CI. Mutants that need another environment (the LeRobot venv for
pi0_fast, transformers 4.57 for static caches without ``crop``) run there when it exists and are
reported as skipped otherwise. Exit status 1 when a mutant survives or the unmutated baseline fails.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ENVIRONMENTS = {  # name -> interpreter, relative to the repository root
    "core": ".venv/bin/python",
    "sim": ".venv-sim/bin/python",
    "transformers-4.57.6": ".venv-transformers-4.57.6/bin/python",
}
CORE_TESTS = (
    "tests/test_multitoken.py",
    "tests/test_exactness.py::test_property_several_tokens_per_pass",
    "tests/openvla/test_openvla.py::test_several_tokens_per_pass_with_processors_eos_and_scores",
    "tests/test_processors.py",
    "tests/test_api.py",
    "tests/test_controls.py",
)
PI0_FAST_TESTS = ("tests/sim/test_pi0_fast.py",)
ENGINE = "src/pdvla_generate/"


@dataclass(frozen=True)
class Mutant:
    """One planted bug: replace ``old`` (which must occur exactly once) by ``new`` in ``file``."""

    name: str
    bug: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...] = CORE_TESTS
    environments: tuple[str, ...] = ("core",)  # the first one present runs it
    extra_args: tuple[str, ...] = ()


MUTANTS: tuple[Mutant, ...] = (
    Mutant(
        "random-init-ignores-seed",
        "random guesses ignore the seed (every seed draws the same block)",
        "guesses.py",
        "generator = torch.Generator().manual_seed(0 if seed is None else int(seed))",
        "generator = torch.Generator().manual_seed(0)",
    ),
    Mutant(
        "random-init-ignores-init-token-ids",
        "random guesses are drawn from the whole vocabulary, not init_token_ids",
        "guesses.py",
        "ids = torch.arange(vocab_size) if init_token_ids is None else",
        "ids = torch.arange(vocab_size) if True else",
    ),
    Mutant(
        "processor-prefix",
        "logits processors see the committed prefix only, not the window tokens before position i >= 1",
        "fixed_point.py",
        "logits_processor(window_ids[:, : base + i], logits[:, i].clone())",
        "logits_processor(window_ids[:, :base], logits[:, i].clone())",
    ),
    Mutant(
        "first-token-unprocessed",
        "the first generated token (from the prefill) skips the logits processors",
        "fixed_point.py",
        "scores = logits_processor(out.ids, raw.clone()) if len(logits_processor) else raw",
        "scores = raw",
    ),
    Mutant(
        "emit-after-eos",
        "tokens after EOS are emitted within the same pass",
        "fixed_point.py",
        "while emitted < commit and not done:",
        "while emitted < commit:",
    ),
    Mutant(
        "finished-rows-unpadded",
        "finished rows are not padded",
        "fixed_point.py",
        "if not self.has_eos or self.pad is None:",
        "if True:",
    ),
    Mutant(
        "batch-commits-max",
        "a batch commits the max instead of the min accepted length",
        "fixed_point.py",
        "commit = int(accept.min())",
        "commit = int(accept.max())",
    ),
    Mutant(
        "scores-of-first-position",
        "every token committed by a pass gets the first window position's scores",
        "fixed_point.py",
        "out.emit(new[:, emitted], scores[:, emitted], raw[:, emitted])",
        "out.emit(new[:, emitted], scores[:, 0], raw[:, emitted])",
    ),
    Mutant(
        "logits-of-first-position",
        "every token committed by a pass gets the first window position's raw logits",
        "fixed_point.py",
        "out.emit(new[:, emitted], scores[:, emitted], raw[:, emitted])",
        "out.emit(new[:, emitted], scores[:, emitted], raw[:, 0])",
    ),
    Mutant(
        "finished-rows-hold-back",
        "rows that have finished still limit how much the batch commits",
        "fixed_point.py",
        "accept = torch.where(out.unfinished, accepted_length(block[:, : r - 1], new[:, : r - 1]), r)",
        "accept = accepted_length(block[:, : r - 1], new[:, : r - 1])",
    ),
    Mutant(
        "accept-all-matches",
        "acceptance counts every matching guess, not the agreeing prefix",
        "fixed_point.py",
        "matches.cumprod(dim=-1).sum(dim=-1)",
        "matches.sum(dim=-1)",
    ),
    Mutant(
        "pi0-fast-rows-stop-one-by-one",
        "pi0_fast rows stop one by one at their own '|' instead of batch-wide",
        "lerobot/token_decoding.py",
        "return ended.all().expand(input_ids.shape[0]).clone()",
        "return ended.clone()",
        tests=PI0_FAST_TESTS,
        environments=("sim",),
    ),
    Mutant(
        "rollback-keeps-a-stale-slot",
        "cache roll-back keeps one rejected position",
        "cache.py",
        "        _rollback_layer(layer, current, keep)\n",
        "        if drop > 1:\n            _rollback_layer(layer, current, keep + 1)\n",
    ),
    Mutant(
        "static-stale-slots-kept",
        "static-cache roll-back (layers without crop) leaves the rejected slots filled",
        "cache.py",
        "        keys[..., keep:current, :] = 0\n        values[..., keep:current, :] = 0\n",
        "",
        tests=("tests/test_multitoken.py",),
        environments=("transformers-4.57.6", "sim"),  # static layers without crop: 4.57 and 5.5 (the sim venv)
        extra_args=("-k", "static"),
    ),
    Mutant(
        "sliding-window-not-recording",
        "sliding-window caches are not told to record the past before roll-back",
        "cache.py",
        '    if hasattr(cache, "activate_past_recording"):\n',
        "    if False:\n",
    ),
    Mutant(
        "finished-row-scores-from-guesses",
        "with scores kept, a pass goes on past a row's EOS (its later scores come from guesses, not padding)",
        "fixed_point.py",
        "if running is not None and bool((running & ~out.unfinished).any()):",
        "if False:",
    ),
    Mutant(
        "finished-row-fed-guesses",
        "a row that ended in the last pass is fed its guesses, not padding, in the next one",
        "fixed_point.py",
        "            block = out.mask_finished(block)\n",
        "",
    ),
    Mutant(
        "recurrent-states-not-recorded",
        "state-space layers are not asked to keep their per-token states for the window",
        "cache.py",
        "cache.activate_past_recording(recurrent_states_to_keep=window)",
        "cache.activate_past_recording()",
        tests=("tests/test_architectures.py",),
    ),
    Mutant(
        "causality-probe-ignored",
        "a model whose attention is not causal is decoded with full windows",
        "support.py",
        "return None if is_causal(model) else NOT_CAUSAL",
        "return None",
        tests=("tests/test_architectures.py",),
    ),
    Mutant(
        "fallback-table-ignored",
        "families listed for one token per pass (Idefics v1, XLM) get full windows",
        "support.py",
        "    if kind in FALLBACK:\n        return FALLBACK[kind]\n",
        "",
        tests=("tests/test_architectures.py",),
    ),
    Mutant(
        "kwargs-advance-by-window",
        "attention mask and position state advance by the whole window, not the committed tokens",
        "jacobi.py",
        "self.kwargs = extend_kwargs(self.kwargs, kept)",
        "self.kwargs = extend_kwargs(self.kwargs, fed)",
    ),
    Mutant(
        "window-positions-shifted",
        "window position ids are one too high",
        "compat.py",
        "    kwargs = extend_kwargs(model_kwargs, k)\n",
        "    kwargs = extend_kwargs(model_kwargs, k)\n"
        "    kwargs['position_ids'] = torch.arange(past + 1, past + 1 + k).expand(sequence.shape[0], k)\n",
    ),
)


@dataclass
class Result:
    name: str
    bug: str
    file: str
    environment: str
    tests: list[str]
    status: str  # killed | survived | error | skipped
    failed: list[str] = field(default_factory=list)


class StalePatch(ValueError):
    """A mutant's text no longer occurs exactly once in the engine: the list needs updating."""


def apply_patch(source: str, mutant: Mutant) -> str:
    """The mutated source; the patch must match exactly once, so a stale list fails loudly."""
    count = source.count(mutant.old)
    if count != 1:
        raise StalePatch(f"{mutant.name}: the text to replace occurs {count} times in {mutant.file}; update the list")
    return source.replace(mutant.old, mutant.new)


def make_copy(tmp: Path, mutant: Mutant | None, pristine: Path) -> Path:
    """``pristine`` (a snapshot of ``src/``) copied under ``tmp``, mutated if ``mutant``; returns the copy."""
    src = tmp / "src"
    shutil.copytree(pristine, src)
    if mutant is not None:
        target = src / "pdvla_generate" / mutant.file
        target.write_text(apply_patch(target.read_text(), mutant))
    return src


def environment_for(src: Path) -> dict[str, str]:
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", MUJOCO_GL="egl", PDVLA_MUTANT_SRC=str(src))
    env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [os.environ.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def imported_from(python: str, env: dict[str, str]) -> Path:
    out = subprocess.run(
        [python, "-c", "import pdvla_generate; print(pdvla_generate.__file__)"],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return Path(out.stdout.strip()).resolve()


def failed_tests(output: str) -> list[str]:
    """Test ids from pytest's short summary (``-rfE``): failures and errors."""
    found = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", output, flags=re.MULTILINE)
    return list(dict.fromkeys(found))  # in the order they ran


def run_selection(python: str, src: Path, tests: tuple[str, ...], extra: tuple[str, ...], stop_first: bool):
    """Run ``tests`` against the package in ``src``: (pytest's exit status, failing test ids, last line)."""
    env = environment_for(src)
    where = imported_from(python, env)
    if src.resolve() not in where.parents:
        raise SystemExit(f"the mutant is not the module imported (got {where}); check PYTHONPATH handling")
    args = [python, "-m", "pytest", *tests, *extra, "-q", "-p", "no:cacheprovider", "-rfE", "--no-header"]
    args += ["-x"] if stop_first else []
    proc = subprocess.run(args, env=env, cwd=ROOT, capture_output=True, text=True)
    output = (proc.stdout + proc.stderr).strip()
    if "mutation check: imported" in output:
        raise SystemExit("pytest imported another pdvla_generate than the mutant")
    return proc.returncode, failed_tests(output), output.splitlines()[-1] if output else ""


def interpreter(environment: str) -> str | None:
    path = ROOT / ENVIRONMENTS[environment]
    return str(path) if path.exists() else None


def pick_environment(mutant: Mutant) -> str | None:
    """The first of the mutant's environments whose interpreter exists here."""
    return next((e for e in mutant.environments if interpreter(e) is not None), None)


def check(mutant: Mutant, stop_first: bool, pristine: Path) -> Result:
    environment = pick_environment(mutant)
    result = Result(mutant.name, mutant.bug, ENGINE + mutant.file, environment or "", list(mutant.tests), "skipped")
    if environment is None:
        result.failed = [" / ".join(ENVIRONMENTS[e] for e in mutant.environments) + " missing"]
        return result
    python = interpreter(environment)
    with tempfile.TemporaryDirectory(prefix="pdvla-mutant-") as tmp:
        try:
            src = make_copy(Path(tmp), mutant, pristine)
        except StalePatch as err:
            result.status, result.failed = "error", [str(err)]
            return result
        code, failed, last = run_selection(python, src, mutant.tests, mutant.extra_args, stop_first)
    if code == 1 and failed:
        result.status, result.failed = "killed", failed
    elif code == 0:
        result.status = "survived"
    else:  # collection error, no tests run, crash: not evidence that a test catches the bug
        result.status, result.failed = "error", [f"pytest exit {code}: {last}"]
    return result


def baseline(mutants: list[Mutant], pristine: Path) -> list[str]:
    """Failures of the unmutated package on every selection the mutants use (must be none)."""
    failures = []
    selections = {(pick_environment(m), m.tests, m.extra_args) for m in mutants}
    with tempfile.TemporaryDirectory(prefix="pdvla-baseline-") as tmp:
        src = make_copy(Path(tmp), None, pristine)
        for environment, tests, extra in sorted(selections, key=str):
            if environment is not None:
                python = interpreter(environment)
                code, failed, last = run_selection(python, src, tests, extra, True)
                failures += [f"{environment}: {t}" for t in failed or ([last] if code else [])]
    return failures


def markdown(results: list[Result], stop_first: bool) -> str:
    mode = "first failure only (-x)" if stop_first else "whole selections"
    lines = [
        "# Mutation check",
        "",
        f"Planted engine bugs and the tests that catch them ({mode}); `scripts/mutation_check.py` reruns it.",
        "",
        "| bug | file | environment | status | tests failed | first failing test |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        first = r.failed[0] if r.failed else ""
        count = len(r.failed) if r.status == "killed" else 0
        cells = [r.bug, f"`{r.file}`", r.environment, r.status, str(count), f"`{first}`" if first else ""]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def write(results: list[Result], stop_first: bool, out: Path) -> None:
    from pdvla_generate.io import atomic_write_json, atomic_write_text

    record = {"stop_at_first_failure": stop_first, "mutants": [asdict(r) for r in results]}
    atomic_write_json(out / "mutation_check.json", record)
    atomic_write_text(out / "mutation_check.md", markdown(results, stop_first))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="mutant names to run (default: all)")
    parser.add_argument("--count", action="store_true", help="run whole selections (count failures), not -x")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder for mutation_check.json/.md")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(f"{m.name}: {m.bug}" for m in MUTANTS))
        return 0
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.only and len(chosen) != len(args.only):
        raise SystemExit(f"unknown mutant in {args.only}; see --list")
    with tempfile.TemporaryDirectory(prefix="pdvla-snapshot-") as snapshot:
        # one snapshot of src/ for the whole run: edits made meanwhile do not mix into the mutants
        pristine = Path(snapshot) / "src"
        shutil.copytree(ROOT / "src", pristine, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        stale = [err for m in chosen for err in stale_patches(m, pristine)]
        if stale:
            print(*stale, sep="\n")
            return 1
        broken = baseline(chosen, pristine)
        if broken:
            print("the unmutated package fails its selections:", *broken, sep="\n  ")
            return 1
        stop_first = not args.count
        results = [check(m, stop_first, pristine) for m in tqdm(chosen, desc="mutants", unit="mutant")]
    write(results, stop_first, args.out)
    print(markdown(results, stop_first))
    return 1 if any(r.status in ("survived", "error") for r in results) else 0


def stale_patches(mutant: Mutant, pristine: Path) -> list[str]:
    """[] when ``mutant`` applies to the snapshot, else why not (checked before any test runs)."""
    try:
        apply_patch((pristine / "pdvla_generate" / mutant.file).read_text(), mutant)
    except StalePatch as err:
        return [str(err)]
    return []


if __name__ == "__main__":
    sys.exit(main())
