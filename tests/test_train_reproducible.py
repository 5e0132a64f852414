"""Training reproduces across process set-ups (issue 36, item 1): the same config and seed give
the same policy whatever torch's thread count and the BLAS threads of the process that runs it
(1 or 2 here, each in a fresh subprocess): the trainers pin torch to their own thread count and
seed every generator. Checked to the last digit for the single-region trainer (its evaluations
and the policy's parameters) and for the multi-region PPO (its evaluation)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_SINGLE = """
import json, sys, torch
from pathlib import Path
torch.set_num_threads(int(sys.argv[2]))
from tests.test_rl_training import _train  # TINY: a small macro scenario
from perimeter_dual.rl.training import actor_parameters
from stable_baselines3 import PPO
result = _train(Path(sys.argv[1]), 8, state="2d", tensorboard=False, eval_seeds=(1, 2), eval_every_updates=1)
evaluations = json.loads((result.out_dir / "evaluations.json").read_text())
policy = PPO.load(result.policy_path, device="cpu").policy
weights = [float(v) for p in policy.parameters() for v in p.detach().reshape(-1)]
evaluations = [{k: v for k, v in e.items() if not k.startswith("wall")} for e in evaluations]  # all but the clock
print(json.dumps({"evaluations": evaluations, "weights": weights, "threads": torch.get_num_threads()}))
"""

_REGIONS = """
import json, sys, torch
from pathlib import Path
torch.set_num_threads(int(sys.argv[2]))
from tests.test_regions_ppo import TINY, _calibration, _tts
from perimeter_dual.rl.regions_ppo import train_regions_ppo
policy = train_regions_ppo(_calibration(), Path(sys.argv[1]), TINY)
print(json.dumps({"tts_h": _tts(policy, seeds=(1, 2, 3)), "threads": torch.get_num_threads()}))
"""


def _run(script: str, out: Path, threads: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", script, str(out), str(threads)], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # two small trainings in fresh processes, about 1 minute
def test_single_region_training_is_the_same_on_one_or_two_threads(tmp_path: Path) -> None:
    one, two = (_run(_SINGLE, tmp_path / f"t{n}", n) for n in (1, 2))
    assert one["threads"] == two["threads"] == 1  # the trainer pinned torch, whatever the process had
    assert one["evaluations"] == two["evaluations"] and one["evaluations"]
    assert one["weights"] == two["weights"]


@pytest.mark.slow
def test_multi_region_training_is_the_same_on_one_or_two_threads(tmp_path: Path) -> None:
    one, two = (_run(_REGIONS, tmp_path / f"r{n}", n) for n in (1, 2))
    assert one["threads"] == two["threads"] == 1
    assert one["tts_h"] == two["tts_h"]
