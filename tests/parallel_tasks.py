"""Module-level task functions for tests/test_parallel.py (spawned workers import them by name)."""
import os


def square(x):
    return x * x


def fail(msg):
    raise RuntimeError(msg)


def die(code):
    os._exit(code)


def big(n):
    return bytes(n)


def pid(i):
    return os.getpid()


def environ(names):
    return {k: os.environ.get(k) for k in names}


def in_worker_import():
    from followset.parallel import importing_main_in_worker
    return importing_main_in_worker()
