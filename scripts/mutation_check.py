"""Plant known engine bugs in a copy of the package and check that the tests catch each one.

For every mutant: copy ``src/`` into a temporary folder, apply one patch, and run the mutant's targeted
pytest selection with ``PYTHONPATH=<tmp>/src`` ahead of the editable install (the tests' conftest refuses
to run unless the mutated copy is the package imported). A mutant is *killed* when at least one test fails.

A patch is located by the function or class it lives in (``within``, e.g. ``"Output.commit"``, found with
``ast``) and, inside it, by its text with any run of white space matching any other, so reformatting,
moved code or the same line elsewhere in the file do not break it; it must still match exactly once there.

    .venv/bin/python scripts/mutation_check.py              # every mutant, its whole selection (counts)
    .venv/bin/python scripts/mutation_check.py --fast       # stop each selection at its first failure (CI)
    .venv/bin/python scripts/mutation_check.py --only batch-commits-max
    .venv-sim/bin/python scripts/mutation_check.py --group all   # the engine on 5.5 and the pi0_fast adapter

It runs with the interpreter that runs it: each environment (transformers release, the LeRobot venv) checks
the mutants of its group that apply to its release; a mutant whose code path another release runs is
reported as "other release". Exit status 1 when a mutant survives, no longer applies (its text is gone or
matches twice), does not compile, or the unmutated baseline fails: CI fails with it. Results go to
``benchmarks/results/mutation_check_<environment>.{json,md}`` (``--out`` elsewhere).
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
from dataclasses import asdict, dataclass, field
from importlib.metadata import version
from pathlib import Path

from packaging.specifiers import SpecifierSet
from packaging.version import Version
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ENGINE = "src/pdvla_generate/"
MULTITOKEN = "tests/test_multitoken.py"
ROWS = "tests/test_rows.py"
STATIC_ROWS = "tests/test_static_rows.py"
ARCHITECTURES = "tests/test_architectures.py"
SEVERAL = f"{MULTITOKEN}::test_several_tokens_per_pass_equal_greedy"
PADDED = f"{MULTITOKEN}::test_batch_rows_ending_inside_one_pass_are_padded"


@dataclass(frozen=True)
class Mutant:
    """One planted bug: inside ``within`` of ``file``, replace ``old`` (matched once, white space loosely) by ``new``.

    ``tests``: the targeted selection that must catch it. ``releases``: the transformers versions whose code
    path runs the patched lines (a specifier; empty: all). ``group``: "core", or "sim" for mutants whose tests
    need LeRobot.
    """

    name: str
    bug: str
    file: str
    within: str
    old: str
    new: str
    tests: tuple[str, ...]
    releases: str = ""
    group: str = "core"


MUTANTS: tuple[Mutant, ...] = (
    # --- initial guesses
    Mutant(
        "random-init-ignores-seed",
        "random guesses ignore the seed (every seed draws the same block)",
        "guesses.py",
        "make_initial_guess",
        "torch.Generator().manual_seed(0 if seed is None else int(seed))",
        "torch.Generator().manual_seed(0)",
        ("tests/test_api.py::test_random_init_is_reproducible_and_uses_init_token_ids",),
    ),
    Mutant(
        "random-init-ignores-init-token-ids",
        "random guesses are drawn from the whole vocabulary, not init_token_ids",
        "guesses.py",
        "make_initial_guess",
        "torch.arange(vocab_size) if init_token_ids is None else",
        "torch.arange(vocab_size) if True else",
        ("tests/test_api.py::test_random_init_is_reproducible_and_uses_init_token_ids",),
    ),
    Mutant(
        "warm-start-rows-share-row-0",
        "a warm start gives every row of the batch row 0's guesses",
        "guesses.py",
        "WarmStartGuess.__call__",
        "return tokens[:, index].expand(sequence.shape[0], -1).clone()",
        "return tokens[:1, index].expand(sequence.shape[0], -1).clone()",
        (f"{ROWS}::test_a_warm_start_gives_each_row_its_own_guesses",),
    ),
    Mutant(
        "guess-head-reads-first-position",
        "a guess head reads the prefill's hidden state at the first position, not the last",
        "guesses.py",
        "prefill_hidden",
        "capture.hidden = args[0][:, -1].detach()",
        "capture.hidden = args[0][:, 0].detach()",
        (
            "tests/test_guess_head.py::test_prefill_hidden_is_the_lm_head_input_and_removes_itself",
            "tests/test_guess_head.py::test_head_guesses_each_block_at_its_own_positions",
        ),
    ),
    # --- logits processors
    Mutant(
        "processor-prefix",
        "logits processors see the committed prefix only, not the window tokens before position i >= 1",
        "fixed_point.py",
        "process_window",
        "logits_processor(window_ids[:, : base + i], logits[:, i].clone())",
        "logits_processor(window_ids[:, :base], logits[:, i].clone())",
        (f"{MULTITOKEN}::test_processors_in_multi_token_passes",),
    ),
    Mutant(
        "first-token-unprocessed",
        "the first generated token (from the prefill) skips the logits processors",
        "fixed_point.py",
        "emit_first",
        "scores = logits_processor(out.ids, raw.clone()) if len(logits_processor) else raw",
        "scores = raw",
        (f"{MULTITOKEN}::test_processors_in_multi_token_passes",),
    ),
    # --- committing a pass, token by token
    Mutant(
        "emit-after-stop",
        "the token-by-token commit goes on after every row has stopped (a stop string, tokens only)",
        "fixed_point.py",
        "Output.commit",
        "while len(running_at) < commit and not done:",
        "while len(running_at) < commit:",
        (f"{MULTITOKEN}::test_stop_strings_end_a_tokens_only_batch_inside_multi_token_passes",),
    ),
    Mutant(
        "scores-of-first-position",
        "every token committed by a pass gets the first window position's scores",
        "fixed_point.py",
        "Output.commit",
        "done = self.emit(new[:, j], scores[:, j], raw[:, j])",
        "done = self.emit(new[:, j], scores[:, 0], raw[:, j])",
        (SEVERAL,),
    ),
    Mutant(
        "logits-of-first-position",
        "every token committed by a pass gets the first window position's raw logits",
        "fixed_point.py",
        "Output.commit",
        "done = self.emit(new[:, j], scores[:, j], raw[:, j])",
        "done = self.emit(new[:, j], scores[:, j], raw[:, 0])",
        (SEVERAL,),
    ),
    Mutant(
        "finished-row-scores-from-guesses",
        "with scores kept, a pass goes on past a row's EOS (its later scores come from guesses, not padding)",
        "fixed_point.py",
        "Output.commit",
        "if self.keeps_outputs and bool((running & ~self.unfinished).any()):",
        "if False:",
        (PADDED, f"{MULTITOKEN}::test_scores_of_finished_rows_equal_greedy"),
    ),
    Mutant(
        "finished-rows-unpadded",
        "finished rows are not padded",
        "fixed_point.py",
        "Output.mask_finished",
        "if not self.has_eos or self.pad is None:",
        "if True:",
        (PADDED,),
    ),
    # --- committing a pass, vectorised (length and EOS criteria only)
    Mutant(
        "vectorised-first-eos-only",
        "the vectorised commit checks only the first of several EOS ids",
        "fixed_point.py",
        "Output._commit_at_once",
        "hit = torch.isin(new, self._eos) & running[:, None]",
        "hit = torch.isin(new, self._eos[:1]) & running[:, None]",
        (f"{MULTITOKEN}::test_several_eos_ids_end_rows_inside_multi_token_passes",),
    ),
    Mutant(
        "vectorised-emit-past-stop",
        "the vectorised commit emits the whole agreed prefix after every row has hit its EOS",
        "fixed_point.py",
        "Output._commit_at_once",
        "emitted = max(ending) + 1 if all(end < commit for end in ending) else commit",
        "emitted = commit",
        (
            f"{MULTITOKEN}::test_tokens_only_output_ends_at_an_eos_inside_a_pass",
            f"{MULTITOKEN}::test_several_eos_ids_end_rows_inside_multi_token_passes",
        ),
    ),
    Mutant(
        "vectorised-tokens-after-eos",
        "the vectorised commit leaves the tokens after a row's EOS unpadded",
        "fixed_point.py",
        "Output._commit_at_once",
        "tokens = torch.where(step[None, :] > first_eos[:, None], self.pad.to(new.device), tokens)",
        "tokens = tokens",
        (f"{MULTITOKEN}::test_several_eos_ids_end_rows_inside_multi_token_passes",),
    ),
    # --- the joint fixed-point loop
    Mutant(
        "batch-commits-max",
        "a batch commits the max instead of the min accepted length",
        "fixed_point.py",
        "Output.commit",
        "commit = int(accept.min())",
        "commit = int(accept.max())",
        (PADDED, f"{MULTITOKEN}::test_rows_that_converge_at_different_passes"),
    ),
    Mutant(
        "vectorised-batch-commits-max",
        "the vectorised commit takes the max instead of the min accepted length",
        "fixed_point.py",
        "Output._commit_at_once",
        "commit = min(accepts)",
        "commit = max(accepts)",
        (f"{ROWS}::test_a_warm_start_gives_each_row_its_own_guesses",),
    ),
    Mutant(
        "finished-rows-hold-back",
        "rows that have finished still limit how much the batch commits",
        "fixed_point.py",
        "solve_blocks",
        "accept = torch.where(out.unfinished, accepted_length(block[:, : r - 1], new[:, : r - 1]), r)",
        "accept = accepted_length(block[:, : r - 1], new[:, : r - 1])",
        (f"{MULTITOKEN}::test_finished_rows_do_not_hold_back_the_later_blocks_of_a_joint_batch",),
    ),
    Mutant(
        "accept-all-matches",
        "acceptance counts every matching guess, not the agreeing prefix",
        "fixed_point.py",
        "accepted_length",
        "matches.cumprod(dim=-1).sum(dim=-1)",
        "matches.sum(dim=-1)",
        (SEVERAL,),
    ),
    Mutant(
        "finished-row-fed-guesses",
        "a row that ended in the last pass is fed its guesses, not padding, in the next one",
        "fixed_point.py",
        "solve_blocks",
        "block = out.mask_finished(block)",
        "block = block",
        (PADDED,),
    ),
    Mutant(
        "fixed-tokens-counts-ties",
        "a token is counted as fixed when it became right in the same iteration as its prefix",
        "stats.py",
        "count_fixed",
        "(last_change < prefix_right) & valid",
        "(last_change <= prefix_right) & valid",
        (f"{MULTITOKEN}::test_fixed_tokens_of_a_joint_batch_with_finished_rows",),
    ),
    Mutant(
        "kwargs-advance-by-window",
        "attention mask and position state advance by the whole window, not the committed tokens",
        "jacobi.py",
        "_ForwardBlocks.keep",
        "self.kwargs = extend_kwargs(self.kwargs, kept,",
        "self.kwargs = extend_kwargs(self.kwargs, fed,",
        (SEVERAL,),
    ),
    Mutant(
        "window-positions-shifted",
        "window position ids are one too high",
        "compat.py",
        "window_inputs",
        'kwargs.pop("inputs_embeds", None)',
        'kwargs.pop("inputs_embeds", None)\n'
        'kwargs["position_ids"] = torch.arange(past + 1, past + 1 + k).expand(sequence.shape[0], k)',
        (SEVERAL,),
    ),
    # --- caches
    Mutant(
        "rollback-keeps-a-stale-slot",
        "cache roll-back keeps one rejected position",
        "cache.py",
        "rollback",
        "_rollback_layer(layer, current, keep)",
        "_rollback_layer(layer, current, keep + 1 if drop > 1 else keep)",
        (SEVERAL,),
    ),
    Mutant(
        "static-stale-slots-kept",
        "static-cache roll-back (layers without crop) leaves the rejected slots filled",
        "cache.py",
        "_rollback_layer",
        "keys[..., keep:current, :] = 0\nvalues[..., keep:current, :] = 0",
        "pass",
        (f"{MULTITOKEN}::test_static_cache_left_as_autoregressive_decoding_leaves_it",),
        releases="<5.27",  # 5.27's static layers crop; 4.57 and 5.5 zero the slots
    ),
    Mutant(
        "sliding-window-not-recording",
        "sliding-window caches are not told to record the past before roll-back",
        "cache.py",
        "prepare_for_rollback",
        'if hasattr(cache, "activate_past_recording"):',
        "if False:",
        (f"{MULTITOKEN}::test_sliding_window_longer_than_the_window",),
        releases=">=5.27",  # older caches cannot record: they fall back before this line matters
    ),
    Mutant(
        "recurrent-states-not-recorded",
        "state-space layers are not asked to keep their per-token states for the window",
        "cache.py",
        "prepare_for_rollback",
        "cache.activate_past_recording(recurrent_states_to_keep=window)",
        "cache.activate_past_recording()",
        (f"{ARCHITECTURES}::test_exact_when_passes_commit_several_tokens",),
        releases=">=5.27",
    ),
    # --- per-row progress (rows.py)
    Mutant(
        "rows-positions-count-holes",
        "row-by-row position ids advance by the longest accepted run, not each row's own",
        "rows.py",
        "RowForward.keep",
        "self.next_position = self.next_position + accepted",
        "self.next_position = self.next_position + longest",
        (f"{ROWS}::test_each_row_needs_only_its_own_passes",),
    ),
    Mutant(
        "rows-holes-visible",
        "a row's rejected slots stay visible to attention (one more slot kept per row)",
        "rows.py",
        "RowForward.keep",
        "kept = torch.arange(longest, device=accepted.device)[None, :] < accepted[:, None]",
        "kept = torch.arange(longest, device=accepted.device)[None, :] <= accepted[:, None]",
        (f"{ROWS}::test_each_row_needs_only_its_own_passes",),
    ),
    Mutant(
        "rows-compaction-unmasks-padding",
        "after squeezing the holes out, the left padding that compaction adds is left visible",
        "rows.py",
        "RowForward.compact",
        "self.mask = order.values[:, self.slots - longest :].contiguous()",
        "self.mask = torch.ones_like(order.values[:, self.slots - longest :])",
        (f"{ROWS}::test_squeezing_the_holes_out_keeps_the_output",),
    ),
    Mutant(
        "rows-compaction-one-width",
        "compaction gathers values with the keys' width (latent attention's differ)",
        "rows.py",
        "RowForward.compact",
        "layer.values = _gather_slots(layer.values, index)",
        "layer.values = layer.values.gather(2, index[:, None, :, None].expand_as(layer.keys))",
        (f"{ARCHITECTURES}::test_latent_attention_padded_batch_row_by_row_with_compaction",),
    ),
    Mutant(
        "rows-leave-before-converged",
        "a row leaves the batch before its final block converged",
        "rows.py",
        "_Block._leaving",
        "return (self.ended | ((open_ == 0) & self.final)) & self.held",
        "return (self.ended | (open_ <= 1)) & self.held",
        (f"{ROWS}::test_each_row_needs_only_its_own_passes", f"{ROWS}::test_rows_ending_at_their_eos_leave_the_batch"),
    ),
    # --- the compiled path (static.py): write offsets and widths
    Mutant(
        "static-positions-shifted",
        "fixed-width passes write at position ids one too high",
        "static.py",
        "StaticBlocks.run",
        "positions = self.offsets[self.fed] + past",
        "positions = self.offsets[self.fed] + past + 1",
        ("tests/test_compiled.py::test_compiled_multi_token_passes",),
    ),
    Mutant(
        "static-logits-of-the-filler",
        "a pass narrower than its fixed width reads the logits at the window's end (the filler's)",
        "static.py",
        "StaticBlocks.run",
        "return logits[:, :r].clone()",
        "return logits[:, -r:].clone()",
        ("tests/test_compiled.py::test_compiled_multi_token_passes",),
    ),
    Mutant(
        "static-pads-not-counted",
        "left padding is not subtracted from the fixed-width passes' position ids",
        "static.py",
        "StaticBlocks.__init__",
        "pads = prompt - self.mask[:, :prompt].sum(-1)",
        "pads = pads",
        ("tests/test_compiled.py::test_compiled_path_equals_greedy_with_left_padding",),
    ),
    # --- per-row progress on the compiled path (static_rows.py)
    Mutant(
        "static-rows-holes-visible",
        "on the compiled path a row's first rejected slot stays visible to attention",
        "static_rows.py",
        "StaticRows.keep",
        "(self.steps[written][:, :longest] < kept[:, None]).long()",
        "(self.steps[written][:, :longest] <= kept[:, None]).long()",
        (f"{ROWS}::test_each_row_needs_only_its_own_passes",),
    ),
    Mutant(
        "static-rows-positions-count-holes",
        "on the compiled path row positions advance by the longest accepted run, not each row's own",
        "static_rows.py",
        "StaticRows.keep",
        "self.next_position += kept",
        "self.next_position += longest",
        (f"{ROWS}::test_each_row_needs_only_its_own_passes",),
    ),
    Mutant(
        "static-rows-compaction-keys-only",
        "compacting a full static cache moves the keys and leaves the values where they were",
        "static_rows.py",
        "StaticRows.compact",
        "for states in (layer.keys, layer.values):",
        "for states in (layer.keys,):",
        (f"{STATIC_ROWS}::test_a_full_cache_is_compacted_in_place",),
    ),
    # --- horizon="auto"
    Mutant(
        "auto-picks-the-dearest",
        'horizon="auto" picks the width of most, not least, measured time per committed token',
        "width.py",
        "WidthPolicy.best",
        "return min(candidates, key=lambda w: timed.get(w, table[w]))",
        "return max(candidates, key=lambda w: timed.get(w, table[w]))",
        (f"{ROWS}::test_width_policy_corrects_its_table_with_timed_calls",),
    ),
    Mutant(
        "auto-table-picks-the-dearest",
        'horizon="auto" picks the width its pass-cost table prices highest per committed token',
        "width.py",
        "WidthPolicy.best",
        "return min(candidates, key=lambda w: table[w] * (1.0 if w == 1 else 1.0 + self.margin))",
        "return max(candidates, key=lambda w: table[w] * (1.0 if w == 1 else 1.0 + self.margin))",
        (f"{ROWS}::test_width_policy_explores_then_picks_the_cheapest_per_token",),
    ),
    # --- which families decode in parallel
    Mutant(
        "causality-probe-ignored",
        "a model whose attention is not causal is decoded with full windows",
        "support.py",
        "check_support",
        "return None if is_causal(model) else NOT_CAUSAL",
        "return None",
        (f"{ARCHITECTURES}::test_bidirectional_model_falls_back_to_one_token_per_pass",),
    ),
    Mutant(
        "fallback-table-ignored",
        "families listed for one token per pass (Idefics v1, XLM) get full windows",
        "support.py",
        "check_support",
        "if kind in FALLBACK:\n    return FALLBACK[kind]",
        "pass",
        (
            f"{ARCHITECTURES}::test_fallback_family_decodes_one_token_per_pass_with_a_warning",
            f"{ARCHITECTURES}::test_xlm_falls_back_to_one_token_per_pass",
        ),
    ),
    # --- approximate acceptance: the bounds it promises
    Mutant(
        "bin-tolerance-one-bin-wider",
        "relaxed acceptance accepts guesses one bin further than its tolerance",
        "acceptance.py",
        "BinTolerance.__call__",
        "((guessed - chosen).abs() <= self.tolerance)",
        "((guessed - chosen).abs() <= self.tolerance + 1)",
        ("tests/test_acceptance.py::test_every_committed_token_is_within_k_bins_of_the_models_choice",),
    ),
    Mutant(
        "early-exit-at-its-threshold",
        "early exit ends a block when a pass changes as many tokens as its threshold, not fewer",
        "acceptance.py",
        "EarlyExit.__call__",
        "(guesses != outputs).sum(-1, keepdim=True) < self.changes",
        "(guesses != outputs).sum(-1, keepdim=True) <= self.changes",
        ("tests/test_acceptance.py::test_early_exit_leaves_fewer_than_its_threshold_tokens_off_greedy_per_block",),
    ),
    # --- LeRobot's pi0_fast adapter (the LeRobot venv)
    Mutant(
        "pi0-fast-rows-stop-one-by-one",
        "pi0_fast rows stop one by one at their own '|' instead of batch-wide",
        "lerobot/token_decoding.py",
        "BatchEndMarker.__call__",
        "return ended.all().expand(input_ids.shape[0]).clone()",
        "return ended.clone()",
        ("tests/sim/test_pi0_fast.py::test_rows_that_ended_keep_holding_their_guesses_to_account",),
        group="sim",
    ),
)


@dataclass
class Result:
    name: str
    bug: str
    file: str
    tests: list[str]
    status: str  # killed | survived | stale | error | other release
    failed: list[str] = field(default_factory=list)


class StalePatch(ValueError):
    """A mutant no longer applies: its function is gone, or its text does not occur exactly once in it."""


def _span(tree: ast.Module, within: str) -> tuple[int, int]:
    """First and last line (1-based) of the function or class ``within`` (dotted: ``Class.method``)."""
    body: list[ast.stmt] = tree.body
    node: ast.AST | None = None
    kinds = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
    for part in within.split("."):
        node = next((n for n in body if isinstance(n, kinds) and n.name == part), None)
        if node is None:
            raise StalePatch(f"no {within} (missing {part})")
        body = node.body
    assert node is not None
    first = min([node.lineno, *(d.lineno for d in getattr(node, "decorator_list", []))])
    return first, node.end_lineno or node.lineno


def _pattern(text: str) -> re.Pattern[str]:
    """``text`` with each run of white space matching any run of white space."""
    return re.compile(r"\s+".join(re.escape(part) for part in text.split()))


def apply_patch(source: str, mutant: Mutant) -> str:
    """The mutated source. The match must be unique inside ``mutant.within``, so a stale list fails loudly."""
    try:
        first, last = _span(ast.parse(source), mutant.within)
    except StalePatch as err:
        raise StalePatch(f"{mutant.name}: {err} in {mutant.file}; update the list") from err
    lines = source.splitlines(keepends=True)
    start, end = sum(map(len, lines[: first - 1])), sum(map(len, lines[:last]))
    hits = list(_pattern(mutant.old).finditer(source, start, end))
    if len(hits) != 1:
        raise StalePatch(f"{mutant.name}: its text occurs {len(hits)} times in {mutant.within} ({mutant.file})")
    hit = hits[0]
    indent = " " * (hit.start() - source.rfind("\n", 0, hit.start()) - 1)
    new = textwrap.indent(textwrap.dedent(mutant.new), indent)[len(indent) :]
    mutated = source[: hit.start()] + new + source[hit.end() :]
    compile(mutated, mutant.file, "exec")  # a SyntaxError here is a broken mutant, not a caught bug
    return mutated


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


def failed_tests(output: str) -> list[str]:
    """Test ids from pytest's short summary (``-rfE``): failures and errors."""
    found = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", output, flags=re.MULTILINE)
    return list(dict.fromkeys(found))  # in the order they ran


