"""Clean stops (issue 33, rows 17-18): Ctrl-C ends a command with one line that says what was kept,
evaluate first shows the episodes it finished; a disk error is one line naming the path."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time

import pytest

import perimeter_dual.cli as cli
from perimeter_dual.cli import EXIT_ERROR, EXIT_INTERRUPTED, main


def test_a_disk_error_is_one_line_naming_the_path(monkeypatch, capsys):
    def full_disk(args):
        raise OSError(errno.ENOSPC, "No space left on device", "/results/compare/runs/x.json")

    monkeypatch.setitem(cli._HANDLERS, "evaluate", full_disk)
    assert main(["evaluate", "--seeds", "1"]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err == "perimeter-dual: error: /results/compare/runs/x.json: No space left on device\n"


def _as_from_a_terminal() -> None:
    """The child takes Ctrl-C as a command typed at a terminal does, whatever it inherits: a process
    started with SIGINT ignored keeps it ignored, and Python then installs no handler. In the full
    lane this test's child lost the signal in three CI dry runs (alone it never did); which earlier
    test leaves the worker so is not yet found."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def test_ctrl_c_in_evaluate_shows_what_finished_and_says_so_in_one_line(tmp_path):
    """A real SIGINT to a real `perimeter-dual evaluate` (2,000 PI episodes on macro: far more than
    can finish before the signal)."""
    argv = [sys.executable, "-m", "perimeter_dual.cli", "evaluate", "--plant", "macro", "--controller", "pi"]
    argv += ["--seeds", *map(str, range(1, 2001)), "--demand-scale", "0.5"]
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, preexec_fn=_as_from_a_terminal
    )
    lines = []
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:  # wait for the first finished episode
        line = proc.stderr.readline()
        lines.append(line)
        if line.startswith("[1/2000]"):
            break
    else:
        proc.kill()
        pytest.fail(f"no episode finished: {lines}")
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_INTERRUPTED, (out, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "perimeter-dual: evaluate interrupted; the episodes that finished are shown above" in err
    rows = [r for r in out.splitlines() if r.split()[:2] == ["macro", "pi"]]
    assert 1 <= len(rows) < 2000 and all(r.split()[-1] == "completed" for r in rows)


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--controller", "pi", "--address", "1.2.3.4:6379"], "--address names a Ray cluster"),
        (["--controller", "pi", "--executor", "local", "--address", "x:1"], "--address names a Ray cluster"),
        (["--controller", "npc", "--series"], "--series adds the time series to --json"),
        (["--controller", "npc", "--skewed-side", "south"], "--skewed-side names the side --feeder-skew weights"),
        (["--controller", "npc", "npc"], "--controller names npc more than once"),
        (["--controller", "npc", "--seeds", "2", "2"], "--seeds names 2 more than once"),
    ],
)
def test_a_flag_that_needs_another_is_refused_without_it(flags, needle, capsys):
    assert main(["evaluate", "--plant", "macro", "--seeds", "1", *flags]) == EXIT_ERROR
    assert needle in capsys.readouterr().err


def test_a_sweep_refuses_its_own_parameter_as_an_option_and_repeated_points(capsys):
    argv = ["sweep", "peakedness", "--controllers", "npc", "--seeds", "1", "--values", "1", "2"]
    assert main([*argv, "--peakedness", "3"]) == EXIT_ERROR
    assert "--peakedness is what `sweep peakedness` varies" in capsys.readouterr().err
    assert main(["sweep", "demand_scale", "--controllers", "npc", "--seeds", "1", "--values", "1", "1"]) == EXIT_ERROR
    assert "--values names 1.0 more than once" in capsys.readouterr().err
