"""The README and docs/ stay true: their code runs, their commands exist, their links resolve.

- every fenced ```python block runs, unless the line before it says ``<!-- not run: reason -->``;
- every ``pdvla ...`` command (in ```bash blocks and inline code) names a command that exists;
- every relative link points to a file in the repository (and to a heading there, for ``#anchors``);
- no result file under benchmarks/results/ holds an absolute path of the machine that wrote it;
- the README stays short and keeps the two set-up commands CI runs, byte for byte.

Each check is a function returning the problems it found, so the last tests can show that each one fails
on a broken input.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from pdvla_generate.bench import SUBCOMMANDS
from pdvla_generate.cli import COMMANDS
from pdvla_generate.deploy.cli import COMMANDS as DEPLOY_COMMANDS

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
RESULTS = ROOT / "benchmarks" / "results"

DEMO_COMMAND = "bash scripts/sim_venv.sh && .venv-sim/bin/pdvla sim demo"
TEST_COMMAND = (
    'python3 -m venv .venv && .venv/bin/pip install -q torch==2.13.0 -e ".[test]" && .venv/bin/python -m pytest '
    "&& bash scripts/sim_venv.sh && MUJOCO_GL=egl .venv-sim/bin/python -m pytest tests/sim"
)
MAX_README_LINES = 250
BLOCK_TIMEOUT_S = 300

SKIP_MARKER = re.compile(r"^\s*<!--\s*not run\b(?::\s*(?P<reason>.*?))?\s*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w+-]*)\s*$")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?(?P<target>[^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
COMMAND = re.compile(r"(?:^|(?<=[\s/;&|(]))pdvla[ \t]+(?P<command>[a-z][\w-]*)(?:[ \t]+(?P<sub>[a-z][\w-]*))?")
INLINE_CODE = re.compile(r"`([^`\n]+)`")
MACHINE_PATHS = ("/work/", "/home/", "/tmp/", "/root/", "/Users/")


@dataclass(frozen=True)
class Block:
    """One fenced code block: its language, its text, where it starts, and its skip marker, if any."""

    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    marker: str | None  # the line before the fence, when it is a ``<!-- not run ... -->`` comment

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def fenced_blocks(path: Path, text: str | None = None) -> list[Block]:
    """Every fenced block of a Markdown file, in order."""
    lines = (path.read_text() if text is None else text).splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        opened = FENCE.match(lines[i])
        if not opened:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "```"), None)
        if end is None:
            raise AssertionError(f"{path}:{i + 1}: a fence that is never closed")
        before = lines[i - 1] if i > 0 else ""
        indent = len(opened["indent"])
        code = "\n".join(line[indent:] for line in lines[i + 1 : end]) + "\n"
        marker = before if SKIP_MARKER.match(before) else None
        blocks.append(Block(path, i + 1, opened["lang"], code, marker))
        i = end + 1
    return blocks


def marker_problems(path: Path, text: str | None = None) -> list[str]:
    """Skip markers need a reason, and must sit right before a ```python fence."""
    text = path.read_text() if text is None else text
    fences = {b.line - 1: b for b in fenced_blocks(path, text)}  # the marker's line, 1-based
    problems = []
    for number, line in enumerate(text.splitlines(), 1):
        found = SKIP_MARKER.match(line)
        if found is None:
            if "not run" in line and "<!--" in line:
                problems.append(f"{path.name}:{number}: malformed marker {line.strip()!r}")
            continue
        if not (found["reason"] or "").strip():
            problems.append(f"{path.name}:{number}: '<!-- not run -->' without a reason")
        block = fences.get(number)
        if block is None or block.lang != "python":
            problems.append(f"{path.name}:{number}: a 'not run' marker that is not right before a ```python fence")
    return problems


def run_block(code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run a snippet as a user would: a fresh interpreter (this one: the core venv), offline, one thread."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S
    )