def run_selection(src: Path, tests: tuple[str, ...], stop_first: bool) -> tuple[int, list[str], str]:
    """Run ``tests`` against the package in ``src``: (pytest's exit status, failing test ids, last line)."""
    args = [sys.executable, "-m", "pytest", *tests, "-q", "-p", "no:cacheprovider", "-rfE", "--no-header"]
    args += ["-x"] if stop_first else []
    proc = subprocess.run(args, env=environment_for(src), cwd=ROOT, capture_output=True, text=True)
    output = (proc.stdout + proc.stderr).strip()
    if "mutation check: imported" in output:
        raise SystemExit("pytest imported another pdvla_generate than the mutant; check PYTHONPATH handling")
    return proc.returncode, failed_tests(output), output.splitlines()[-1] if output else ""


def release() -> Version:
    return Version(version("transformers"))


def runs_here(mutant: Mutant) -> bool:
    """Whether this interpreter's transformers release runs the mutant's code path."""
    return release() in SpecifierSet(mutant.releases) if mutant.releases else True


def check(mutant: Mutant, stop_first: bool, pristine: Path) -> Result:
    result = Result(mutant.name, mutant.bug, ENGINE + mutant.file, list(mutant.tests), "other release")
    with tempfile.TemporaryDirectory(prefix="pdvla-mutant-") as tmp:
        try:
            src = make_copy(Path(tmp), mutant, pristine)
        except StalePatch as err:
            result.status, result.failed = "stale", [str(err)]
            return result
        except SyntaxError as err:
            result.status, result.failed = "error", [f"the mutant does not compile: {err}"]
            return result
        if not runs_here(mutant):
            result.failed = [f"runs on transformers {mutant.releases}, this is {release()}"]
            return result
        code, failed, last = run_selection(src, mutant.tests, stop_first)
    if code == 1 and failed:
        result.status, result.failed = "killed", failed
    elif code == 0:
        result.status = "survived"
    else:  # collection error, no tests run, crash: not evidence that a test catches the bug
        result.status, result.failed = "error", [f"pytest exit {code}: {last}"]
    return result


