"""SUMO's mesoscopic model as the middle rung: its parameters, and the calibrated set shipped.

SUMO's meso model (``--mesosim``) moves vehicles between edge segments of ``edge_length_m``
with headways that depend on whether the segment left and the one entered are free or jammed
(``tau*`` [s]; a segment is jammed above ``jam_threshold``, -1: SUMO's speed-dependent rule).
With ``--meso-junction-control`` the signals and the meters act as in micro. At SUMO's own
values meso barely congests the default scenario (no control about 1,200-1,500 h against
micro's 3,800-5,600 h), so :data:`SUMO_DEFAULTS` is not the plant's default: the meso plant
runs :func:`shipped_meso_parameters`, fitted to micro by ``perimeter-dual calibrate-meso``
(:mod:`calibration.meso`) and stored with its provenance, its held-out errors and its verdicts
in ``micro/data/meso_default.json`` (its tables: ``docs/results/meso/meso_calibration.md``).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

__all__ = [
    "MESO_FILE_FORMAT",
    "MESO_FILE_VERSION",
    "OMITTED_AT_DEFAULT",
    "SHIPPED_MESO_FILE",
    "SUMO_DEFAULTS",
    "MesoParameters",
    "is_jam_threshold",
    "read_meso_file",
    "shipped_meso_parameters",
]

MESO_FILE_FORMAT = "perimeter-dual-meso"
MESO_FILE_VERSION = 2
SHIPPED_MESO_FILE = Path(__file__).parent / "data" / "meso_default.json"


def is_jam_threshold(value: Any) -> bool:
    """Whether ``value`` is a meso jam threshold: -1 (SUMO's speed rule) or an occupancy in (0, 1)."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and (value == -1 or 0 < value < 1)


@dataclass(frozen=True)
class MesoParameters:
    """The ``--meso-*`` options of one meso plant (SUMO's names; time headways in s).

    ``tauff_s`` / ``taufj_s`` / ``taujf_s`` / ``taujj_s``: headway factors free-free,
    free-jam, jam-free, jam-jam; ``jam_threshold``: occupancy above which a segment is jammed
    (-1: speed-dependent); ``edge_length_m``: segment length; ``tls_flow_penalty``: headway
    penalty at signals (0: none; signals are simulated with junction control);
    ``minor_penalty_s``: time penalty on minor links (0: none). ``lane_queue``: one queue per
    lane on every segment (``--meso-lane-queue``; SUMO's default, False, keeps one queue per
    segment and one per direction on an edge's last segment). ``recheck_s``: how long a vehicle
    that found the next segment full waits before it tries again (``--meso-recheck``; SUMO's
    default, 0, retries as soon as a vehicle leaves that segment). ``time_to_teleport_s``: meso's
    own teleport time [s] (a vehicle stuck that long jumps ahead, counted in the run's teleports;
    None: the plant's, :attr:`micro.episode.MicroOptions.time_to_teleport_s`). Each field of
    :data:`OMITTED_AT_DEFAULT` is left out of :meth:`to_dict`, and so of every key, while it is at
    its default: a file or a stored run from before the field existed ran exactly these options.
    """

    tauff_s: float = 1.13
    taufj_s: float = 1.13
    taujf_s: float = 1.73
    taujj_s: float = 1.4
    jam_threshold: float = -1.0
    edge_length_m: float = 98.0
    tls_flow_penalty: float = 0.0
    minor_penalty_s: float = 0.0
    lane_queue: bool = False
    recheck_s: float = 0.0
    time_to_teleport_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.lane_queue, bool):
            raise ValueError(f"MesoParameters.lane_queue must be true or false; got {self.lane_queue!r}")
        for f in _numeric_fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"MesoParameters.{f.name} must be a finite number; got {value!r}")
        for name in ("tauff_s", "taufj_s", "taujf_s", "taujj_s", "edge_length_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MesoParameters.{name} must be > 0; got {getattr(self, name)!r}")
        if not is_jam_threshold(self.jam_threshold):
            raise ValueError(f"MesoParameters.jam_threshold must be -1 or in (0, 1); got {self.jam_threshold!r}")
        for name in ("tls_flow_penalty", "minor_penalty_s", "recheck_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"MesoParameters.{name} must be >= 0; got {getattr(self, name)!r}")
        if self.time_to_teleport_s is not None and not self.time_to_teleport_s > 0:
            raise ValueError(f"MesoParameters.time_to_teleport_s must be > 0 s or None; got {self.time_to_teleport_s}")
        for f in _numeric_fields(self):
            object.__setattr__(self, f.name, float(getattr(self, f.name)))

    def sumo_args(self) -> list[str]:
        """The options SUMO's meso model reads (with ``--mesosim``)."""
        lane_queue = ["--meso-lane-queue", "true"] if self.lane_queue else []
        recheck = ["--meso-recheck", f"{self.recheck_s:g}"] if self.recheck_s else []
        return [
            "--meso-tauff", f"{self.tauff_s:g}",
            "--meso-taufj", f"{self.taufj_s:g}",
            "--meso-taujf", f"{self.taujf_s:g}",
            "--meso-taujj", f"{self.taujj_s:g}",
            "--meso-jam-threshold", f"{self.jam_threshold:g}",
            "--meso-edgelength", f"{self.edge_length_m:g}",
            "--meso-tls-flow-penalty", f"{self.tls_flow_penalty:g}",
            "--meso-minor-penalty", f"{self.minor_penalty_s:g}",
            *lane_queue,
            *recheck,
        ]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """The fields; those of :data:`OMITTED_AT_DEFAULT` only where they differ from it (see the class)."""
        out = asdict(self)
        for name, default in OMITTED_AT_DEFAULT.items():
            if out[name] == default:
                del out[name]
        return out

    @classmethod
    def from_dict(cls, data: Any, *, where: str = "meso parameters") -> MesoParameters:
        """Validated: unknown or missing fields and bad values raise ValueError naming the field."""
        if not isinstance(data, dict):
            raise ValueError(f"{where}: must be an object of {sorted(f.name for f in fields(cls))}; got {data!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(known)}")
        try:
            return cls(**data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None

    def fingerprint(self) -> str:
        """16 hex digits of the SHA-256 of the canonical JSON: equal parameters, equal fingerprint."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def scaled_headways(self, free: float, jam: float) -> MesoParameters:
        """The same parameters with the free-flow headways (ff, fj) times ``free`` and the jam
        headways (jf, jj) times ``jam`` (both finite and > 0)."""
        for name, factor in (("free", free), ("jam", jam)):
            if isinstance(factor, bool) or not (
                isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0
            ):
                raise ValueError(f"{name} must be a finite number > 0; got {factor!r}")
        d = asdict(self)
        d.update(tauff_s=d["tauff_s"] * free, taufj_s=d["taufj_s"] * free)
        d.update(taujf_s=d["taujf_s"] * jam, taujj_s=d["taujj_s"] * jam)
        return MesoParameters(**d)


#: The fields added after meso files and stored runs existed, with the default that leaves them out of keys.
OMITTED_AT_DEFAULT: dict[str, Any] = {"lane_queue": False, "recheck_s": 0.0, "time_to_teleport_s": None}


def _numeric_fields(params: MesoParameters) -> list[Any]:
    """The fields that must be finite numbers (the teleport time where it is set)."""
    return [
        f for f in fields(params)
        if f.name != "lane_queue" and not (f.name == "time_to_teleport_s" and params.time_to_teleport_s is None)
    ]  # fmt: skip


#: SUMO's own values (SUMO 1.28): meso at these barely congests the default scenario.
SUMO_DEFAULTS = MesoParameters()


def read_meso_file(path: str | Path) -> tuple[MesoParameters, dict[str, Any]]:
    """The parameters of a meso calibration file and its whole content; a file that is not one,
    of another format version or with a bad field raises ValueError naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable meso calibration file ({exc})") from None
    found = data.get("format") if isinstance(data, dict) else data
    if found != MESO_FILE_FORMAT:
        raise ValueError(f"{path}: format must be {MESO_FILE_FORMAT!r}; got {found!r}")
    if data.get("format_version") != MESO_FILE_VERSION:
        raise ValueError(
            f"{path}: format_version must be {MESO_FILE_VERSION}; got {data.get('format_version')!r} "
            "(recalibrate with `perimeter-dual calibrate-meso`)"
        )
    return MesoParameters.from_dict(data.get("parameters"), where=f"{path}: parameters"), data


@lru_cache(maxsize=1)
def shipped_meso_parameters() -> MesoParameters:
    """The meso plant's default parameters: those of :data:`SHIPPED_MESO_FILE` (a missing or bad
    file raises ValueError naming it)."""
    return read_meso_file(SHIPPED_MESO_FILE)[0]
