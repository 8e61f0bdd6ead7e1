"""followset.parallel.run_tasks: order, failures and crashes reported per task, Ray dispatch."""
import os
import sys
import types

import pytest

from followset.parallel import THREAD_LIMIT_VARS, TaskResult, default_workers, run_tasks, worker_thread_limits
from tests import parallel_tasks as pt


def test_in_process_results_in_order_and_failures_kept():
    res = run_tasks(pt.square, [("a", {"x": 3}), ("b", {"x": 4})], workers=1)
    assert [(r.name, r.ok, r.value) for r in res] == [("a", True, 9), ("b", True, 16)]
    res = run_tasks(pt.fail, [("boom", {"msg": "the reason"})], workers=1)
    assert not res[0].ok and "RuntimeError: the reason" in res[0].error


def test_processes_survive_a_raise_and_a_dead_worker():
    tasks = [("ok1", {"x": 2}), ("raise", {"msg": "bad cell"}), ("ok2", {"x": 5}), ("die", {"code": 3})]
    res = run_tasks(_dispatch, [(n, {"name": n, "kw": kw}) for n, kw in tasks], workers=2, progress=False)
    by = {r.name: r for r in res}
    assert [r.name for r in res] == [n for n, _ in tasks]
    assert by["ok1"].value == 4 and by["ok2"].value == 25
    assert not by["raise"].ok and "bad cell" in by["raise"].error
    assert not by["die"].ok and "exit code 3" in by["die"].error


def _dispatch(name, kw):
    return {"ok1": pt.square, "ok2": pt.square, "raise": pt.fail, "die": pt.die}[name](**kw)


def test_large_values_come_back_whole():
    res = run_tasks(pt.big, [("big", {"n": 5_000_000}), ("small", {"n": 3})], workers=2, progress=False)
    assert [len(r.value) for r in res] == [5_000_000, 3]


def test_bad_arguments_are_named():
    with pytest.raises(TypeError, match="'tasks'"):
        run_tasks(pt.square, [("a", 3)])
    with pytest.raises(ValueError, match="'workers'.*0"):
        run_tasks(pt.square, [("a", {"x": 1})], workers=0)
    assert run_tasks(pt.square, []) == []
    assert default_workers(1) == 1 and default_workers(10 ** 6) >= 1


def test_ray_path_uses_remote_and_get(monkeypatch):
    """Without a cluster here, a stand-in ``ray`` module checks the calls and the per-task failure handling."""
    calls = {}
    fake = types.ModuleType("ray")
    fake.is_initialized = lambda: False
    fake.init = lambda **kw: calls.setdefault("init", kw)

    class Ref:
        def __init__(self, f, args):
            self.f, self.args = f, args

    def remote(f):
        return types.SimpleNamespace(remote=lambda *a: Ref(f, a))

    def get(ref):
        if ref.args[1].get("x") == 13:
            raise RuntimeError("node lost")
        return ref.f(*ref.args)

    fake.remote, fake.get = remote, get
    monkeypatch.setitem(sys.modules, "ray", fake)
    seen = []
    res = run_tasks(pt.square, [("a", {"x": 2}), ("b", {"x": 13})], ray_address="ray://head:10001", progress=False,
                    on_result=lambda i, r: seen.append((i, r.ok)))
    assert seen == [(0, True), (1, False)]
    assert calls["init"]["address"] == "ray://head:10001"
    assert res[0] == TaskResult("a", True, 4, "", res[0].seconds)
    assert not res[1].ok and "node lost" in res[1].error


def test_ray_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match="ray_address.*trailer-env\\[ray\\]"):
        run_tasks(pt.square, [("a", {"x": 1})], ray_address="auto")


