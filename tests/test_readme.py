"""The README cannot drift: every Python block runs as written, every ``pfp-rl`` option it shows exists, the
shapes its comments give are the real ones, and its layout section names every file a user meets."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from pfp_rl.cli import SUBCOMMANDS, subcommand_parsers

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
FENCED = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)


def python_blocks() -> list[str]:
    """The README's ```python blocks, in order."""
    return [code for language, code in FENCED.findall(TEXT) if language == "python"]


def _collect_intersection(folder: Path) -> None:
    """What the README's ``pfp-rl collect`` command writes before its loading snippet, only smaller."""
    from pfp_rl.data.dataset import collect_expert_data

    collect_expert_data(folder / "data" / "intersection", "intersection", 1, seed=0, duration=4.0, progress=False)


SETUPS = {'load_expert_data("data/intersection")': _collect_intersection}
"""What a block needs on disk that the README makes with a command just above it, by a line of the block."""


def _stated_shapes(code: str) -> list[tuple[str, tuple[int, ...]]]:
    """``(expression, shape)`` of each line ``expression.shape  # [numbers]...`` (symbolic shapes are skipped)."""
    return [(expr, tuple(int(n) for n in dims.split(",")))
            for expr, dims in re.findall(r"^(\S.*?\.shape)\s+#\s*\[([\d,\s]+)\]", code, flags=re.M)]


@pytest.mark.parametrize("code", python_blocks(), ids=lambda code: code.splitlines()[-1][:40])
def test_every_python_block_runs_as_written(code, tmp_path, monkeypatch):
    # issue 15: the CEM block failed with NameError (PFPWorldModelEnv, model, spec, last_T_frames)
    monkeypatch.chdir(tmp_path)
    for line, setup in SETUPS.items():
        if line in code:
            setup(tmp_path)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    for expression, shape in _stated_shapes(code):
        assert tuple(eval(expression, namespace)) == shape, expression


def test_the_readme_has_its_python_blocks():
    blocks = python_blocks()
    assert len(blocks) >= 3 and any("random_batch" in b for b in blocks) and any("CEMPlanner" in b for b in blocks)
    assert ('batch["pixels"].shape', (8, 15, 3, 64, 64)) in [shape for b in blocks for shape in _stated_shapes(b)]


def _shell_lines() -> list[str]:
    """Lines of the README's non-Python code blocks (continuations joined, comments dropped) and its inline code."""
    lines = []
    for language, code in FENCED.findall(TEXT):
        if language != "python":
            lines += [line.split(" #")[0] for line in code.replace("\\\n", " ").splitlines()]
    lines += re.findall(r"`([^`\n]+)`", FENCED.sub("", TEXT))
    return lines


def cli_commands() -> list[tuple[str, list[str]]]:
    """``(sub-command, its words)`` of every ``pfp-rl SUB ...`` (or ``-m pfp_rl.cli.SUB ...``) in the README.

    ``pfp-rl a / b --x`` shows alternatives: ``a`` alone and ``b --x``.
    """
    commands = []
    for line in _shell_lines():
        for segment in re.split(r"\s*(?:&&|;)\s*|\s\|\s", line):
            match = re.search(r"(?:\bpfp-rl|-m pfp_rl\.cli\.)\s*(\S+)(.*)", segment)
            if match:
                for alternative in f"{match[1]} {match[2]}".split(" / "):
                    name, *words = alternative.split()
                    commands.append((name, words))
    return commands


def _unknown_options(parser, words: list[str]) -> list[str]:
    """The options among ``words`` that a sub-command's ``parser`` lacks, and literal values outside its choices."""
    actions = {option: action for action in parser._actions for option in action.option_strings}
    problems = []
    for i, word in enumerate(words):
        for option in re.findall(r"--[a-z][\w-]*", word):
            if option not in actions:
                problems.append(option)
            elif actions[option].choices and i + 1 < len(words) and re.fullmatch(r"[a-z_|]+", words[i + 1]):
                problems += [f"{option} {v}" for v in words[i + 1].split("|") if v not in actions[option].choices]
    return problems


def test_every_pfp_rl_option_in_the_readme_exists():
    commands = cli_commands()
    parsers = subcommand_parsers()
    assert len(commands) > 20 and {"demo", "train", "eval", "drive", "study", "collect"} <= {c for c, _ in commands}
    unknown = [(name, words) for name, words in commands if name not in parsers]
    assert not unknown, f"sub-commands that do not exist: {unknown}"
    wrong = {name: problems for name, words in commands if (problems := _unknown_options(parsers[name], words))}
    assert not wrong, f"options the README uses that `pfp-rl SUB --help` lacks: {wrong}"


def test_the_option_check_catches_a_missing_option_and_reads_alternatives():
    drive = subcommand_parsers()["drive"]
    assert _unknown_options(drive, ["--policy", "imitation|teleport", "--warp-speed", "9"]) == [
        "--policy teleport", "--warp-speed"]
    commands = cli_commands()  # `pfp-rl train / eval / visualize / drive / collect --dagger / imitate`
    assert ("visualize", []) in commands and ("collect", ["--dagger"]) in commands


def _user_files() -> list[Path]:
    """The files a user meets: the package's modules and assets, the examples, benchmarks, docs and figure scripts.

    The sub-commands' files (``pfp_rl/cli/<name>.py``) are named as a group, "one file per sub-command".
    """
    subcommands = {ROOT / "pfp_rl" / "cli" / f"{name}.py" for name in SUBCOMMANDS}
    files = [p for p in (ROOT / "pfp_rl").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and p not in subcommands]
    for folder, pattern in (("examples", "*.py"), ("benchmarks", "*.py"), ("docs", "*.md"), ("docs/figures", "*.py")):
        files += sorted((ROOT / folder).glob(pattern))
    return files


def test_the_layout_section_names_every_file_a_user_meets():
    # issue 15: the layout left out synthetic.py, assets/ and docs/ files
    layout = FENCED.search(TEXT[TEXT.index("## Development"):])[2]
    words = set(re.findall(r"[\w.]+", layout))
    missing = [str(p.relative_to(ROOT)) for p in _user_files() if p.name not in words and p.stem not in words]
    assert not missing, f"README ## Development does not name: {missing}"



def _stated_run_times(text: str) -> set[str]:
    """Every "about N s" / "about N min" (or minutes) in ``text``, as "N s" / "N min"."""
    found = re.findall(r"about (\d+(?:\.\d+)?) (s|min|minutes)\b", re.sub(r"\s+", " ", text))
    return {f"{number} {'min' if unit.startswith('min') else unit}" for number, unit in found}


def _readme_run_times(name: str) -> set[str]:
    """The run times that the README's code comments give on its ``pfp-rl NAME ...`` lines."""
    lines = [line for language, code in FENCED.findall(TEXT) if language != "python" for line in code.splitlines()]
    return set().union(*(_stated_run_times(line) for line in lines if line.startswith(f"pfp-rl {name} ")))


@pytest.mark.parametrize("name", ["demo", "study"])
def test_run_times_in_help_are_the_readmes(name):
    # issue 15: README and --help disagreed (demo 7 vs 10 min, demo --quick 30 s vs 1 min, study --quick 35 s vs 2 min)
    in_help = _stated_run_times(subcommand_parsers()[name].format_help())
    assert in_help and in_help == _readme_run_times(name)
