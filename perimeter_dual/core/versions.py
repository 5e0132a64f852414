"""Versions of everything a result depends on, recorded in every result."""

from __future__ import annotations

import functools
import platform
from importlib import metadata

__all__ = ["versions"]

_PACKAGES = ("eclipse-sumo", "libsumo", "casadi", "stable-baselines3", "torch", "gymnasium", "numpy")


def versions() -> dict[str, str]:
    """Versions of the package (its code's ``__version__``, not an install's possibly stale
    metadata) and of its result-shaping dependencies ("absent" if not installed)."""
    return dict(_versions())


@functools.lru_cache(maxsize=1)
def _versions() -> tuple[tuple[str, str], ...]:
    from perimeter_dual import __version__

    out = {"python": platform.python_version(), "perimeter-dual": __version__}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return tuple(out.items())
