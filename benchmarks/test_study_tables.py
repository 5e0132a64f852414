"""The study's tables on the macro plant (and SUMO's micro plant): Table I, Table II, Table III, the fidelity table.

One comparison (:func:`compare` with the profile of ``--profile``) serves every test here. Quick
profile: macro seeds 1..10, micro seeds 1..3, plus two PPO policies (1D, 6D) trained on macro
with 1,200 episodes each for Table I, run on macro only (about 15 minutes on 2 cores, 4-5 of
them training). Full profile: micro seeds 1..10, the three state designs (1D, 2D, 6D) with
2,400 episodes each, run on macro and micro. Both plants use the shipped calibration, as the
CLI does. Claims asserted (each can fail): PI, MPC and PPO lower TTS than NPC on every macro
seed and on the mean on micro; MPC, the model-based reference, is the best controller on the macro
plant; most of PI's saving is inside the region (Table III; see its test for how our testbed
differs from the study outside); every PPO state design lowers TTS against NPC on every macro
seed (Table I). The study's Table I finding (6D better than 1D, by 7.8 % of the mean) is not
asserted but judged: ``study_table_i.json`` holds its reproduction verdict, the paired 6D - 1D
difference over the macro seeds with its 95 % interval ("lower": reproduced; "not resolved";
"higher": reversed). A PPO training differs between machines (see the README), so a verdict
may differ too; the interval says by how much it can.
"""

from __future__ import annotations

import importlib.util
import statistics

import pytest

from perimeter_dual.core import Scenario
from perimeter_dual.experiments.compare import PROFILES, STATE_DESIGNS, compare
from perimeter_dual.experiments.tables import group_state_designs, group_tts, paired_difference

MACRO_CONTROLLERS = ["npc", "fixed", "pi", "bang-bang", "mpc", "ppo"]


@pytest.fixture(scope="module")
def comparison(results_dir, profile):
    # a compare folder of the package's own: an interrupted or repeated benchmark resumes from its store
    out = results_dir / f"study-compare-{profile}"
    plants = ["macro"]
    sumo = importlib.util.find_spec("libsumo") is not None
    if sumo:
        plants.append("micro")  # meso at the default demand barely congests: no control wins there
    # Table I's PPO policies are trained (profile's budget) and run on the profile's state-design plants
    # both plants with the shipped calibration, as the CLI's compare (the macro model, PI's set-point, PPO's training)
    scenario = Scenario()
    result = compare(
        out,
        scenario=scenario,
        plants=plants,
        controllers=MACRO_CONTROLLERS,
        profile=PROFILES[profile],
        workers=2,
        calibration=None,  # the default: the shipped calibration, as the CLI's compare
    )
    return out, plants, result


def test_table_ii_on_macro(comparison, write_result):
    out, _, result = comparison
    records = result["records"]
    by = group_tts(records)
    npc, pi, mpc, ppo = (by[("macro", c)] for c in ("npc", "pi", "mpc", "ppo"))
    means = {c: statistics.mean(by[("macro", c)].values()) for c in MACRO_CONTROLLERS}
    write_result(
        "study_tables_macro",
        {
            "mean_tts_h": means,
            "per_seed_tts_h": {c: by[("macro", c)] for c in MACRO_CONTROLLERS},
            "improvement_vs_npc": {c: 1 - means[c] / means["npc"] for c in MACRO_CONTROLLERS},
            "tables": result["files"],
        },
    )
    assert all(pi[s] < npc[s] for s in npc), "PI must lower TTS against NPC on every seed"
    assert all(mpc[s] < npc[s] for s in npc)
    assert all(ppo[s] < npc[s] for s in npc), "PPO must lower TTS against NPC on every seed (the study)"
    assert min(means, key=means.get) == "mpc", f"MPC (perfect model) must be the reference on macro: {means}"
    assert (out / "tables" / "tts_macro.md").read_text().count("|") > 20


