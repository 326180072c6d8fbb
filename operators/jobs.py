# SPDX-License-Identifier: GPL-3.0-or-later
"""The job framework of the operators: core work in a worker thread, driven by a modal
operator's timer (progress bar, status text, Esc cancels), or run synchronously.

:class:`Job` holds no bpy; :class:`ModalDriver` is the whole ``modal()`` of an operator;
:class:`JobOperator` is the mixin of the operators that run a job (``execute`` synchronous,
``invoke`` modal). The running sessions are kept by kind (:func:`begin_modal`,
:func:`end_modal`), so ``poll()`` refuses a second job of a kind and unregistering stops them
all (:func:`stop_all_modal`).
"""

from __future__ import annotations

import threading
from typing import Callable

from ..core.errors import InputError


def _cancelled():
    """core.pipeline.Cancelled (imported late: the pipeline pulls in scipy)."""
    from ..core.pipeline import Cancelled

    return Cancelled


# --------------------------------------------------------------------------------------------
# Jobs: core work in a worker thread, driven by a modal operator's timer


class Job:
    """Core work with a progress fraction, a message and a cancel flag (no bpy inside).

    Parameters
    ----------
    work : callable(progress, cancel) -> result
        ``progress(fraction, message)`` and ``cancel() -> bool`` are passed to the core.
    label : str
        Shown in the status bar and in reports.
    """

    def __init__(self, work: Callable, label: str):
        self.work = work
        self.label = label
        self.fraction = 0.0
        self.message = label
        self.result = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None

    def progress(self, fraction: float, message: str) -> None:
        # Two plain attribute stores: atomic under the GIL, read by the timer.
        self.fraction = float(fraction)
        self.message = str(message)

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def cancel(self) -> None:
        self._cancel.set()

    def _target(self) -> None:
        try:
            if self.cancelled():
                raise _cancelled()("cancelled")
            self.result = self.work(self.progress, self.cancelled)
        except BaseException as exc:  # handed to the main thread by outcome()
            self.error = exc
        finally:
            self.done.set()

    def start(self) -> "Job":
        """Run in a daemon worker thread."""
        self._thread = threading.Thread(target=self._target, name=f"spectral_brdf: {self.label}",
                                        daemon=True)
        self._thread.start()
        return self

    def run(self) -> "Job":
        """Run synchronously in the calling thread."""
        self._target()
        return self

    def wait(self, timeout: float | None = None) -> bool:
        return self.done.wait(timeout)


def conclude(context, job: Job, finish: Callable, report: Callable) -> set:
    """The end of a job on the main thread: build its result, or report why there is none.

    A cancel or an InputError is reported (nothing is built); any other exception is a bug and
    propagates as a traceback.
    """
    if isinstance(job.error, _cancelled()):
        report({"WARNING"}, f"{job.label}: cancelled, nothing was changed")
        return {"CANCELLED"}
    if isinstance(job.error, InputError):
        report({"ERROR"}, str(job.error))
        return {"CANCELLED"}
    if job.error is not None:
        raise job.error
    try:
        return finish(context, job.result)
    except InputError as err:
        report({"ERROR"}, str(err))
        return {"CANCELLED"}


class ModalDriver:
    """What a modal operator does with a :class:`Job`: timer, progress bar, status text, Esc.

    ``handle(context, event_type, event_value)`` is the whole ``modal()``; tests drive it with
    plain strings.
    """

    def __init__(self, job: Job, finish: Callable, report: Callable, interval_s: float = 0.1):
        self.job = job
        self.finish = finish
        self.report = report
        self.interval_s = interval_s
        self._timer = None
        self._started = False

    def start(self, context) -> None:
        wm = context.window_manager
        self._timer = wm.event_timer_add(self.interval_s, window=context.window)
        wm.progress_begin(0.0, 1.0)
        self._started = True
        _status(context, f"{self.job.label}: starting (Esc cancels)")
        self.job.start()

    def stop(self, context) -> None:
        """Remove the timer, end the progress, clear the status text (idempotent)."""
        wm = context.window_manager  # None only while Blender quits: nothing left to clean
        if self._timer is not None:
            if wm is not None:
                wm.event_timer_remove(self._timer)
            self._timer = None
        if self._started:
            if wm is not None:
                wm.progress_end()
            _status(context, None)
            self._started = False

    @property
    def running(self) -> bool:
        """True between start() and stop() (a timer or the progress indicator is live)."""
        return self._started or self._timer is not None

    def handle(self, context, event_type: str, event_value: str = "PRESS") -> set:
        if event_type == "ESC" and event_value == "PRESS":
            self.job.cancel()
            _status(context, f"{self.job.label}: cancelling...")
            return {"RUNNING_MODAL"}
        if event_type != "TIMER":
            return {"PASS_THROUGH"}
        if not self.job.done.is_set():
            context.window_manager.progress_update(self.job.fraction)
            _status(context, f"{self.job.label}: {self.job.message} "
                             f"({100.0 * self.job.fraction:.0f} %, Esc cancels)")
            return {"RUNNING_MODAL"}
        self.stop(context)
        return conclude(context, self.job, self.finish, self.report)