def sim_subcommands() -> set[str]:
    """The ``pdvla sim`` subcommands, read off its own argparse parser (``--help`` needs no lerobot)."""
    done = subprocess.run(
        [sys.executable, "-m", "pdvla_generate.cli", "sim", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert done.returncode == 0, done.stderr
    found = re.search(r"\{([\w,-]+)\}", done.stdout)
    assert found, f"no subcommand list in `pdvla sim --help`:\n{done.stdout}"
    return set(found[1].split(","))


def command_problems(text: str, sim: set[str]) -> list[str]:
    """``pdvla X [Y]`` where X is not a command, or Y is not a subcommand of ``bench`` / ``sim`` / ``deploy``."""
    problems = []
    for found in COMMAND.finditer(text.replace("\\\n", " ")):
        command, sub = found["command"], found["sub"]
        if command not in COMMANDS:
            problems.append(f"unknown command: pdvla {command}")
        elif command == "bench" and sub is not None and sub not in SUBCOMMANDS:
            problems.append(f"unknown bench subcommand: pdvla bench {sub}")
        elif command == "sim" and sub not in sim:
            problems.append(f"unknown or missing sim subcommand: pdvla sim {sub}")
        elif command == "deploy" and sub not in DEPLOY_COMMANDS:
            problems.append(f"unknown or missing deploy subcommand: pdvla deploy {sub}")
    return problems


def commands_in(path: Path) -> str:
    """The text a reader would run: ```bash blocks, and inline code that starts with ``pdvla``."""
    text = path.read_text()
    parts = [b.code for b in fenced_blocks(path, text) if b.lang in ("bash", "sh", "shell", "console")]
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    parts += [span for span in INLINE_CODE.findall(prose) if span.startswith("pdvla ")]
    return "\n".join(parts)


def github_anchor(heading: str) -> str:
    """The id GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {github_anchor(m[1]) for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, flags=re.M)}


def link_problems(path: Path, text: str | None = None, root: Path = ROOT) -> list[str]:
    """Relative links that leave the repository (``root``), name a missing file, or a missing heading."""
    text = path.read_text() if text is None else text
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    problems = []
    for found in LINK.finditer(prose):
        target = found["target"]
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path.resolve()
        if not resolved.is_relative_to(root.resolve()):
            problems.append(f"{path.name}: {target} points outside the repository")
        elif not resolved.exists():
            problems.append(f"{path.name}: {target} does not exist")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            problems.append(f"{path.name}: {target}: no heading #{anchor} in {resolved.name}")
    return problems


def absolute_path_problems(path: Path, text: str | None = None) -> list[str]:
    text = path.read_text(errors="replace") if text is None else text
    return [
        f"{path.name}:{number}: {marker!r} in {line.strip()[:160]!r}"
        for number, line in enumerate(text.splitlines(), 1)
        for marker in MACHINE_PATHS
        if marker in line
    ]


# ---------------------------------------------------------------------------------------------- the docs

PYTHON_BLOCKS = [b for page in PAGES for b in fenced_blocks(page) if b.lang == "python"]


def test_the_pages_exist_and_have_code() -> None:
    names = {p.name for p in PAGES}
    expected = {"README.md", "api.md", "vla.md", "robots.md", "openvla.md", "pi0_fast.md", "benchmarks.md"}
    assert expected <= names and "beyond-the-paper.md" in names
    assert sum(b.marker is None for b in PYTHON_BLOCKS) >= 5, "most Python blocks should run"


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=lambda b: b.name)
def test_python_block_runs(block: Block, tmp_path: Path) -> None:
    if block.marker is not None:
        reason = SKIP_MARKER.match(block.marker)["reason"]  # type: ignore[index]
        assert reason, f"{block.name}: a skipped block needs a reason"
        pytest.skip(f"not run: {reason}")
    done = run_block(block.code, tmp_path)
    assert done.returncode == 0, f"{block.name} failed:\n{block.code}\n--- stderr ---\n{done.stderr[-4000:]}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_skip_markers_have_reasons(page: Path) -> None:
    assert marker_problems(page) == []


@pytest.fixture(scope="module")
def sim() -> set[str]:
    names = sim_subcommands()
    assert {"record", "train", "eval", "demo"} <= names
    return names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pdvla_commands_exist(page: Path, sim: set[str]) -> None:
    assert command_problems(commands_in(page), sim) == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    assert link_problems(page) == []


def test_result_files_hold_no_absolute_paths() -> None:
    files = sorted(p for p in RESULTS.iterdir() if p.suffix in (".json", ".md"))
    assert files, f"no result files in {RESULTS}"
    problems = [problem for path in files for problem in absolute_path_problems(path)]
    assert problems == []


def test_readme_is_short_and_keeps_the_setup_commands() -> None:
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) < MAX_README_LINES, f"README.md has {len(lines)} lines; move detail to docs/"
    bash = [b.code.strip() for b in fenced_blocks(README, text) if b.lang == "bash"]
    for command in (DEMO_COMMAND, TEST_COMMAND):
        assert command in bash, f"README.md lost the set-up command, byte for byte: {command}"
        after = lines[lines.index(command) + 1 :]
        cost = next(line for line in after if line.strip() and line.strip() != "```")
        assert re.match(r"^Takes about .+ on a 2-core CPU; installs .+\.$", cost), cost


# ------------------------------------------------------------------------- each check can fail


def test_checks_catch_breakage(tmp_path: Path) -> None:
    (tmp_path / "repo").mkdir()
    page = tmp_path / "repo" / "page.md"
    broken = (
        "<!-- not run -->\n```python\nprint(1)\n```\n"
        "<!-- not run: stray, before a bash block -->\n```bash\npdvla bogus\n```\n"
        "[gone](missing.md) [out](../../outside.md) [anchor](page.md#nowhere) [ok](page.md#a-heading)\n"
        "# A heading\n"
    )
    assert len(marker_problems(page, broken)) == 2
    assert [b.lang for b in fenced_blocks(page, broken)] == ["python", "bash"]
    page.write_text(broken)
    assert len(link_problems(page, root=tmp_path / "repo")) == 3
    assert run_block("raise SystemExit(3)", tmp_path).returncode == 3
    sim = {"record", "eval"}
    found = command_problems(
        "pdvla bogus\n.venv-sim/bin/pdvla sim nope\npdvla bench nope --x\npdvla sim \\\n  eval\npdvla deploy up\n"
        "pdvla deploy serve --port=8080",
        sim,
    )
    assert found == [
        "unknown command: pdvla bogus",
        "unknown or missing sim subcommand: pdvla sim nope",
        "unknown bench subcommand: pdvla bench nope",
        "unknown or missing deploy subcommand: pdvla deploy up",
    ]
    assert command_problems("pip install pdvla-generate; lerobot_policy_pdvla; --policy.type=pdvla --x", sim) == []
    assert absolute_path_problems(page, '{"policy": "/work/runs/x"}') != []
    assert github_anchor("The demo: `pdvla sim demo`") == "the-demo-pdvla-sim-demo"
