"""Episodes as Ray tasks: the same jobs as the local executor, on a Ray cluster.

Each task runs one episode and returns its record; a task that raises or whose worker dies
comes back as an error message (no retries: a failed SUMO episode is reported, not rerun).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["run_on_ray"]


def run_on_ray(
    fn: Callable[[dict[str, Any]], Any],
    jobs: Sequence[dict[str, Any]],
    *,
    address: str | None,
    workers: int,
) -> Iterator[tuple[int, tuple[str, Any]]]:
    """Yield (index, ("ok", result) | ("error", message)) as the tasks finish."""
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install -c constraints.txt '.[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(max_retries=0, num_cpus=1)(fn)
        refs = {remote.remote(job): i for i, job in enumerate(jobs)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            ref = ready[0]
            try:
                yield refs[ref], ("ok", ray.get(ref))
            except Exception as exc:  # RayTaskError, WorkerCrashedError...
                yield refs[ref], ("error", f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    finally:
        if started_here:
            ray.shutdown()
