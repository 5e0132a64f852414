"""Policy visualisation as in the study (Li et al., ITSC 2023, Fig. 6) and a check of the 1D shape.

- 1D: metering rate vs inner density D_p.
- 2D: rate vs D_p, one curve per feeder density D_f, coloured by D_f.
- 6D: rate vs D_p with D_f fixed, one curve per future-demand level of the demand profile,
  coloured by the total future demand n12 + n22 (+ n21 + n11).

Figures use matplotlib's Agg backend and are written to a file whose path is returned.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from perimeter_dual.core.demand import DemandProfile
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation
from perimeter_dual.rl.controller import PPOController
from perimeter_dual.rl.spaces import STATE_DESIGNS, state_vector

__all__ = ["PolicyShape", "check_1d_shape", "plot_learning_curves", "plot_policy", "policy_rates_veh_h"]


def _observations(
    inner_density_veh_km: np.ndarray, feeder_density_veh_km: np.ndarray, future_demand_veh: np.ndarray
) -> Observation:
    """A batch of observations that carries only what the state designs read."""
    n = inner_density_veh_km.shape[0]
    zeros = np.zeros(n)
    return Observation(
        time_s=0.0,
        accumulation_veh=zeros,
        inner_density_veh_km=inner_density_veh_km,
        feeder_density_veh_km=feeder_density_veh_km,
        feeder_queue_veh=np.zeros((n, 1)),
        trips_completed_veh=zeros,
        production_veh_km_h=zeros,
        future_demand_veh=future_demand_veh,
        trips_generated_veh=zeros,
        trips_finished_veh=zeros,
        done=np.zeros(n, dtype=bool),
    )


def policy_rates_veh_h(
    controller: PPOController,
    inner_density_veh_km: np.ndarray,
    *,
    feeder_density_veh_km: float = 0.0,
    future_demand_veh: np.ndarray | None = None,
) -> np.ndarray:
    """The policy's metering rate [veh/h per meter] at each D_p [veh/km], the other state variables fixed.

    ``future_demand_veh``: n_ij in OD_CLASSES order [veh per cycle] (default: none coming).
    """
    d = np.asarray(inner_density_veh_km, dtype=float)
    demand = np.zeros(4) if future_demand_veh is None else np.asarray(future_demand_veh, dtype=float)
    obs = _observations(d, np.full(d.shape, float(feeder_density_veh_km)), np.broadcast_to(demand, (d.size, 4)))
    return np.asarray(controller.rate_for_states(state_vector(obs, controller.state_design, controller.scales)))


@dataclass(frozen=True)
class PolicyShape:
    """How a 1D policy curve compares with the study's shape.

    ``rate_at_low_veh_h`` / ``rate_at_high_veh_h``: rate at the lowest / highest density of the
    grid. ``max_increase_veh_h``: the largest rise of the rate above its lowest value at any lower
    density (0 for a non-increasing curve; a slow climb over many grid points counts in full).
    ``threshold_low_veh_km``: the last density still at the maximum
    rate; ``threshold_high_veh_km``: the first density at the minimum rate (NaN if none).
    """

    rate_at_low_veh_h: float
    rate_at_high_veh_h: float
    max_increase_veh_h: float
    threshold_low_veh_km: float
    threshold_high_veh_km: float
    is_study_shape: bool


def check_1d_shape(
    inner_density_veh_km: np.ndarray,
    rate_veh_h: np.ndarray,
    *,
    min_rate_veh_h: float,
    max_rate_veh_h: float,
    tolerance_veh_h: float = 5.0,
) -> PolicyShape:
    """The study's 1D shape: the maximum rate at low density, the minimum at high density,
    non-increasing in between; every comparison within ``tolerance_veh_h``."""
    d = np.asarray(inner_density_veh_km, dtype=float)
    r = np.asarray(rate_veh_h, dtype=float)
    if d.ndim != 1 or d.shape != r.shape or d.size < 2 or np.any(np.diff(d) <= 0):
        raise ValueError("need increasing densities and one rate per density (at least two points)")
    # The largest rise anywhere: a rate above the lowest rate at any lower density.
    increase = float(max(np.max(r - np.minimum.accumulate(r)), 0.0))
    below_max = np.nonzero(r < max_rate_veh_h - tolerance_veh_h)[0]
    last_at_max = (below_max[0] if below_max.size else r.size) - 1
    at_min = np.nonzero(r <= min_rate_veh_h + tolerance_veh_h)[0]
    is_shape = bool(
        r[0] >= max_rate_veh_h - tolerance_veh_h
        and r[-1] <= min_rate_veh_h + tolerance_veh_h
        and increase <= tolerance_veh_h
    )
    return PolicyShape(
        rate_at_low_veh_h=float(r[0]),
        rate_at_high_veh_h=float(r[-1]),
        max_increase_veh_h=increase,
        threshold_low_veh_km=float(d[last_at_max]) if last_at_max >= 0 else float("nan"),
        threshold_high_veh_km=float(d[at_min[0]]) if at_min.size else float("nan"),
        is_study_shape=is_shape,
    )


def plot_policy(
    controller: PPOController,
    out_path: str | Path,
    *,
    scenario: Scenario,
    max_inner_density_veh_km: float = 150.0,
    feeder_density_levels_veh_km: tuple[float, ...] = (0.0, 50.0, 100.0, 200.0, 400.0, 800.0),
    feeder_density_veh_km: float = 100.0,
    n_points: int = 301,
) -> Path:
    """Draw the policy of ``controller`` for its state design and write it to ``out_path`` (PNG/PDF/SVG).

    ``scenario``: gives the demand profile (6D levels) and the rate bounds drawn as guides.
    ``max_inner_density_veh_km``: right end of the D_p axis. ``feeder_density_levels_veh_km``:
    the D_f of each 2D curve. ``feeder_density_veh_km``: the fixed D_f of the 6D curves (the
    study uses the mean over a run). Returns the path written. A registered state design other
    than the study's is refused (its axes are its own).
    """
    if controller.state_design not in STATE_DESIGNS:
        raise ValueError(
            f"plot_policy draws the study's state designs ({', '.join(STATE_DESIGNS)}); got {controller.state_design!r}"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    d = np.linspace(0.0, max_inner_density_veh_km, n_points)
    fig, ax = plt.subplots(figsize=(6.0, 4.0), constrained_layout=True)
    design = controller.state_design
    if design == "1d":
        ax.plot(d, policy_rates_veh_h(controller, d), color="C0", label="PPO (1D)")
        ax.legend(loc="upper right")
    elif design == "2d":
        norm = colors.Normalize(min(feeder_density_levels_veh_km), max(feeder_density_levels_veh_km))
        cmap = plt.get_cmap("viridis")
        for level in feeder_density_levels_veh_km:
            ax.plot(d, policy_rates_veh_h(controller, d, feeder_density_veh_km=level), color=cmap(norm(level)))
        fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="feeder density $D_f$ [veh/km]")
    else:
        profile = DemandProfile(scenario)
        starts = profile.interval_edges_s[:-1]
        levels = np.unique(np.round(profile.future_demand(starts), 6), axis=0)
        totals = levels.sum(axis=1)
        norm = colors.Normalize(float(totals.min()), float(totals.max()))
        cmap = plt.get_cmap("plasma")
        for level, total in zip(levels, totals):
            rates = policy_rates_veh_h(
                controller, d, feeder_density_veh_km=feeder_density_veh_km, future_demand_veh=level
            )
            ax.plot(d, rates, color=cmap(norm(total)))
        fig.colorbar(
            cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="future demand $\\sum n_{ij}$ [veh per cycle]"
        )
        ax.set_title(f"6D policy at $D_f$ = {feeder_density_veh_km:g} veh/km", fontsize=10)
    for bound in (scenario.min_rate_veh_h, scenario.max_rate_veh_h):
        ax.axhline(bound, color="0.6", linewidth=0.8, linestyle="--")
    ax.set_xlabel("inner density $D_p$ [veh/km]")
    ax.set_ylabel("metering rate [veh/h per meter]")
    ax.set_xlim(0.0, max_inner_density_veh_km)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_learning_curves(
    panels: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]],
    out_path: str | Path,
    *,
    references_h: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Training curves: one panel per plant, one line per run, each run's evaluations as
    :func:`~perimeter_dual.rl.train` writes them (``evaluations.json``: ``episodes`` trained and
    ``mean_tts_h`` on its evaluation seeds) against the training episodes of that run.

    ``panels``: {panel title: {run name: evaluations}}; ``references_h``: {panel title:
    {label: mean TTS [h]}} drawn as horizontal lines (e.g. PI on the same seeds). Returns the path.
    """
    from perimeter_dual.core.plotting import pyplot, save_figure

    if not panels or not all(panels.values()):
        raise ValueError("plot_learning_curves needs at least one panel, each with at least one run")
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.8), squeeze=False)
    for ax, (title, runs) in zip(axes[0], panels.items()):
        for name, evaluations in runs.items():
            episodes = [e["episodes"] for e in evaluations]
            ax.plot(episodes, [e["mean_tts_h"] for e in evaluations], marker=".", label=name)
        for k, (label, value) in enumerate((references_h or {}).get(title, {}).items()):
            ax.axhline(value, color=f"C{7 + k}", linestyle="--", linewidth=1.0, label=label)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training episodes")
        ax.set_ylabel("mean TTS on the evaluation seeds [h]")
        ax.legend(fontsize=8)
    return save_figure(fig, out_path)
