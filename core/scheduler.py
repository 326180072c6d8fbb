# SPDX-License-Identifier: GPL-3.0-or-later
"""Where the blocks of a run are computed: in this process, in threads, or on dask workers.

The pipeline cuts each swath into blocks of rows; one block is one task
``fn(shared, block) -> partial``, and the driver merges the partial accumulators it gets back.
This module only runs such tasks; it knows nothing about swaths or BRDFs.

``--scheduler SPEC`` (:func:`parse_scheduler`):

``serial``
    in order, in this process (the default).
``threads[:N]``
    a thread pool of N threads (default ``os.cpu_count()``), in this process; no dask needed.
``processes[:N]``
    a ``dask.distributed.LocalCluster`` of N worker processes with one thread each.
``tcp://host:port``
    the workers of an existing dask.distributed scheduler; they must read the survey's files at
    the same paths as the driver (a shared file system) and run the same version of this package.

dask is imported only inside the functions that need it, so ``core`` imports without it (the
Blender extension does not bundle dask; there ``serial`` and ``threads`` are what runs).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import os
import time
from dataclasses import dataclass
from itertools import islice
from typing import Any, Callable, Iterable, Iterator

from .errors import Cancelled, InputError

KINDS = ("serial", "threads", "processes", "address")
SPEC_HELP = "serial, threads[:N], processes[:N] or tcp://host:port"

POLL_S = 0.05  # how often a waiting imap polls cancel()
IN_FLIGHT_PER_WORKER = 2  # tasks submitted ahead per worker thread (memory stays flat)
CONNECT_TIMEOUT_S = 10.0  # how long a tcp:// scheduler (and its first worker) may take to answer

_INSTALL_HINT = ("needs dask.distributed, which is not installed: install the console extra "
                 "(pip install 'spectral-brdf-capture[console]') or use --scheduler threads")


class SchedulerError(InputError):
    """The scheduler could not run the work: no answer, a worker that keeps dying, no dask.

    An :class:`InputError` (one line, the CLI exits 2): the user fixes it by choosing another
    ``--scheduler``, fewer workers or a running scheduler.
    """


@dataclass(frozen=True)
class SchedulerSpec:
    """A parsed ``--scheduler`` value.

    Attributes
    ----------
    kind : str
        ``"serial"``, ``"threads"``, ``"processes"`` or ``"address"``.
    workers : int or None
        Threads (``threads``) or worker processes (``processes``); None: ``os.cpu_count()``.
        Always None for ``serial`` and ``address``.
    address : str or None
        ``tcp://host:port`` of a running dask.distributed scheduler (kind ``address`` only).
    """

    kind: str = "serial"
    workers: int | None = None
    address: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"SchedulerSpec.kind must be one of {KINDS}, not {self.kind!r}")

    @property
    def needs_dask(self) -> bool:
        """True for the kinds that run on dask.distributed (``processes``, ``address``)."""
        return self.kind in ("processes", "address")

    def __str__(self) -> str:
        if self.kind == "address":
            return str(self.address)
        return self.kind if self.workers is None else f"{self.kind}:{self.workers}"


def parse_scheduler(spec: str, source: str = "--scheduler") -> SchedulerSpec:
    """Parse ``serial``, ``threads[:N]``, ``processes[:N]`` or ``tcp://host:port``.

    Parameters
    ----------
    spec : str
        The value given by the user.
    source : str
        What the value came from, for the message (``--scheduler`` or a survey key).

    Returns
    -------
    SchedulerSpec

    Raises
    ------
    InputError
        One line naming ``source``, the value and the accepted forms.
    """
    text = str(spec).strip()

    def bad(problem: str) -> InputError:
        return InputError(source, f"{problem}; use {SPEC_HELP}")

    if not text:
        raise bad("empty scheduler")
    if "://" in text:
        scheme, _, rest = text.partition("://")
        if scheme.lower() != "tcp":
            raise bad(f"{text!r}: only tcp:// addresses of a dask.distributed scheduler "
                      f"are supported, not {scheme}://")
        host, sep, port = rest.rpartition(":")
        if not sep or not host or "/" in rest:
            raise bad(f"{text!r}: the address needs a host and a port (tcp://host:port)")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise bad(f"{text!r}: the port must be a number from 1 to 65535")
        return SchedulerSpec("address", address=f"tcp://{host}:{int(port)}")
    name, sep, count = text.partition(":")
    name = name.lower()
    if name == "serial" and not sep:
        return SchedulerSpec("serial")
    if name not in ("threads", "processes"):
        raise bad(f"unknown scheduler {text!r}")
    if not sep:
        return SchedulerSpec(name)
    if not count.strip().isdigit() or int(count) < 1:
        raise bad(f"{text!r}: the number of {name} must be a positive whole number")
    return SchedulerSpec(name, workers=int(count))


def check_available(spec: SchedulerSpec) -> None:
    """Raise :class:`SchedulerError` (one line) if ``spec`` needs dask.distributed and it does
    not import; a cheap check to make before any work (``processes`` and ``tcp://`` only)."""
    if spec.needs_dask:
        _import_distributed(spec)


def _import_distributed(spec: SchedulerSpec):
    try:
        import distributed  # imports dask
    except ImportError:
        raise SchedulerError("--scheduler", f"{spec} {_INSTALL_HINT}") from None
    return distributed


def _check_cancel(cancel: Callable[[], bool] | None) -> None:
    if cancel is not None and cancel():
        raise Cancelled("cancelled")


def _default_workers() -> int:
    return max(1, os.cpu_count() or 1)


class Executor:
    """Runs tasks ``fn(shared, item)``; made by :func:`open_executor`.

    Attributes
    ----------
    spec : SchedulerSpec
    workers : int
        Tasks that can run at once (threads, or worker threads of the dask cluster).
    """

    spec: SchedulerSpec
    workers: int

    def share(self, obj: Any) -> Any:
        """Make ``obj`` available to every task once; pass the handle to :meth:`imap`.

        Serial and threads: the object itself. Dask: a future of the object scattered to every
        worker (``client.scatter(obj, broadcast=True)``), sent once, not with every task; the
        executor keeps ``obj`` to scatter it again if every worker that held it dies.
        """
        return obj

    def imap(self, fn: Callable[[Any, Any], Any], items: Iterable[Any], shared: Any, *,
             retries: int = 2, cancel: Callable[[], bool] | None = None,
             describe: Callable[[int, Any], str] | None = None,
             ordered: bool = False) -> Iterator[tuple[int, Any]]:
        """Run ``fn(shared, item)`` for every item; yield ``(index, result)`` as tasks finish.

        Results arrive in completion order (``serial``, or ``ordered=True``: in order), each as
        soon as its task finishes, so the caller can merge it, free it and report progress
        (``index`` counts from 0 in the order of ``items``). ``items`` is read lazily and at
        most ``2 x workers`` tasks are in flight, so memory stays flat for long swaths.

        Parameters
        ----------
        fn : callable(shared, item) -> result
            The task. For dask, a module-level function (it is pickled to the workers).
        items : iterable
            The work items (blocks of rows), small objects: they travel with each task.
        shared : object
            A handle from :meth:`share` (or any object, which then travels with every task).
        retries : int
            How many times a task is run again after the worker running it died (dask only;
            a task that *raises* is not run again: the error is the answer).
        cancel : callable() -> bool, optional
            Polled between results and while waiting; True cancels the tasks not yet
            finished and raises :class:`~.errors.Cancelled`.
        describe : callable(index, item) -> str, optional
            Names an item in messages (default ``"block <index>"``).
        ordered : bool
            Yield in the order of ``items`` instead: a result that finishes early is held
            back (held results count in the ``2 x workers`` window, so memory stays bounded).
            For merges whose rounding depends on the order (float sums), to get the same bits
            under every scheduler.

        Raises
        ------
        InputError
            The one a task raised, unchanged (one line).
        SchedulerError
            A worker died more than ``retries`` times running one item, or the scheduler
            went away.
        Cancelled
            ``cancel()`` returned True.
        """
        raise NotImplementedError

    def _name(self, describe, index, item) -> str:
        return describe(index, item) if describe is not None else f"block {index}"

    def _room(self, pending, held) -> int:
        """How many more items to submit now: the window minus running and held-back tasks."""
        return max(0, IN_FLIGHT_PER_WORKER * self.workers - len(pending) - len(held))


class _Reorder:
    """Passes ``(index, result)`` on, or (``ordered``) holds it back until its turn."""

    def __init__(self, ordered: bool):
        self.ordered, self.next, self.held = ordered, 0, {}

    def __len__(self) -> int:
        return len(self.held)

    def push(self, index: int, result: Any) -> Iterator[tuple[int, Any]]:
        if not self.ordered:
            yield index, result
            return
        self.held[index] = result
        while self.next in self.held:
            yield self.next, self.held.pop(self.next)
            self.next += 1


class _SerialExecutor(Executor):
    def __init__(self, spec: SchedulerSpec):
        self.spec, self.workers = spec, 1

    def imap(self, fn, items, shared, *, retries=2, cancel=None, describe=None,
             ordered=False):
        for index, item in enumerate(items):
            _check_cancel(cancel)
            yield index, fn(shared, item)


class _ThreadExecutor(Executor):
    def __init__(self, spec: SchedulerSpec, pool: cf.ThreadPoolExecutor, workers: int):
        self.spec, self._pool, self.workers = spec, pool, workers

    def imap(self, fn, items, shared, *, retries=2, cancel=None, describe=None,
             ordered=False):
        todo = enumerate(items)
        pending: dict[cf.Future, int] = {}
        out = _Reorder(ordered)
        try:
            while True:
                _check_cancel(cancel)
                for index, item in islice(todo, self._room(pending, out)):
                    pending[self._pool.submit(fn, shared, item)] = index
                if not pending:
                    return
                done, _ = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
                for future in sorted(done, key=pending.get):
                    index = pending.pop(future)
                    result = future.result()
                    _check_cancel(cancel)
                    yield from out.push(index, result)
        finally:
            # On an error, a cancel or an abandoned iterator: drop what has not started and let
            # the running tasks finish, so none still reads the caller's files afterwards.
            for future in pending:
                future.cancel()
            cf.wait(pending)


class _DaskExecutor(Executor):
    def __init__(self, spec: SchedulerSpec, client, log: Callable[[str], None]):
        self.spec, self._client, self._log = spec, client, log
        self.workers = max(1, sum(client.nthreads().values()))
        self._objects: dict[str, Any] = {}  # scattered key -> the object (to scatter again)
        self._current: dict[str, Any] = {}  # first scattered key -> its live future
        self._losses, self._max_losses = 0, 0  # shared data lost (and sent again); allowed

    def share(self, obj):
        future = self._scatter(obj)
        self._objects[future.key] = obj
        self._current[future.key] = future
        return future

    def _scatter(self, obj):
        # A list around the object: scatter sends a list's elements one by one. hash=False: no
        # pass over a large object to name it.
        try:
            return self._client.scatter([obj], broadcast=True, hash=False)[0]
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(str(self.spec), f"could not send the shared data to the "
                                 f"workers ({exc})") from None

    def _live_shared(self, shared):
        """The handle to pass to a task: ``shared`` or, if its data was lost, a new scatter."""
        key = getattr(shared, "key", None)
        if key not in self._current:
            return shared
        future = self._current[key]
        if future.status != "finished":  # every worker that held it died
            self._losses += 1
            if self._losses > self._max_losses:
                raise SchedulerError("scheduler", f"the shared data was lost {self._losses} "
                                     "times with the workers that held it: they crashed or "
                                     "ran out of memory; try fewer workers or --scheduler "
                                     "threads")
            self._log("scheduler: the shared data was lost with its workers; sending it again")
            future = self._current[key] = self._scatter(self._objects[key])
        return future

    def imap(self, fn, items, shared, *, retries=2, cancel=None, describe=None,
             ordered=False):
        from distributed import as_completed
        from distributed.client import FutureCancelledError
        from distributed.scheduler import KilledWorker

        client = self._client
        self._losses, self._max_losses = 0, max(0, retries) + 1
        todo = enumerate(items)
        pending: dict[str, tuple[Any, int, Any]] = {}  # key -> (future, index, item)
        deaths: dict[int, int] = {}
        attempts: dict[int, int] = {}
        finished = as_completed(loop=client.loop)
        out = _Reorder(ordered)

        def submit(index, item):
            future = client.submit(fn, self._live_shared(shared), item, pure=False)
            pending[future.key] = (future, index, item)
            finished.add(future)

        def died(index, item, count):
            deaths[index] = deaths.get(index, 0) + count
            attempts[index] = attempts.get(index, 0) + 1
            name = self._name(describe, index, item)
            if attempts[index] > retries:
                times = "once" if deaths[index] == 1 else f"{deaths[index]} times"
                raise SchedulerError("scheduler", f"a worker died {times} on {name}: it "
                                     "crashed or ran out of memory; try fewer workers or "
                                     "--scheduler threads") from None
            self._log(f"scheduler: a worker died on {name}; running it again "
                      f"({attempts[index]} of {retries})")
            submit(index, item)

        try:
            while True:
                _check_cancel(cancel)
                for index, item in islice(todo, self._room(pending, out)):
                    submit(index, item)
                if not pending:
                    return
                batch = finished.next_batch(block=False)
                if not batch:
                    time.sleep(POLL_S)
                    continue
                for future in batch:
                    _, index, item = pending.pop(future.key)
                    try:
                        result = future.result()  # a task's own exception is raised here
                    except KilledWorker as exc:  # the worker running it died
                        died(index, item, exc.allowed_failures + 1)
                        continue
                    except FutureCancelledError:
                        # Not by us: the shared data was lost with the workers that held it
                        # (submit sends it again, a bounded number of times), or the
                        # scheduler went away.
                        if client.status != "running":
                            raise SchedulerError(str(self.spec), "lost the connection to the "
                                                 "scheduler") from None
                        submit(index, item)
                        continue
                    _check_cancel(cancel)
                    yield from out.push(index, result)
        finally:
            if pending:
                with contextlib.suppress(Exception):
                    client.cancel([future for future, _, _ in pending.values()])


@contextlib.contextmanager
def open_executor(spec: SchedulerSpec | str, *, log: Callable[[str], None] | None = None,
                  connect_timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[Executor]:
    """Start (or connect to) the scheduler of ``spec``; close it on leaving, on every path.

    Parameters
    ----------
    spec : SchedulerSpec or str
        From :func:`parse_scheduler` (a string is parsed with it).
    log : callable(str), optional
        Receives a line when the scheduler starts and when a task is run again.
    connect_timeout_s : float
        ``tcp://``: how long the scheduler, and then its first worker, may take to answer.

    Yields
    ------
    Executor
        With :meth:`Executor.share` and :meth:`Executor.imap`.

    Raises
    ------
    SchedulerError
        ``processes`` or ``tcp://`` without dask.distributed installed; a ``tcp://`` scheduler
        that does not answer, or has no workers, within ``connect_timeout_s``.
    """
    if not isinstance(spec, SchedulerSpec):
        spec = parse_scheduler(spec)
    say = log or (lambda message: None)
    if spec.kind == "serial":
        yield _SerialExecutor(spec)
        return
    if spec.kind == "threads":
        workers = spec.workers or _default_workers()
        with cf.ThreadPoolExecutor(workers, thread_name_prefix="spectral-brdf") as pool:
            yield _ThreadExecutor(spec, pool, workers)
        return
    distributed = _import_distributed(spec)
    with contextlib.ExitStack() as stack:
        t0 = time.perf_counter()
        if spec.kind == "processes":
            import dask

            workers = spec.workers or _default_workers()
            # allowed-failures 0: a worker's death reaches imap at once, which runs the task
            # again up to `retries` times. worker-saturation 1: a worker holds only the task it
            # runs, so its death is blamed on that task alone.
            with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                                  "distributed.scheduler.worker-saturation": 1.0}):
                cluster = stack.enter_context(distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    dashboard_address=None, worker_dashboard_address=None,
                    # no dashboard; its health-check HTTP server on any free local port
                    scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                    silence_logs=logging.CRITICAL))
            client = stack.enter_context(distributed.Client(cluster, set_as_default=False))
            say(f"scheduler: {workers} worker processes at {cluster.scheduler_address} "
                f"(started in {time.perf_counter() - t0:.1f} s)")
        else:
            try:
                client = distributed.Client(spec.address, timeout=connect_timeout_s,
                                            set_as_default=False)
            except (OSError, TimeoutError):
                raise SchedulerError(spec.address, "no dask scheduler answered within "
                                     f"{connect_timeout_s:g} s") from None
            stack.enter_context(client)
            try:
                client.wait_for_workers(1, timeout=connect_timeout_s)
            except (OSError, TimeoutError):
                raise SchedulerError(spec.address, "the dask scheduler has no workers "
                                     f"(waited {connect_timeout_s:g} s)") from None
            say(f"scheduler: {spec.address}, {sum(client.nthreads().values())} worker threads")
        yield _DaskExecutor(spec, client, say)
