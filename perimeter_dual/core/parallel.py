"""Run jobs each in a fresh worker process (spawned), at most N at once.

libsumo runs one simulation per process and parallel SUMO runs crash now and then
(sumo#12893), so an episode gets a process of its own. A worker that raises, dies or runs
past its time limit is reported as an error with its message; it never hangs the caller.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["run_in_processes"]


def _worker(fn: Callable[[dict[str, Any]], Any], job: dict[str, Any], conn: Any) -> None:
    try:
        conn.send(("ok", fn(job)))
    except BaseException as exc:  # report everything, including SUMO's own errors
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}"))
    finally:
        conn.close()


def run_in_processes(
    fn: Callable[[dict[str, Any]], Any],
    jobs: Sequence[dict[str, Any]],
    *,
    workers: int,
    timeout_s: float | None = None,
    on_done: Callable[[int, str, Any], None] | None = None,
) -> list[tuple[str, Any]]:
    """Run ``fn(job)`` for each job in its own process; returns ("ok", result) or ("error", message).

    ``fn`` must be a module-level function (it is pickled by reference). ``on_done(index,
    status, payload)`` is called as each job ends, in completion order.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    ctx = mp.get_context("spawn")
    results: list[tuple[str, Any] | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))
    running: dict[int, tuple[Any, Any, float]] = {}
    while pending or running:
        while pending and len(running) < workers:
            i = pending.pop(0)
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_worker, args=(fn, jobs[i], child), daemon=True)
            proc.start()
            child.close()
            running[i] = (proc, parent, time.monotonic())
        for i, (proc, conn, started) in list(running.items()):
            if conn.poll():
                try:
                    outcome = conn.recv()
                except EOFError:
                    outcome = ("error", f"worker process died with exit code {proc.exitcode} before sending a result")
                proc.join(timeout=30)
            elif not proc.is_alive():
                proc.join()
                outcome = ("error", f"worker process died with exit code {proc.exitcode}")
            elif timeout_s is not None and time.monotonic() - started > timeout_s:
                proc.kill()
                proc.join()
                outcome = ("error", f"job exceeded the time limit of {timeout_s} s")
            else:
                continue
            conn.close()
            del running[i]
            results[i] = outcome
            if on_done is not None:
                on_done(i, *outcome)
        time.sleep(0.02)
    return [r for r in results if r is not None]
