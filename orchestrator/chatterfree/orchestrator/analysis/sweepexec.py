"""The tasks of ``chatterfree sweep`` and where they run: a local process pool or a Dask cluster.

A task is a pure function, :func:`run_task` (scenario TOML text, engine) -> summary dict, so a
point gives the same row on every executor; :func:`safe_task` turns a failed run into a row.
A co-simulation task runs ``chatterfree run`` through the run harness
(:mod:`chatterfree.orchestrator.launch.harness`).
"""

from __future__ import annotations

import itertools
import multiprocessing
import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from chatterfree.runtime.exits import UsageError

ENGINES = ("inproc", "vectorized", "cosim")
COSIM_TIMEOUT_S = 120.0  # plus 0.05 s per tick: one co-simulation run's budget


def run_task(text: str, engine: str) -> dict[str, Any]:
    """Run one scenario (TOML text) with one engine; its summary dict (wall time in ``wall_s``).

    A pure function of its arguments, so every executor gives the same summary.
    """
    from chatterfree.consensus.scenario import parse_scenario

    sc = parse_scenario(text, "<sweep>")
    t0 = time.perf_counter()
    if engine == "cosim":
        summary = _run_cosim(text, sc.ticks)
    else:
        from chatterfree.consensus.summary import build_summary

        if engine == "vectorized":
            from chatterfree.consensus.vectorized import run_vectorized as run
        elif engine == "inproc":
            from chatterfree.consensus.engine import run_inproc as run
        else:
            raise ValueError(f"unknown engine {engine!r}")
        summary = build_summary(sc, run(sc), engine=engine)
    summary["wall_s"] = time.perf_counter() - t0
    return summary


def _run_cosim(text: str, ticks: int) -> dict[str, Any]:
    """``chatterfree run`` (co-simulation, no MCAP, no figures) in a temporary directory; a run
    out of time or interrupted is stopped (its launcher stops the swarm) and raises."""
    from chatterfree.orchestrator.launch.harness import run_cosim

    with tempfile.TemporaryDirectory(prefix="chatterfree-sweep-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        res = run_cosim(path, Path(tmp) / "out", "--engine", "cosim", "--no-record", "--no-figures", "--quiet",
                        timeout=COSIM_TIMEOUT_S + 0.05 * ticks)
        if res.summary is None:
            raise RuntimeError(f"chatterfree run exited {res.exit_code} without a summary: {res.last_line()}")
        summary = res.summary
        summary["exit_code"] = res.exit_code
        return summary


def safe_task(item: tuple[int, str, str]) -> tuple[int, dict[str, Any] | None, str]:
    """(run index, summary or None, error line): a task that never raises."""
    index, text, engine = item
    try:
        return index, run_task(text, engine), ""
    except Exception as exc:  # noqa: BLE001 - a failed run becomes a row, the sweep goes on
        return index, None, " ".join(f"{type(exc).__name__}: {exc}".split())[:500]


def _worker_init() -> None:
    """Pool workers leave Ctrl-C to the sweep process and turn SIGTERM into a clean exit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


# ------------------------------------------------------------------------------ executors
def run_local(items: list[tuple[int, str, str]], workers: int) -> Iterator[tuple[int, dict[str, Any] | None, str]]:
    """Results in the order runs finish, from a pool of ``workers`` processes."""
    if workers == 1:
        for item in items:
            yield safe_task(item)
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init)
    try:
        yield from pool.imap_unordered(safe_task, items, chunksize=1)
    except BaseException:  # Ctrl-C, an error, or the consumer stopped early: stop the workers now
        pool.terminate()
        pool.join()
        raise
    # every run is in: each worker takes its end marker and exits. A SIGTERM here (terminate) can
    # kill a worker while it holds the task queue's lock, and the other then waits on it forever
    pool.close()
    pool.join()


def run_dask(items: list[tuple[int, str, str]], address: str, window: int) -> Iterator[tuple[int, dict[str, Any] | None, str]]:
    """Results in the order runs finish, from the Dask cluster at ``address``."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--dask needs the dask extra: pip install 'chatterfree[dask]'") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    try:
        todo = iter(items)
        futures = [client.submit(safe_task, item, pure=False) for item in itertools.islice(todo, window)]
        queue = as_completed(futures)
        for fut in queue:
            yield fut.result()
            nxt = next(todo, None)
            if nxt is not None:
                queue.add(client.submit(safe_task, nxt, pure=False))
    finally:
        client.close()
