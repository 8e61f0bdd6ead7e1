"""Independent tasks in parallel: local processes by default, a Ray cluster when given an address.

One runner for every embarrassingly parallel job of the project (the members of a certificate family,
the cells of a training benchmark)::

    results = run_tasks(certify_member, [("loiter-0", {"spec": d0}), ("loiter-1", {"spec": d1})], workers=2)
    for r in results:
        print(r.name, r.ok, r.seconds, r.value if r.ok else r.error)

* ``workers=1`` runs the tasks one after the other in this process (no pickling: tests, debugging).
* ``workers >= 2`` (default: the number of cores, at most the number of tasks) starts that many *spawned*
  worker processes, each serving tasks until none is left (what a task compiles is paid once per worker).
  A task that raises is reported with its traceback; a task whose worker dies (segfault, ``os._exit``, out
  of memory) is reported with the exit code and the worker replaced; the other tasks finish either way.
  Spawn, not fork: numba's and torch's thread pools do not survive a fork. Spawned workers import the
  caller's ``__main__``: call from a guarded ``if __name__ == "__main__":`` block (or a notebook).
  Each worker's BLAS / OpenMP thread pools get ``cores // workers`` threads (at least 1; the variables of
  :data:`THREAD_LIMIT_VARS`, unless the caller's environment sets them), as joblib's loky workers do: the
  workers are the parallelism, and pools of one thread per core in every worker oversubscribe the cores
  (OpenBLAS threads spin while they wait): on 2 cores a family certify of paper padded to 8 members took
  13-15 % longer with the default pools (alternating runs in one session, ``benchmarks/bench_family.py``).
* ``ray_address`` (``"auto"``, ``"ray://host:10001"``, ...) sends every task to a Ray cluster instead
  (``ray.remote``); Ray is optional (``pip install 'trailer-env[ray]'``) and imported only then.

Results come back in the order of ``tasks``, whatever the order of completion. ``fn`` must be a
module-level function (picklable), its keyword arguments and return value picklable: the runner never
reads anything from disk, so nothing here deserializes a file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing as mp
import os
import time
import traceback
from multiprocessing.connection import wait
from typing import Any, Callable, Sequence

__all__ = ["TaskResult", "run_tasks", "default_workers", "THREAD_LIMIT_VARS", "worker_thread_limits",
           "importing_main_in_worker", "refuse_in_worker_import", "UnguardedMainError"]


class UnguardedMainError(RuntimeError):
    """Work that must not run while a spawned worker imports its parent's ``__main__`` (see
    :func:`importing_main_in_worker`)."""


def importing_main_in_worker() -> bool:
    """True while this process is a spawned worker that imports its parent's ``__main__`` module.

    A script that builds certificates at its top level, without ``if __name__ == "__main__":``, is run again
    by every spawned worker (:func:`run_tasks`) as it starts. Python refuses to start processes in that phase
    (multiprocessing's "bootstrapping phase" RuntimeError), but a worker that first waits for a cache lock
    its parent holds (``followset.trust``) would wait forever, and so would the parent for the worker.
    The test is the one multiprocessing itself makes for its error: the ``_inheriting`` flag that its spawn
    sets on the current process for exactly that phase (CPython 3.8-3.13; False where it is missing).
    """
    return bool(getattr(mp.current_process(), "_inheriting", False))


def refuse_in_worker_import(what: str) -> None:
    """Raise :class:`UnguardedMainError` naming ``what`` when :func:`importing_main_in_worker`."""
    if importing_main_in_worker():
        raise UnguardedMainError(
            f"{what} was called while a spawned worker process (pid {os.getpid()}) imports the main script: the "
            f"script runs this at its top level, so every worker would run it again (and wait forever for the "
            f"cache lock its parent holds). Put the script's work under 'if __name__ == \"__main__\":', or "
            f"use one process (workers=1; ShieldConfig.family_workers=1)")

log = logging.getLogger(__name__)

# the thread-pool sizes a native library reads once, when it loads (before the worker imports numpy)
THREAD_LIMIT_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                     "NUMEXPR_NUM_THREADS", "BLIS_NUM_THREADS")


@dataclasses.dataclass(frozen=True)
class TaskResult:
    """The outcome of one task: ``value`` when ``ok``, else ``error`` (traceback or exit status)."""

    name: str
    ok: bool
    value: Any = None
    error: str = ""
    seconds: float = 0.0    # [s] wall time of the task (in its worker)


def default_workers(n_tasks: int) -> int:
    """Processes used by default: the cores of this machine, at most ``n_tasks``, at least 1."""
    return max(1, min(os.cpu_count() or 1, n_tasks))


def worker_thread_limits(workers: int, environ: "dict[str, str] | None" = None) -> dict[str, str]:
    """The thread-pool variables a local worker of ``workers`` is spawned with: ``cores // workers`` (at
    least 1) for each of :data:`THREAD_LIMIT_VARS` that ``environ`` (default ``os.environ``) does not set."""
    environ = os.environ if environ is None else environ
    n = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
    return {k: n for k in THREAD_LIMIT_VARS if k not in environ}


@contextlib.contextmanager
def _environment(extra: dict[str, str]):
    """``os.environ`` with ``extra`` added while the block runs (a spawned child copies the environment when
    it starts), restored after."""
    old = {k: os.environ.get(k) for k in extra}
    os.environ.update(extra)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _call(fn: Callable, kwargs: dict) -> tuple[bool, Any, str, float]:
    t0 = time.perf_counter()
    try:
        return True, fn(**kwargs), "", time.perf_counter() - t0
    except Exception:   # a failing task is a result, not the end of the batch
        return False, None, traceback.format_exc(), time.perf_counter() - t0


def _worker(conn, fn: Callable) -> None:
    """Body of a worker process: tasks (kwargs dicts) from ``conn`` until None, each outcome sent back.

    A worker serves many tasks, so what a task compiles or caches in memory (sympy programs, numba
    dispatchers) is paid once per worker, not once per task."""
    try:
        while True:
            kwargs = conn.recv()
            if kwargs is None:
                return
            out = _call(fn, kwargs)
            try:
                conn.send(out)
            except Exception:   # the value did not pickle: say so instead of dying silently
                conn.send((False, None, traceback.format_exc(), out[3]))
    except (EOFError, KeyboardInterrupt):
        return
    finally:
        conn.close()


def _check(tasks: Sequence[tuple[str, dict]], workers: int | None) -> list[tuple[str, dict]]:
    out = []
    for i, t in enumerate(tasks):
        if not (isinstance(t, tuple) and len(t) == 2 and isinstance(t[0], str) and isinstance(t[1], dict)):
            raise TypeError(f"run_tasks: parameter 'tasks' must hold (name, kwargs dict) pairs; item {i} is "
                            f"{type(t).__name__} {str(t)[:80]!r}")
        out.append(t)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"run_tasks: parameter 'workers' must be an integer >= 1 or None, got {workers!r}")
    return out


def _bar(total: int, progress: bool | None, desc: str):
    if progress is False or (progress is None and total < 2):
        return None
    from tqdm.auto import tqdm
    return tqdm(total=total, desc=desc, unit="task", leave=False)


def run_tasks(fn: Callable, tasks: Sequence[tuple[str, dict]], workers: int | None = None,
              ray_address: str | None = None, progress: bool | None = None,
              desc: str = "tasks", on_result: Callable[[int, TaskResult], None] | None = None) -> list[TaskResult]:
    """Run ``fn(**kwargs)`` for every ``(name, kwargs)`` of ``tasks``; one :class:`TaskResult` per task, in order.

    ``workers``: processes on this machine (None: :func:`default_workers`; 1: in this process).
    ``ray_address``: run on that Ray cluster instead (``workers`` is then ignored).
    ``progress``: a tqdm bar over finished tasks (None: when there are 2 or more).
    ``on_result``: called here as ``on_result(index in tasks, result)`` for each task as it finishes (local
    workers: in completion order, after the idle workers were given their next tasks; Ray: as results are
    collected, in task order), so that what the caller does with a result (check, store) overlaps the other
    tasks instead of following the last one. An exception it raises ends the run (the workers are stopped)
    and propagates.
    """
    if on_result is not None and not callable(on_result):
        raise ValueError(f"run_tasks: parameter 'on_result' must be callable or None, got {on_result!r}")
    tasks = _check(tasks, workers)
    if not tasks:
        return []
    if ray_address is not None:
        return _run_ray(fn, tasks, ray_address, progress, desc, on_result)
    workers = default_workers(len(tasks)) if workers is None else workers
    bar = _bar(len(tasks), progress, desc)
    try:
        if workers == 1:
            results = []
            for i, (name, kw) in enumerate(tasks):
                ok, value, err, sec = _call(fn, kw)
                if not ok:
                    log.error("task %r failed:\n%s", name, err)
                results.append(TaskResult(name, ok, value, err, sec))
                if bar is not None:
                    bar.update(1)
                if on_result is not None:
                    on_result(i, results[-1])
            return results
        return _run_processes(fn, tasks, workers, bar, on_result)
    finally:
        if bar is not None:
            bar.close()


def _run_processes(fn, tasks, workers: int, bar, on_result=None) -> list[TaskResult]:
    ctx = mp.get_context("spawn")
    results: list[TaskResult | None] = [None] * len(tasks)
    pending = list(range(len(tasks)))[::-1]
    idle: list = []                                          # (process, conn) waiting for a task
    busy: dict[Any, tuple[int, Any, float]] = {}             # conn -> (task index, process, t0)

    received: list[int] = []                                 # finished, not yet handed to on_result

    def finish(i: int, r: TaskResult) -> None:
        results[i] = r
        received.append(i)
        log.debug("task %r finished (%s) in %.1f s", r.name, "ok" if r.ok else "failed", r.seconds)
        if not r.ok:
            log.error("task %r failed:\n%s", r.name, r.error)
        if bar is not None:
            bar.update(1)

    limits = worker_thread_limits(min(workers, len(tasks)))     # the workers that will run at once

    def start_worker():
        parent, child = ctx.Pipe(duplex=True)
        p = ctx.Process(target=_worker, args=(child, fn), name="run_tasks-worker", daemon=True)
        with _environment(limits):
            p.start()
        child.close()      # the worker holds the only other end: EOF here when it dies
        return p, parent

    def lost(i: int, p, conn, when: str, seconds: float) -> None:
        """Task i's worker died (``when``): join it, report the task as failed, replace it if tasks are left."""
        p.join()
        conn.close()
        finish(i, TaskResult(tasks[i][0], False, None, f"worker process of task {tasks[i][0]!r} died with exit "
                             f"code {p.exitcode} {when}", seconds))
        if pending:
            idle.append(start_worker())

    try:
        for _ in range(min(workers, len(tasks))):
            idle.append(start_worker())
        while pending or busy or received:
            while pending and idle:
                p, conn = idle.pop()
                i = pending.pop()
                try:
                    conn.send(tasks[i][1])
                except OSError:                            # the worker died before it took a task (at start)
                    lost(i, p, conn, "before it took the task (at its start)", 0.0)
                    continue
                log.debug("task %r sent to worker %d", tasks[i][0], p.pid)
                busy[conn] = (i, p, time.perf_counter())
            for i in received:                     # the idle workers have their next tasks: now the caller's part
                if on_result is not None:
                    on_result(i, results[i])
            received.clear()
            if not busy:
                continue
            for conn in wait(list(busy)):
                i, p, t0 = busy.pop(conn)
                name = tasks[i][0]
                try:
                    ok, value, err, sec = conn.recv()      # read before join: a large value fills the pipe
                    finish(i, TaskResult(name, ok, value, err, sec))
                    idle.append((p, conn))
                except (EOFError, OSError):                # the worker died with this task (unread: a reset)
                    lost(i, p, conn, "before returning a result", time.perf_counter() - t0)
        for p, conn in idle:                               # done: let the workers return
            with contextlib.suppress(OSError):             # (one that died meanwhile is joined all the same)
                conn.send(None)
            p.join(timeout=30)
            conn.close()
        idle = []
    finally:
        for p, conn in idle + [(p, c) for c, (_, p, _) in busy.items()]:   # interrupted: no orphans left
            if p.is_alive():
                p.terminate()
            p.join()
            conn.close()
    return results   # type: ignore[return-value]


