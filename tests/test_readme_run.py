"""Every ``perimeter-dual`` command of the README and ``docs/commands.md`` runs as written (slow lane).

The commands run in order, as ``perimeter-dual`` subprocesses, in a temporary copy of the working
folder (its tracked files), so each reads what the commands above it wrote. A macro command runs
whole; a long one (SUMO, training, a sweep) runs on a small budget: :data:`BUDGETS` lists, for
each such command as written, the options set (replaced where the command gives them, added where
it does not) and why the command still means what it says. A command that cannot be made small
runs parsing-only (``tests/test_readme_commands.py`` parses it) and :data:`PARSE_ONLY` says why;
what it would have written, where a command below reads it, is a committed file named there.

A command passes when it exits 0 and writes what it names (``--out``; a training's policy, after at
least one PPO update). 375 s here on two cores that other work shared (load about 5); ``-s``
prints each command's time.
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from test_readme_commands import ROOT, readme_commands

#: A tenth of the default demand: SUMO runs the 135-minute episode in about 5 s (0.8: 140 s).
SMALL_DEMAND = ("--demand-scale", "0.1")
#: One PPO update on macro (its batch of 25 episodes).
ONE_MACRO_UPDATE = ("--episodes", "25")


@dataclass(frozen=True)
class Budget:
    """What the test sets on a command, and why it keeps the command's meaning."""

    why: str
    options: dict[str, tuple[str, ...]] = field(default_factory=dict)


@dataclass(frozen=True)
class ParseOnly:
    """A command the test only parses: why, and the committed files that stand in for what it writes."""

    why: str
    stand_ins: dict[str, str] = field(default_factory=dict)


def _opts(*pairs: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    return {pair[0]: tuple(pair[1:]) for pair in pairs}


_COMPARE_SMALL = Budget(
    "the main job on both plants and the profile's seeds (macro 1..10, SUMO 1..3), NPC and PI at a tenth of "
    "the demand, no PPO (its 2 x 1,200 training episodes; the train commands below run training); the second "
    "`compare` is the same job and finds every run stored",
    _opts(("--controllers", "npc", "pi"), ("--state-designs",), SMALL_DEMAND),
)
_SWEEP_SMALL = "150 episodes, 50 of them the MPC (7 s each): the sweep over two of the study's values, seed 1"

#: Commands run on a small budget, by the command as written (``shlex.join`` of its words).
BUDGETS: dict[str, Budget] = {
    "compare": _COMPARE_SMALL,
    "compare --out results/compare --profile quick": _COMPARE_SMALL,
    "evaluate --plant micro --controller npc pi --seeds 1 2 3 --workers 2": Budget(
        "both controllers on SUMO, one seed, a tenth of the demand", _opts(("--seeds", "1"), SMALL_DEMAND)
    ),
    "train --plant macro --state 6d --out runs/ppo-macro": Budget(
        "training on macro, one update", _opts(ONE_MACRO_UPDATE)
    ),
    "train --plant macro --randomise both --calibration docs/results/calibration-ensemble/cal.json "
    "--out runs/ppo-ensemble": Budget("a member and a demand drawn per episode, one update", _opts(ONE_MACRO_UPDATE)),
    "evaluate --plant meso --controller ppo --policy runs/ppo-macro/policy.zip": Budget(
        "the macro policy on meso, one seed, a tenth of the demand", _opts(("--seeds", "1"), SMALL_DEMAND)
    ),
    "train --plant micro --init runs/ppo-macro/policy.zip --out runs/ppo-micro": Budget(
        "fine-tuning on SUMO, the best kept on one seed, a tenth of the demand, 8 episodes: its episodes end "
        "sooner there than the rollout of 4 assumes, and the budget would stop that rollout before its update",
        _opts(("--episodes", "8"), ("--eval-seeds", "4"), SMALL_DEMAND),
    ),
    "train --plant meso --init runs/ppo-macro/policy.zip --eval-seeds 11 12 13 --out runs/ppo-meso": Budget(
        "fine-tuning on meso, the best kept on one seed, a tenth of the demand, 12 episodes (8 stop the "
        "first rollout before its update, as on SUMO above)",
        _opts(("--episodes", "12"), ("--eval-seeds", "11"), SMALL_DEMAND),
    ),
    "evaluate --plant micro --controller pi pi-balanced mpc-gates --feeder-skew 3 --seeds 1 2 3": Budget(
        "the three controllers on SUMO with skewed feeders, one seed, a tenth of the demand",
        _opts(("--seeds", "1"), SMALL_DEMAND),
    ),
    "train --plant macro --action pi-residual --feeder-skew 3 --out runs/ppo-gates": Budget(
        "PI-residual training with skewed feeders, one update", _opts(ONE_MACRO_UPDATE)
    ),
    "sweep demand_scale --plant macro --controllers npc pi mpc --out results/sweeps": Budget(
        _SWEEP_SMALL, _opts(("--values", "0.8", "1.2"), ("--seeds", "1"))
    ),
    "sweep peakedness --plant macro --controllers npc pi mpc --out results/sweeps": Budget(
        _SWEEP_SMALL, _opts(("--values", "1", "3"), ("--seeds", "1"))
    ),
}

_SITE = "sites/ingolstadt21"
_SITE_CHAIN = (
    "the real network's MFD and calibration need SUMO loading runs of it at two scales and two seeds "
    "at the least (about 60 s and 85 s here), and compare and train read that calibration: the chain "
    "would take this whole test's time; tests/test_site_loading.py and tests/test_site_calibration.py run each step"
)
#: Commands only parsed, by the command as written.
PARSE_ONLY: dict[str, ParseOnly] = {
    "calibrate --mode micro --scales 0.6 0.8 1.0 --seeds 1 2 3 --heldout-seeds 3 --out cal.json": ParseOnly(
        "the fit needs loading runs that congest the full grid (about 140 s per SUMO episode, nine of them and "
        "the held-out replays); tests/test_calibration_pipeline.py runs the whole pipeline on the macro plant",
        {"cal.json": "macro/data/calibration_default.json"},
    ),
    "train --plant micro --executor ray --address auto --envs 64 --episodes 1200 --stop-after 240 "
    "--out runs/ppo-micro-ray": ParseOnly(
        "`--address auto` joins a running Ray cluster, which a test machine has none of; "
        "tests/test_rl_ray.py trains on SUMO with Ray actors on a local Ray"
    ),
    "calibrate-meso --out meso.json": ParseOnly(
        "its targets are micro episodes at the full demand (20 of them, about 140 s each) and its search "
        "16 meso configurations; tests/test_meso_parameters.py runs it end to end on a small grid"
    ),
    f"network mfd {_SITE} --scales 0.5 1 1.5 2 --seeds 101 102 --out {_SITE}/mfd": ParseOnly(_SITE_CHAIN),
    f"calibrate --site {_SITE} --out {_SITE}/calibration.json": ParseOnly(_SITE_CHAIN),
    f"compare --site {_SITE} --calibration {_SITE}/calibration.json --demand-scale 2 --controllers npc pi "
    "--profile full --out results/ingolstadt21-x2": ParseOnly(_SITE_CHAIN),
    f"train --site {_SITE} --calibration {_SITE}/calibration.json --demand-scale 2 --out runs/ppo-ingolstadt21": (
        ParseOnly(_SITE_CHAIN)
    ),
    "compare --executor ray --address auto": ParseOnly(
        "`--address auto` joins a running Ray cluster, which a test machine has none of; "
        "tests/test_experiments.py runs the same runs on a local Ray"
    ),
}


def with_budget(argv: list[str], options: dict[str, tuple[str, ...]]) -> list[str]:
    """``argv`` with each option of ``options`` set to its values: replaced where ``argv`` has it
    (the option and the values up to the next option), added at the end where it has not."""
    argv = list(argv)
    for name, values in options.items():
        if name in argv:
            start = argv.index(name)
            end = start + 1
            while end < len(argv) and not argv[end].startswith("--"):
                end += 1
            argv[start:end] = [name, *values]
        else:
            argv += [name, *values]
    return argv


def _written(argv: list[str]) -> list[str]:
    """What a command names as written by it (its ``--out``; a training's policy)."""
    if "--out" not in argv:
        return []
    out = argv[argv.index("--out") + 1]
    return [f"{out}/policy.zip"] if argv[0] == "train" else [out]


def _updates(folder: Path) -> int:
    """The PPO updates a training folder's checkpoint records."""
    return int(json.loads((folder / "checkpoint.json").read_text())["updates"])


def _copy_working_folder(to: Path) -> None:
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, listed.decode().split("\0")):
        source = ROOT / name
        if source.is_file():
            (to / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, to / name)


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("perimeter-dual")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "perimeter_dual.cli"]


