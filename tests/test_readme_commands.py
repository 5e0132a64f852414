"""Every ``perimeter-dual`` command the README and ``docs/commands.md`` show parses as written, and
every file it reads is shipped, committed, or written by a command above it (the README, then
``docs/commands.md``, read top to bottom on a fresh clone). ``tests/test_readme_run.py`` runs them
(slow lane)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from perimeter_dual.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
#: The pages whose commands are checked, in reading order.
PAGES = ("README.md", "docs/commands.md")
#: Options whose value is a file a command reads.
_READS = ("--policy", "--init", "--calibration", "--site")
#: Names the CLI resolves itself (not files).
_NAMES = {"shipped", "placeholder", "default"}


def readme_commands(text: str | None = None) -> list[list[str]]:
    """The ``perimeter-dual`` commands of :data:`PAGES` (or of ``text``) in order, as argv lists
    (comments dropped)."""
    text = "\n".join((ROOT / page).read_text() for page in PAGES) if text is None else text
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("#", 1)[0]
            for part in line.split("&&"):
                words = shlex.split(part)
                if words[:1] == ["perimeter-dual"]:
                    commands.append(words[1:])
    return commands


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def _written_by(argv: list[str]) -> set[str]:
    """What a command writes that a later one may read: a train folder's policy, a calibration file."""
    out = _option(argv, "--out")
    if out is None:
        return set()
    if argv[0] == "train":
        return {f"{out}/policy.zip", f"{out}/best.zip"}
    return {out}


def test_the_readme_has_commands_and_the_first_is_the_main_job():
    assert readme_commands((ROOT / "README.md").read_text())[0] == ["compare"]
    commands = readme_commands()
    assert len(commands) >= 15


@pytest.mark.parametrize("argv", readme_commands(), ids=lambda a: " ".join(a)[:60])
def test_each_readme_command_parses(argv):
    parser = build_parser()
    try:
        parser.parse_args(argv)
    except SystemExit as exc:  # argparse's way of refusing
        pytest.fail(f"`perimeter-dual {' '.join(argv)}` does not parse (exit {exc.code})")


def test_every_file_a_readme_command_reads_exists_or_is_made_above_it():
    made: set[str] = set()
    missing = []
    for argv in readme_commands():
        for option in _READS:
            path = _option(argv, option)
            if path is not None and path not in _NAMES and path not in made and not (ROOT / path).is_file():
                missing.append(f"`perimeter-dual {' '.join(argv)}` reads {path}")
        made |= _written_by(argv)
    assert not missing, missing


def test_a_readme_training_across_the_ensemble_names_a_calibration_that_has_one():
    from macro.calibration_file import SHIPPED_CALIBRATION, read_calibration

    for argv in readme_commands():
        if argv[0] == "train" and _option(argv, "--randomise") in ("calibration", "both"):
            calibration = _option(argv, "--calibration")
            path = SHIPPED_CALIBRATION if calibration in (None, "shipped", "default") else ROOT / calibration
            assert read_calibration(path).get("ensemble"), f"`{' '.join(argv)}`: {path.name} holds no ensemble"


def test_the_checks_can_fail():
    text = "```bash\nperimeter-dual evaluate --plant macro  # one\nperimeter-dual train --out a && ls\n```\n"
    assert readme_commands(text) == [["evaluate", "--plant", "macro"], ["train", "--out", "a"]]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["evaluate", "--plant", "aimsun"])


def test_the_docs_python_runs_as_written(capsys):
    blocks = [
        (page, block)
        for page in PAGES
        for block in re.findall(r"```python\n(.*?)```", (ROOT / page).read_text(), flags=re.S)
    ]
    assert blocks, "the docs show the Python API"
    for page, block in blocks:
        exec(compile(block, page, "exec"), {})
    assert "completed" in capsys.readouterr().out