def baseline(mutants: list[Mutant], pristine: Path, isolated: bool) -> list[str]:
    """Failures of the unmutated package on the selections the mutants here use (must be none). ``isolated``
    runs each selection alone, as a mutant's runs, so a test that fails only alone is not taken for a catch;
    else all in one pytest run (CI's fast mode: minutes less)."""
    failures = []
    selections = list(dict.fromkeys(m.tests for m in mutants if runs_here(m)))
    if not isolated:
        selections = [tuple(dict.fromkeys(t for tests in selections for t in tests))] if selections else []
    with tempfile.TemporaryDirectory(prefix="pdvla-baseline-") as tmp:
        src = make_copy(Path(tmp), None, pristine)
        for tests in tqdm(selections, desc="baseline", unit="selection"):
            code, failed, last = run_selection(src, tests, stop_first=False)
            failures += failed or ([f"{' '.join(tests)}: {last}"] if code else [])
    return failures


def environment_name() -> str:
    lerobot = importlib.util.find_spec("lerobot") is not None
    return f"transformers-{release()}" + ("-lerobot" if lerobot else "")


def markdown(results: list[Result], stop_first: bool, environment: str) -> str:
    mode = "first failure only (--fast)" if stop_first else "whole targeted selections"
    counts = {s: sum(r.status == s for r in results) for s in ("killed", "survived", "stale", "error", "other release")}
    lines = [
        f"# Mutation check: {environment}",
        "",
        f"Planted engine bugs and the targeted tests that catch them ({mode}); `scripts/mutation_check.py` reruns "
        f"it. {', '.join(f'{n} {s}' for s, n in counts.items() if n)}.",
        "",
        "| mutant | bug | file | status | tests failed | first failing test |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        first = r.failed[0] if r.failed else ""
        count = len(r.failed) if r.status == "killed" else 0
        cells = [r.name, r.bug, f"`{r.file}`", r.status, str(count), f"`{first}`" if first else ""]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def write(results: list[Result], stop_first: bool, out: Path, environment: str) -> None:
    from pdvla_generate.io import atomic_write_json, atomic_write_text

    record = {
        "environment": environment,
        "python": sys.version.split()[0],
        "stop_at_first_failure": stop_first,
        "mutants": [asdict(r) for r in results],
    }
    atomic_write_json(out / f"mutation_check_{environment}.json", record)
    atomic_write_text(out / f"mutation_check_{environment}.md", markdown(results, stop_first, environment))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="mutant names to run (default: all of the group)")
    parser.add_argument("--group", choices=("core", "sim", "all"), default="core",
                        help="the engine's mutants, the LeRobot venv's (sim), or both")  # fmt: skip
    parser.add_argument("--fast", action="store_true", help="stop each selection at its first failure (-x)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder for mutation_check_<env>.json/.md")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(f"{m.name} [{m.group}{', ' + m.releases if m.releases else ''}]: {m.bug}" for m in MUTANTS))
        return 0
    names = {m.name for m in MUTANTS}
    if args.only and (unknown := sorted(set(args.only) - names)):
        raise SystemExit(f"unknown mutants {unknown}; see --list")
    chosen = [m for m in MUTANTS if (m.name in args.only if args.only else args.group in (m.group, "all"))]
    environment = environment_name()
    with tempfile.TemporaryDirectory(prefix="pdvla-snapshot-") as snapshot:
        # one snapshot of src/ for the whole run: edits made meanwhile do not mix into the mutants
        pristine = Path(snapshot) / "src"
        shutil.copytree(ROOT / "src", pristine, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        broken = baseline(chosen, pristine, isolated=not args.fast)
        if broken:
            print("the unmutated package fails its selections:", *broken, sep="\n  ")
            return 1
        results = [check(m, args.fast, pristine) for m in tqdm(chosen, desc="mutants", unit="mutant")]
    args.out.mkdir(parents=True, exist_ok=True)
    write(results, args.fast, args.out, environment)
    print(markdown(results, args.fast, environment))
    return 1 if any(r.status in ("survived", "stale", "error") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