def test_every_long_command_has_a_budget_or_a_reason_and_every_entry_a_command():
    written = [shlex.join(argv) for argv in readme_commands()]
    assert not set(BUDGETS) & set(PARSE_ONLY)
    assert not (set(BUDGETS) | set(PARSE_ONLY)) - set(written), "an entry names no command of the docs"
    long = [c for c in written if c.split()[0] in ("train", "calibrate", "calibrate-meso", "sweep", "compare")]
    long += [c for c in written if " micro" in c or " meso" in c]
    assert not set(long) - set(BUDGETS) - set(PARSE_ONLY), "a long command runs whole"
    assert with_budget(["a", "--seeds", "1", "2", "--json"], {"--seeds": ("3",), "--x": ()}) == [
        "a", "--seeds", "3", "--json", "--x",
    ]  # fmt: skip


@pytest.mark.slow
@pytest.mark.micro
@pytest.mark.timeout(900)
def test_every_docs_command_runs(tmp_path):
    _copy_working_folder(tmp_path)
    failures, times = [], []
    for argv in readme_commands():
        written = shlex.join(argv)
        if written in PARSE_ONLY:
            for path, committed in PARSE_ONLY[written].stand_ins.items():
                (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / committed, tmp_path / path)
            continue
        run = with_budget(argv, BUDGETS[written].options) if written in BUDGETS else argv
        start = time.perf_counter()
        done = subprocess.run([*_cli(), *run], cwd=tmp_path, capture_output=True, text=True)
        times.append(f"{time.perf_counter() - start:6.1f} s  perimeter-dual {shlex.join(run)}")
        missing = [path for path in _written(run) if not (tmp_path / path).exists()]
        if run[0] == "train" and not missing and _updates(tmp_path / run[run.index("--out") + 1]) == 0:
            missing.append("a PPO update")
        if done.returncode != 0 or missing:
            failures.append(f"`perimeter-dual {shlex.join(run)}` exit {done.returncode}, missing {missing}: "
                            f"{done.stderr[-1500:]}")  # fmt: skip
    print("\n".join(times))
    assert not failures, "\n".join(failures)
