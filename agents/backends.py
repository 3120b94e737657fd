"""Where episodes run: the local process pool (default) or a Ray cluster.

An evaluation is a list of independent, seeded episode jobs; a backend runs
``fn(job)`` for each and hands the results back **in job order** (episode index order),
whatever order they finish in, so ``episodes.csv`` and ``summary.json`` come out the same
on every backend for the same seeds (``tests/test_suite.py`` compares them).

* ``"local"`` (:class:`LocalPool`): ``multiprocessing`` workers on this machine
  (``EvalConfig.workers`` of them for one evaluation; a suite keeps one pool for all its
  runs, so the workers start, import torch and load the compiled shield once).
* ``"ray"`` (:class:`RayBackend`): one Ray task per episode (``num_cpus=1``), on a local
  Ray instance started here (``address=None``) or on a running cluster (``address``, e.g.
  ``"ray://head:10001"`` or ``"auto"``). Ray is an optional extra: ``pip install -e
  ".[cluster]"``. On a cluster the repository root is shipped to every worker as Ray's
  ``working_dir`` (so the workers run this checkout's code and find ``configs/`` and
  ``models/`` at the same relative paths); each node must have the package's
  dependencies installed (the same ``pip install -e ".[cluster]"``).

Every job is a pure function of its arguments (seed, config, episode index): no backend
shares state between episodes, which is what makes the results independent of where
and in which order they run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable

from agents.errors import ConfigError

#: Names accepted by ``evaluate.py --backend``.
BACKENDS = ("local", "ray")
ROOT = Path(__file__).resolve().parents[1]
#: Paths of the repository left out of the ``working_dir`` shipped to a cluster.
SHIP_EXCLUDES = [".git", ".venv", "runs", "**/__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache"]


class _Guarded:
    """``fn`` as a pool job that returns ``(True, result)`` or ``(False, exception)``: an
    exception raised in a worker comes back as a value, so the pool never breaks on it."""

    def __init__(self, fn: Callable[[Any], Any]):
        self.fn = fn

    def __call__(self, job):
        import pickle
        import traceback

        try:
            return True, self.fn(job)
        except Exception as e:
            text = traceback.format_exc()
            try:
                pickle.dumps(e)
            except Exception:
                e = RuntimeError(f"{type(e).__name__}: {e}")
            e.add_note(f"raised in a pool worker:\n{text}")
            return False, e


class LocalPool:
    """Runs episode jobs in this process (``workers == 1``) or a ``multiprocessing`` pool.

    A context manager: the pool starts on enter and ends on exit. Pool workers die with
    this process, even when it is killed (SIGKILL), and ignore Ctrl-C
    (:func:`agents.processes.pool_worker_init`); on Ctrl-C inside :meth:`run` the workers
    are killed at once instead of finishing their jobs. A job that raised ends its run
    with that exception (the worker's traceback added as a note) once the run's other
    jobs have finished: the pool is left whole for the next run, as a suite needs.

    Args:
        workers: processes (``1``: run in this process, no pool).

    Raises:
        ConfigError: if ``workers`` is not a positive integer.
    """

    name = "local"

    def __init__(self, workers: int = 1):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers <= 0:
            raise ConfigError(f"LocalPool workers = {workers!r} is invalid: must be a positive integer")
        self.workers = workers
        self._pool = None

    def __enter__(self) -> "LocalPool":
        if self.workers > 1 and self._pool is None:
            from agents.processes import warmup_kernels

            warmup_kernels()  # compile the shield's and the env's kernels once here; the workers load them
            self._start()
        return self

    def _start(self) -> None:
        import multiprocessing as mp
        import os

        from agents.processes import pool_worker_init

        # multiprocessing.Pool, not ProcessPoolExecutor: it has a public terminate(), and the
        # executor's manager thread (Python 3.11) raises InvalidStateError when a broken pool
        # fails futures that map()'s iterator has just cancelled (seen on Ctrl-C)
        self._pool = mp.get_context("spawn").Pool(processes=self.workers, initializer=pool_worker_init,
                                                  initargs=(os.getpid(),))

    def __exit__(self, exc_type, *exc) -> None:
        if self._pool is not None:
            if exc_type is None:
                self._pool.close()
            else:
                self._pool.terminate()
            self._pool.join()
            self._pool = None

    def run(self, fn: Callable[[Any], Any], jobs: Iterable, consume: Callable[[Any], None]) -> None:
        """``consume(fn(job))`` for every job, in job order."""
        if self._pool is None:
            if self.workers > 1:
                raise RuntimeError("LocalPool.run outside its context: use `with LocalPool(k) as pool:`")
            for job in jobs:
                consume(fn(job))
            return
        error = None
        try:
            for ok, value in self._pool.imap(_Guarded(fn), jobs):
                if error is not None:
                    continue  # drain: the pool stays whole for the next run (terminate() can deadlock)
                if ok:
                    consume(value)
                else:
                    error = value
        except BaseException:
            self._pool.terminate()  # Ctrl-C or a broken pool: kill the workers at once
            self._pool.join()
            self._pool = None
            raise
        if error is not None:
            raise error


class RayBackend:
    """Runs episode jobs as Ray tasks; a context manager that owns the Ray session it starts.

    Args:
        address: ``None`` starts a new local Ray instance with ``num_cpus`` CPUs (Ray's
            ``address="local"``: it does not join a cluster that ``ray start`` left running
            on this machine); otherwise the address of a running cluster, passed to
            ``ray.init(address=...)`` (``"auto"``: the one started here with ``ray start``).
        num_cpus: CPUs of the local instance (``None``: all of this machine's); ignored
            when connecting to a cluster.
        ship_code: ship the repository root as the job's ``working_dir`` (default: when
            ``address`` is given). A local instance needs no shipping: its workers
            inherit this process's working directory and ``PYTHONPATH``.

    If Ray is already initialised in this process (a caller's own ``ray.init``), that
    session is used and left running on exit.

    Raises:
        ConfigError: if Ray is not installed (the message says how to install it).
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, ship_code: bool | None = None):
        try:
            import ray  # noqa: F401
        except ImportError as e:
            raise ConfigError("--backend ray needs Ray, an optional extra: pip install -e \".[cluster]\"") from e
        if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus <= 0):
            raise ConfigError(f"RayBackend num_cpus = {num_cpus!r} is invalid: must be a positive integer or None")
        self.address = address
        self.num_cpus = num_cpus
        self.ship_code = (address is not None) if ship_code is None else bool(ship_code)
        self._owns_session = False

    def __enter__(self) -> "RayBackend":
        import ray

        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.address is not None:
                kwargs["address"] = self.address
            else:  # "local": a new instance here, even where `ray start` left a cluster to connect to
                kwargs.update(address="local", num_cpus=self.num_cpus)
            if self.ship_code:
                kwargs["runtime_env"] = {"working_dir": str(ROOT), "excludes": SHIP_EXCLUDES}
            ray.init(**kwargs)
            self._owns_session = True
        return self

    def __exit__(self, *exc) -> None:
        if self._owns_session:
            import ray

            ray.shutdown()
            self._owns_session = False

    def run(self, fn: Callable[[Any], Any], jobs: Iterable, consume: Callable[[Any], None]) -> None:
        """``consume(fn(job))`` for every job, in job order; the jobs run as Ray tasks.

        On any exception here (Ctrl-C included) the unfinished tasks are cancelled.
        """
        import ray

        if not ray.is_initialized():
            raise RuntimeError("RayBackend.run outside its context: use `with RayBackend(...) as backend:`")
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        refs = [remote.remote(job) for job in jobs]
        done = 0
        try:
            for ref in refs:
                consume(ray.get(ref))
                done += 1
        except BaseException:
            for ref in refs[done:]:
                ray.cancel(ref, force=True)
            raise


def make_backend(name: str, workers: int = 1, address: str | None = None, num_cpus: int | None = None):
    """The backend called ``name``, not yet entered: a :class:`LocalPool` of ``workers``
    processes for ``"local"``, a :class:`RayBackend` for ``"ray"``.

    Raises:
        ConfigError: for an unknown name, or ``address`` given with the local backend.
    """
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend {name!r}; available: {list(BACKENDS)}")
    if name == "local":
        if address is not None:
            raise ConfigError(f"--address {address!r} is only used with --backend ray")
        return LocalPool(workers)
    return RayBackend(address=address, num_cpus=num_cpus)
