"""Running a sweep's builds on Dask distributed, with every finished run cached on disk.

* ``scheduler=None``: a ``distributed.LocalCluster`` on this machine, one
  worker process per build at a time (``threads_per_worker=1``; each build
  is a further process of its own, :mod:`.runs`).
* ``scheduler="tcp://HOST:8786"``: a cluster started with ``dask scheduler``
  on one machine and ``dask worker tcp://HOST:8786 --nthreads 1`` on each of
  the others (every worker machine needs this project set up, the same
  version: ``bash scripts/setup.sh``).  The sweep's inputs go to the
  workers as one scattered :class:`~.plan.Bundle` and each run's result comes
  back as a small dict through Dask itself, so no filesystem is shared.

Cache and resume: each result is written to ``CACHE/<key>.json`` (atomically)
as soon as it arrives, before the next is awaited.  A rerun, or a run after
a crash or Ctrl-C, loads what is there and submits only the missing keys;
Dask's task key is the run key, so one run is never computed twice at once.
A worker that dies mid-run (killed, out of memory) is replaced by its nanny
and the scheduler gives its run to a live worker (``distributed``'s
``allowed-failures``); a run that fails with an error is retried
``RETRIES`` times, then reported with the others' results kept.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..atomic import remove_stale_temporaries, write_json_atomic
from ..errors import QuakeError, UsageError
from .plan import Bundle, RunSpec, SweepOptions
from .runs import RESULT_FORMAT, RESULT_VERSION, run_one

#: retries of a run that raised (a killed worker's run is retried by the scheduler in any case)
RETRIES = 2
#: how long to try reaching a --scheduler before saying it cannot be reached, s
SCHEDULER_TIMEOUT_S = 20.0


def load_cached(cache_dir: Path, spec: RunSpec) -> dict | None:
    """The cached result of ``spec`` or None (missing, unreadable or another format: recomputed)."""
    path = Path(cache_dir) / f"{spec.key}.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = data.get("format") == RESULT_FORMAT and data.get("version") == RESULT_VERSION and data.get("key") == spec.key
    return data if ok else None


def default_workers() -> int:
    """One worker per core this process may use (each runs one build at a time)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:   # not Linux
        return max(1, os.cpu_count() or 1)


class _Progress:
    def __init__(self, total: int, cached: int, say):
        self.total, self.done, self.say, self.t0 = total, cached, say, time.perf_counter()

    def one(self, spec: RunSpec, result: dict) -> None:
        self.done += 1
        c = result.get("counts") or {}
        self.say(f"hazard: run {self.done}/{self.total} {spec.record} at {spec.intensity:g} (repeat {spec.repeat}, "
                 f"azimuth {spec.azimuth_deg:g}°): {c.get('slid', 0)} slid, {c.get('toppled', 0)} toppled, "
                 f"{c.get('fell', 0)} fell; {result.get('wall_s', 0):.1f} s")


def _store(cache_dir: Path, spec: RunSpec, result: dict, results: dict) -> None:
    write_json_atomic(cache_dir / f"{spec.key}.json", result)
    results[spec.key] = result


def run_sweep(runs: list[RunSpec], bundle: Bundle, options: SweepOptions, cache_dir, *, scheduler: str | None = None,
              workers: int | None = None, serial: bool = False, client=None, progress=print) -> dict:
    """Results of every run, by key, from the cache or computed (module docstring).

    Args:
        runs: from :func:`.plan.plan_runs`.
        cache_dir: folder of the cached results (created).
        scheduler: address of a running Dask scheduler; None: a LocalCluster.
        workers: LocalCluster workers (default: the cores; at most the runs to do).
        serial: no Dask, the runs one after another in this process's children
            (the reference a distributed run must equal).
        client: a ``distributed.Client`` to use (kept open) instead of making one.
        progress: one message per finished run (None: silent).

    Returns {"results": {key: result}, "computed": n, "cached": n, "failed": [messages], "workers": n,
    "wall_s": s, "engine": "serial" | "local" | address}.
    """
    say = progress or (lambda m: None)
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(cache_dir)
    results, todo = {}, []
    for spec in runs:
        cached = load_cached(cache_dir, spec)
        if cached is not None:
            results[spec.key] = cached
        else:
            todo.append(spec)
    n_cached = len(results)
    if n_cached:
        say(f"hazard: {n_cached}/{len(runs)} runs cached in {cache_dir}, {len(todo)} to run")
    prog = _Progress(len(runs), n_cached, say)
    t0 = time.perf_counter()
    failed: list[str] = []
    info = {"engine": "serial", "workers": 1}
    if todo and serial:
        for spec in todo:
            try:
                res = _retrying(spec, bundle, options)
            except QuakeError as exc:
                failed.append(str(exc))
                continue
            _store(cache_dir, spec, res, results)
            prog.one(spec, res)
    elif todo:
        info = _run_on_dask(todo, bundle, options, cache_dir, results, failed, prog, scheduler=scheduler,
                            workers=workers, client=client)
    return {"results": results, "computed": len(results) - n_cached, "cached": n_cached, "failed": failed,
            "wall_s": time.perf_counter() - t0, **info}


def _retrying(spec, bundle, options):
    for attempt in range(RETRIES + 1):
        try:
            return run_one(spec, bundle, options)
        except QuakeError:
            if attempt == RETRIES:
                raise


def _run_on_dask(todo, bundle, options, cache_dir, results, failed, prog, *, scheduler, workers, client=None) -> dict:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:        # pragma: no cover - the lock file installs it
        raise QuakeError(f"Dask distributed is not installed ({exc}); run bash scripts/setup.sh") from None
    cluster, own_client = None, client is None
    if client is not None:
        engine = "client"
    elif scheduler:
        if not str(scheduler).startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
            raise UsageError(f"--scheduler must be an address like tcp://HOST:8786, got {scheduler!r}")
        try:
            client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
        except (OSError, TimeoutError) as exc:
            raise QuakeError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        engine = scheduler
    else:
        n = max(1, min(workers or default_workers(), len(todo)))
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40)
        client = Client(cluster)
        engine = "local"
    try:
        n_workers = len(client.scheduler_info().get("workers", {}))
        if n_workers == 0 and scheduler:
            client.wait_for_workers(1, timeout=60)
            n_workers = len(client.scheduler_info().get("workers", {}))
        prog.say(f"hazard: {len(todo)} runs on {n_workers} Dask worker(s) ({engine})")
        shared = client.scatter(bundle, broadcast=True, hash=False)
        futures = {client.submit(run_one, spec, shared, options, key=f"quake-hazard-{spec.key}", pure=False,
                                 retries=RETRIES): spec for spec in todo}
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:     # RunFailed, or KilledWorker after the scheduler gave up on it
                failed.append(f"{spec.record} at {spec.intensity:g} (repeat {spec.repeat}): "
                              f"{exc.__class__.__name__}: {exc}")
                continue
            _store(cache_dir, spec, res, results)
            prog.one(spec, res)
        return {"engine": engine, "workers": n_workers}
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()


__all__ = ["run_sweep", "load_cached", "default_workers", "RETRIES"]
