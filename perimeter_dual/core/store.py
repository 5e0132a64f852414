"""The results store: one JSON file per run, keyed by the run's full configuration.

Writes are atomic (temporary file, then rename), so an interrupted sweep leaves either a whole
result or none, and a rerun only runs what is missing.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["ResultStore", "atomic_write_bytes", "atomic_write_json", "run_key"]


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
    """Write ``doc`` as indented, key-sorted JSON, atomically."""
    return atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=True, allow_nan=True) + "\n").encode())


class ResultStore:
    """A folder of ``runs/<key>.json`` files, each ``{"spec": ..., "record": ...}``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    def path_for(self, spec: dict[str, Any]) -> Path:
        return self.runs_dir / f"{run_key(spec)}.json"

    def get(self, spec: dict[str, Any]) -> dict[str, Any] | None:
        """The stored record of a run, or None if it has not run (or its file is unreadable)."""
        path = self.path_for(spec)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if doc.get("spec") != json.loads(json.dumps(spec, default=str)):
            return None
        return doc.get("record")

    def put(self, spec: dict[str, Any], record: dict[str, Any]) -> Path:
        return atomic_write_json(self.path_for(spec), {"spec": spec, "record": record})

    def records(self) -> list[dict[str, Any]]:
        out = []
        for path in sorted(self.runs_dir.glob("*.json")):
            try:
                out.append(json.loads(path.read_text())["record"])
            except (OSError, json.JSONDecodeError, KeyError):
                continue
        return out
