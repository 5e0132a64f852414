"""The results store: one JSON file per run, keyed by the run's full configuration.

Writes are atomic (temporary file, then rename), so an interrupted sweep leaves either a whole
result or none, and a rerun only runs what is missing.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

__all__ = [
    "ResultStore",
    "atomic_write_bytes",
    "atomic_write_json",
    "read_json_object",
    "record_sha256",
    "run_key",
    "strict_json",
]


def run_key(spec: dict[str, Any]) -> str:
    """A stable key of a run's configuration (hex, 20 chars)."""
    canonical = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:20]


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder, fsync and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are meant to be read by others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_json(path: str | Path, doc: Any) -> Path:
    """Write ``doc`` as indented, key-sorted, strict JSON (NaN and infinity become null), atomically."""
    return atomic_write_bytes(
        path, (json.dumps(strict_json(doc), indent=1, sort_keys=True, allow_nan=False) + "\n").encode()
    )


def strict_json(doc: Any) -> Any:
    """``doc`` with every non-finite float replaced by None, so that strict JSON parsers read it."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {k: strict_json(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [strict_json(v) for v in doc]
    return doc


def read_json_object(path: Path) -> dict[str, Any]:
    """A JSON object from ``path``; raises ValueError naming the file and what is wrong with it."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text (corrupted?)") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (empty, half-written or corrupted): {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: must hold a JSON object; holds {type(doc).__name__}")
    return doc


def record_sha256(record: dict[str, Any]) -> str:
    """The SHA-256 of a record's canonical strict JSON: what a run file holds of its record, so
    that a record edited by hand no longer matches."""
    canonical = json.dumps(strict_json(record), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()


def scenario_in_key(scenario: dict[str, Any]) -> dict[str, Any]:
    """A scenario's dict as a run is keyed by it: an imported site by its fingerprint, not the
    folder it lies in (a site folder moved or copied keeps its runs)."""
    site = scenario.get("site")
    if not isinstance(site, dict) or "directory" not in site:
        return scenario
    return {**scenario, "site": {k: v for k, v in site.items() if k != "directory"}}


#: The record fields that repeat the spec's (a run file whose record says another seed, another
#: controller or another scenario than its spec is another run's record, or edited by hand).
_SPEC_FIELDS = ("plant", "controller", "seed", "scenario")


class ResultStore:
    """A folder of ``runs/<key>.json`` files, each ``{"spec": ..., "record": ..., "record_sha256": ...}``.

    A run file that cannot be used (unreadable, not UTF-8, not JSON, not an object, a folder,
    another spec, or a record that does not match what the file claims: its key, its spec's
    plant, controller, seed and scenario, the SHA-256 of the record as written) is never skipped
    in silence: :meth:`get` names it on stderr and reports the run as missing, so it is run
    again and the file replaced. A run file without ``record_sha256`` is one of them (every
    committed store carries it). A store whose ``runs`` is a file, or a run file that is a folder, is
    refused with a ValueError naming it (the store never deletes what it did not write).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    def path_for(self, spec: dict[str, Any]) -> Path:
        return self.runs_dir / f"{run_key(spec)}.json"

    def get(self, spec: dict[str, Any]) -> dict[str, Any] | None:
        """The stored record of a run, or None if it has not run (or its file is unusable: said on stderr)."""
        self._check_runs_dir()
        path = self.path_for(spec)
        if path.is_dir():  # refused before the run, not after it: the store never deletes a folder
            raise ValueError(f"{path}: a folder where the run file belongs; move it away and rerun (nothing is lost)")
        if not path.exists():
            return None
        try:
            return self._record(path, expected_spec=json.loads(json.dumps(strict_json(spec), default=str)))
        except ValueError as exc:
            print(f"perimeter-dual: stored run ignored, it runs again: {exc}", file=sys.stderr)
            return None

    def put(self, spec: dict[str, Any], record: dict[str, Any]) -> Path:
        """Store a run's record under its spec's key (atomically), with the record's SHA-256."""
        self._check_runs_dir()
        path = self.path_for(spec)
        if path.is_dir():
            raise ValueError(f"{path}: a folder where the run file belongs; move it away and rerun (nothing is lost)")
        return atomic_write_json(path, {"spec": spec, "record": record, "record_sha256": record_sha256(record)})

    def _check_runs_dir(self) -> None:
        for folder in (self.root, self.runs_dir):
            if folder.exists() and not folder.is_dir():
                raise ValueError(f"{folder}: a file where the results store's folder belongs; move it away")

    def keys(self) -> list[str]:
        """The keys of every run file in the store (usable or not)."""
        return sorted(p.stem for p in self.runs_dir.glob("*.json"))

    def records(self) -> list[dict[str, Any]]:
        """Every usable record in the store, in key order; an unusable run file is named on stderr."""
        out = []
        for path in sorted(self.runs_dir.glob("*.json")):
            try:
                out.append(self._record(path))
            except ValueError as exc:
                print(f"perimeter-dual: stored run ignored: {exc}", file=sys.stderr)
        return out

    def stored_spec(self, key: str) -> dict[str, Any] | None:
        """The spec a run file holds (None if it is missing or unusable)."""
        try:
            spec = read_json_object(self.runs_dir / f"{key}.json").get("spec")
        except ValueError:
            return None
        return spec if isinstance(spec, dict) else None

    @staticmethod
    def _record(path: Path, expected_spec: dict[str, Any] | None = None) -> dict[str, Any]:
        if path.is_dir():
            raise ValueError(f"{path}: a folder, not a run file")
        doc = read_json_object(path)
        record, spec = doc.get("record"), doc.get("spec")
        if not isinstance(record, dict) or not isinstance(spec, dict):
            raise ValueError(f"{path}: a run file holds {{'spec': {{...}}, 'record': {{...}}}}")
        if expected_spec is not None and spec != expected_spec:
            raise ValueError(f"{path}: holds another run's spec (a key collision or a hand edit)")
        if run_key(spec) != path.stem:
            raise ValueError(f"{path}: its spec has key {run_key(spec)}, not the file's (renamed or edited by hand)")
        _check_matches_spec(path, record, spec)
        if "record_sha256" not in doc:
            raise ValueError(f"{path}: the record has no record_sha256, so it cannot be trusted (written by hand?)")
        if doc["record_sha256"] != record_sha256(record):
            raise ValueError(f"{path}: its record is not the one written (record_sha256 differs: edited by hand?)")
        return record


def _check_matches_spec(path: Path, record: dict[str, Any], spec: dict[str, Any]) -> None:
    """A record says what its spec says (plant, controller, seed, scenario) and carries the file's key."""
    key = record.get("key")
    if isinstance(key, str) and key != path.stem:
        raise ValueError(f"{path}: record.key is {key!r}, not the file's key (another run's record?)")
    for name in _SPEC_FIELDS:
        if name not in record or name not in spec:
            continue
        said = scenario_in_key(record[name]) if name == "scenario" and isinstance(record[name], dict) else record[name]
        if said != spec[name]:
            raise ValueError(
                f"{path}: record.{name} is {record[name]!r} but its spec says {spec[name]!r} (edited by hand?)"
            )
