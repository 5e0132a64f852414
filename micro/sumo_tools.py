"""Where the SUMO binaries of the pinned ``eclipse-sumo`` wheel live, and the cache directory.

Nothing here runs at import: the wheel is located when a binary is first asked for, and a
missing wheel or binary raises :class:`SumoNotFoundError` naming what is missing.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

__all__ = ["SumoNotFoundError", "cache_root", "run_tool", "sumo_binary", "sumo_version"]

#: Environment variable that moves the network/route cache (default ``~/.cache/perimeter-dual``).
CACHE_ENV = "PERIMETER_DUAL_CACHE"


class SumoNotFoundError(RuntimeError):
    """A SUMO binary or the ``eclipse-sumo`` wheel that provides it is missing."""


def _sumo_home() -> Path:
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SumoNotFoundError(
            "the eclipse-sumo wheel is not installed; install perimeter-dual[sumo] "
            "(eclipse-sumo==1.28.0, libsumo==1.28.0, sumolib==1.28.0)"
        ) from exc
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """The path of a SUMO binary (``sumo``, ``netconvert``, ...) from the eclipse-sumo wheel."""
    path = _sumo_home() / "bin" / name
    if not path.is_file() or not os.access(path, os.X_OK):
        raise SumoNotFoundError(f"SUMO binary {name!r} not found (looked for {path}); reinstall eclipse-sumo==1.28.0")
    return path


def sumo_version() -> str:
    """The version string of the libsumo module (e.g. '1.28.0')."""
    import libsumo

    return str(libsumo.__version__) if hasattr(libsumo, "__version__") else "unknown"


def cache_root() -> Path:
    """The user cache directory for generated networks (``$PERIMETER_DUAL_CACHE`` or ~/.cache)."""
    env = os.environ.get(CACHE_ENV)
    root = Path(env) if env else Path.home() / ".cache" / "perimeter-dual"
    return root / "micro"


def run_tool(name: str, args: list[str], cwd: Path | None = None) -> None:
    """Run a SUMO command-line tool; a failure raises RuntimeError with the tool's own message."""
    binary = sumo_binary(name)
    proc = subprocess.run([str(binary), *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed (exit {proc.returncode}): {proc.stderr.strip() or proc.stdout.strip()}")