def test_table_i_state_designs_on_macro(comparison, profile, write_result):
    """The study's Table I: both designs beat NPC on every seed (asserted); whether 6D beats 1D is a verdict."""
    out, _, result = comparison
    records = result["records"]
    by = group_state_designs(records)
    npc = group_tts(records)
    numbers = {}
    for plant in sorted({p for p, _ in by}):
        designs = [d for d in STATE_DESIGNS if (plant, d) in by]
        if len(designs) < 2:
            continue  # only the Table II PPO (6D) ran on this plant: no Table I
        means = {d: statistics.mean(by[(plant, d)].values()) for d in designs}
        npc_mean = statistics.mean(npc[(plant, "npc")].values())
        numbers[plant] = {
            "mean_tts_h": means,
            "std_tts_h": {d: statistics.stdev(by[(plant, d)].values()) for d in designs},
            "per_seed_tts_h": {d: by[(plant, d)] for d in designs},
            "improvement_vs_npc": {d: 1 - means[d] / npc_mean for d in designs},
            "table": (out / "tables" / f"state_designs_{plant}.md").read_text(),
        }
    macro = numbers["macro"]["per_seed_tts_h"]
    seeds = set(PROFILES[profile].macro_seeds)
    assert set(macro["1d"]) == set(macro["6d"]) == seeds, "every macro seed must have run with both designs"
    npc_macro = npc[("macro", "npc")]
    for design, tts in macro.items():
        assert all(tts[s] < npc_macro[s] for s in seeds), f"PPO {design} must lower TTS against NPC on every seed"
    six_vs_one = paired_difference(macro["6d"], macro["1d"])
    assert six_vs_one is not None
    verdict = {
        "finding": "the 6D state (with future demand) gives a lower mean TTS than the 1D state (study: -7.8 %)",
        "paired_6d_minus_1d": six_vs_one.to_dict(),
        "reproduced": six_vs_one.verdict == "lower",
    }
    write_result(
        "study_table_i",
        {
            "ppo_episodes": PROFILES[profile].ppo_episodes,
            "policies": result["policies"],
            "plants": numbers,
            "verdict_macro": verdict,
        },
    )


def test_table_iii_inside_outside(comparison, write_result):
    """Table III: where the saving of gating is. The study: all of it inside (-9,318 h), paid
    partly outside (+2,088 h). On our SUMO testbed (and the macro plant calibrated to it) a
    congested region also blocks the insertion of new trips, so without control more waits
    outside too: PI saves time inside *and* outside. Asserted on both plants: gating saves time
    inside, and most of the saving is inside."""
    _, plants, result = comparison
    inside = group_tts(result["records"], "tts_inside_h")
    outside = group_tts(result["records"], "tts_outside_h")
    numbers = {}
    for plant in plants:
        means = {
            c: {
                "inside_h": statistics.mean(inside[(plant, c)].values()),
                "outside_h": statistics.mean(outside[(plant, c)].values()),
            }
            for c in MACRO_CONTROLLERS
            if (plant, c) in inside
        }
        numbers[plant] = means
    write_result("study_table_iii", {"mean_tts_h": numbers})
    for plant, means in numbers.items():
        npc, pi = means["npc"], means["pi"]
        saved_inside = npc["inside_h"] - pi["inside_h"]
        saved_outside = npc["outside_h"] - pi["outside_h"]
        assert saved_inside > 0, f"{plant}: PI must lower the time inside the region: {means}"
        assert saved_inside > abs(saved_outside), f"{plant}: most of PI's saving must be inside: {means}"


def test_fidelity_table_on_sumo(comparison, write_result):
    out, plants, result = comparison
    if len(plants) == 1:
        pytest.fail("the SUMO wheels are part of the project's install; libsumo must import")
    by = group_tts(result["records"])
    numbers = {p: {c: statistics.mean(by[(p, c)].values()) for c in MACRO_CONTROLLERS if (p, c) in by} for p in plants}
    write_result(
        "study_tables_fidelity", {"mean_tts_h": numbers, "table": (out / "tables" / "fidelity.md").read_text()}
    )
    for p in plants[1:]:
        for c in ("pi", "mpc", "ppo"):
            assert numbers[p][c] < numbers[p]["npc"], f"{c} must lower TTS against NPC on the {p} plant: {numbers[p]}"