def _status(context, text) -> None:
    workspace = getattr(context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(text)


# The modal sessions now running (job drivers by kind, the reference picker): what no property
# can hold (threads, timers, a modal cursor). poll() refuses a second job of a kind, and
# unregister() stops them all: Blender frees a modal operator whose class is unregistered
# without calling its cancel() (WM_operator_handlers_clear), which would leave its timer, the
# progress indicator and the worker thread behind. Nothing here outlives a session: a reload
# unregisters first, and a .blend holds none of it.
_ACTIVE: dict[str, object] = {}
#: How long unregister() waits for a cancelled worker to clean up (its results folder is atomic).
STOP_WAIT_S = 10.0


def begin_modal(context, kind: str, session) -> None:
    """Start ``session`` (an object with ``start(context)`` and ``stop(context)``) as ``kind``.

    If the start fails half-way, whatever it set up is stopped again before the error
    propagates.
    """
    _ACTIVE[kind] = session
    try:
        session.start(context)
    except BaseException:
        _ACTIVE.pop(kind, None)
        session.stop(context)
        raise


def end_modal(kind: str, session) -> None:
    """Forget ``session`` (after it stopped itself)."""
    if _ACTIVE.get(kind) is session:
        del _ACTIVE[kind]


def stop_all_modal(context, wait_s: float = STOP_WAIT_S) -> list[str]:
    """Cancel every running job and stop every modal session (unregister, reload, quit).

    Waits up to ``wait_s`` for each cancelled worker to return, so its core step can remove
    what it had started writing. Returns the kinds that were running.
    """
    kinds = list(_ACTIVE)
    for kind in kinds:
        session = _ACTIVE.pop(kind)
        job = getattr(session, "job", None)
        if job is not None:
            job.cancel()
        session.stop(context)
        if job is not None:
            job.wait(wait_s)
    return kinds


def job_running(kind: str) -> bool:
    """True while a modal job of this kind is still working."""
    driver = _ACTIVE.get(kind)
    job = getattr(driver, "job", None)
    return job is not None and not job.done.is_set()


def modal_running(kind: str) -> bool:
    """True while a modal session of this kind (a job or the picker) is running."""
    if kind not in _ACTIVE:
        return False
    return job_running(kind) if hasattr(_ACTIVE[kind], "job") else True


class JobOperator:
    """Mixin: ``execute`` runs the job synchronously, ``invoke`` runs it modally.

    Subclasses define ``job_kind``, ``busy_message`` and ``make_job(context) -> (Job, finish)``,
    where ``make_job`` reads everything it needs from the scene (main thread) and
    ``finish(context, result)`` builds the Blender data and returns the operator's result set.
    """

    job_kind = ""
    busy_message = "Already running"

    @classmethod
    def poll_idle(cls) -> bool:
        """False (with the poll message) while a job of this kind is running."""
        if job_running(cls.job_kind):
            cls.poll_message_set(cls.busy_message)
            return False
        return True

    def make_job(self, context):
        raise NotImplementedError

    def _prepare(self, context):
        try:
            return self.make_job(context)
        except InputError as err:
            self.report({"ERROR"}, str(err))
            return None

    def execute(self, context):
        prepared = self._prepare(context)
        if prepared is None:
            return {"CANCELLED"}
        job, finish = prepared
        return conclude(context, job.run(), finish, self.report)

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        return self.start_modal(context)

    def start_modal(self, context) -> set:
        """Run the job in a worker thread, driven by this operator's modal()."""
        prepared = self._prepare(context)
        if prepared is None:
            return {"CANCELLED"}
        job, finish = prepared
        self._driver = ModalDriver(job, finish, self.report)
        begin_modal(context, self.job_kind, self._driver)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        try:
            result = self._driver.handle(context, event.type, event.value)
        except BaseException:
            self._driver.stop(context)
            end_modal(self.job_kind, self._driver)
            raise
        if "RUNNING_MODAL" not in result and "PASS_THROUGH" not in result:
            end_modal(self.job_kind, self._driver)
        return result

    def cancel(self, context):
        # Blender ends the modal operator (file loaded, window closed): stop the worker.
        driver = getattr(self, "_driver", None)
        if driver is not None:
            driver.job.cancel()
            driver.stop(context)
            end_modal(self.job_kind, driver)
