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

__all__ = ["ResultStore", "atomic_write_bytes", "atomic_write_json", "read_json_object", "run_key", "strict_json"]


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


class ResultStore:
    """A folder of ``runs/<key>.json`` files, each ``{"spec": ..., "record": ...}``.

    A run file that cannot be used (unreadable, not UTF-8, not JSON, not an object, another
    spec) is never skipped in silence: :meth:`get` names it on stderr and reports the run as
    missing, so it is run again and the file replaced.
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
        path = self.path_for(spec)
        if not path.exists():
            return None
        try:
            return self._record(path, expected_spec=json.loads(json.dumps(strict_json(spec), default=str)))
        except ValueError as exc:
            print(f"perimeter-dual: stored run ignored, it runs again: {exc}", file=sys.stderr)
            return None

    def put(self, spec: dict[str, Any], record: dict[str, Any]) -> Path:
        return atomic_write_json(self.path_for(spec), {"spec": spec, "record": record})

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
        doc = read_json_object(path)
        record = doc.get("record")
        if not isinstance(record, dict) or not isinstance(doc.get("spec"), dict):
            raise ValueError(f"{path}: a run file holds {{'spec': {{...}}, 'record': {{...}}}}")
        if expected_spec is not None and doc["spec"] != expected_spec:
            raise ValueError(f"{path}: holds another run's spec (a key collision or a hand edit)")
        return record