def _run_ray(fn, tasks, address: str, progress, desc, on_result=None) -> list[TaskResult]:
    try:
        import ray
    except ImportError:
        raise ImportError(f"run_tasks: parameter 'ray_address' is {address!r} but Ray is not installed; "
                          f"pip install 'trailer-env[ray]' (or omit the address to use local processes)") from None
    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(_call)
    refs = [remote.remote(fn, kw) for _, kw in tasks]
    bar = _bar(len(tasks), progress, desc)
    results = []
    try:
        for (name, _), ref in zip(tasks, refs):
            try:
                ok, value, err, sec = ray.get(ref)
            except Exception as exc:   # the worker died or the task could not be scheduled
                ok, value, err, sec = False, None, f"Ray task {name!r} failed: {exc!r}", 0.0
            if not ok:
                log.error("task %r failed:\n%s", name, err)
            results.append(TaskResult(name, ok, value, err, sec))
            if bar is not None:
                bar.update(1)
            if on_result is not None:
                on_result(len(results) - 1, results[-1])
    except BaseException:
        for ref in refs[len(results):]:     # stopped (on_result raised, interrupt): the rest is not wanted
            try:
                ray.cancel(ref)
            except Exception:    # already finished, or a Ray without cancel: nothing to stop
                pass
        raise
    finally:
        if bar is not None:
            bar.close()
    return results