def test_workers_serve_many_tasks_and_a_dead_one_is_replaced():
    """Two workers for six tasks: at most two processes (a task's compile cost is paid once per worker); after a
    worker dies, a new one takes the remaining tasks."""
    res = run_tasks(pt.pid, [(f"t{i}", {"i": i}) for i in range(6)], workers=2, progress=False)
    assert all(r.ok for r in res) and len({r.value for r in res}) <= 2
    tasks = [("a", {"name": "ok1", "kw": {"x": 1}}), ("b", {"name": "die", "kw": {"code": 4}})] + \
            [(f"c{i}", {"name": "ok2", "kw": {"x": i}}) for i in range(4)]
    res = run_tasks(_dispatch, tasks, workers=2, progress=False)
    assert [r.ok for r in res] == [True, False, True, True, True, True]
    assert [r.value for r in res[2:]] == [0, 1, 4, 9]


def test_workers_get_one_thread_pool_share_and_the_callers_choice_wins(monkeypatch):
    """Spawned workers start with cores // workers BLAS/OpenMP threads (no oversubscription), a variable the
    caller set is passed on unchanged, and this process's environment is left as it was."""
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert worker_thread_limits(2, {}) == {k: "2" for k in THREAD_LIMIT_VARS}
    assert worker_thread_limits(8, {}) == {k: "1" for k in THREAD_LIMIT_VARS}
    assert "OMP_NUM_THREADS" not in worker_thread_limits(2, {"OMP_NUM_THREADS": "3"})
    monkeypatch.undo()
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    before = dict(os.environ)
    res = run_tasks(pt.environ, [(f"t{i}", {"names": THREAD_LIMIT_VARS}) for i in range(3)], workers=2,
                    progress=False)
    share = str(max(1, (os.cpu_count() or 1) // 2))
    for r in res:
        assert r.ok, r.error
        assert r.value["OMP_NUM_THREADS"] == "7"
        assert r.value["OPENBLAS_NUM_THREADS"] == share
    assert dict(os.environ) == before


@pytest.mark.parametrize("workers", [1, 2])
def test_on_result_sees_every_result_as_it_finishes_and_can_stop_the_run(workers):
    """on_result gets (index, result) once per task, the same results run_tasks returns; a raise in it ends the
    run there (no further callback) and propagates; a non-callable is refused by name."""
    seen = []
    tasks = [(f"t{i}", {"x": i}) for i in range(5)]
    res = run_tasks(pt.square, tasks, workers=workers, progress=False, on_result=lambda i, r: seen.append((i, r)))
    assert sorted(i for i, _ in seen) == list(range(5))
    assert all(res[i] is r for i, r in seen)

    calls = []

    def stop(i, r):
        calls.append(i)
        raise KeyError("stop here")
    with pytest.raises(KeyError, match="stop here"):
        run_tasks(pt.square, tasks, workers=workers, progress=False, on_result=stop)
    assert len(calls) == 1
    with pytest.raises(ValueError, match="'on_result'"):
        run_tasks(pt.square, tasks, on_result=3)


def test_an_unguarded_script_fails_with_the_reason_instead_of_waiting_forever(tmp_path):
    """A script that builds a family at its top level (no ``if __name__ == "__main__":``): each spawned worker
    runs it again as it starts and asks for the cache lock the parent holds while it waits for the workers.
    That was a deadlock with no message; the worker now refuses (UnguardedMainError) and the parent reports it."""
    import subprocess
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from followset.family import trusted_family\n"
        "from followset.mapspec import load_map\n"
        f"trusted_family(None, load_map('paper'), cache_dir={str(tmp_path / 'cache')!r}, workers=2,"
        " progress=False)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240, env=env,
                          cwd=tmp_path)
    assert proc.returncode != 0
    assert "UnguardedMainError" in proc.stderr and "if __name__ == \"__main__\"" in proc.stderr
    assert "certifying family member" in proc.stderr          # the parent's own error names the member


def test_importing_main_in_worker_is_false_here_and_in_a_task():
    from followset.parallel import importing_main_in_worker
    assert not importing_main_in_worker()
    res = run_tasks(pt.in_worker_import, [("a", {}), ("b", {})], workers=2, progress=False)
    assert [r.value for r in res] == [False, False]
