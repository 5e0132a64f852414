"""Versions of everything a result depends on, recorded in every result."""

from __future__ import annotations

import platform
from importlib import metadata

__all__ = ["versions"]

_PACKAGES = ("perimeter-dual", "eclipse-sumo", "libsumo", "casadi", "stable-baselines3", "torch", "gymnasium", "numpy")


def versions() -> dict[str, str]:
    """Installed versions of the package and its result-shaping dependencies ("absent" if not installed)."""
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out
