"""Tasks: the state machine, one motion task at a time, idempotency, and their records.

    queued -> running -> succeeded | failed | cancelled
       \\         \\-> interrupted   (the service stopped or died while it ran; set at the next start)
        \\-> cancelled | failed | interrupted

A task is its record (mrr_hil/service/task_model.py: TaskRecord, or its kind's subclass of it).  Every status
or phase change is committed to the record store at once; progress (and the kind's own fields a
report carries) are written at most every `progress_write_s` in between (and always with the next
phase change).  A task runs as an asyncio task on the service's event loop: `runner(task, report)`
does the work, calls `report(ProgressReport(...))` as it goes and returns an Outcome (`success`
False -> failed) or raises TaskFailure (failed in a phase, for a reason; anything else is a bug,
logged with its traceback).  Cancelling cancels that asyncio task: the runner brings the robot to a
safe state and re-raises CancelledError.  An abort (e-stop) is a cancellation that ends `failed`
with the abort's reason; a shutdown, one that ends `interrupted`.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, Mapping, TypeVar

from mrr_hil.service.records import MCAP_NAME, RecordStore, TaskRecorder, _clean
from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.task_status import TRANSITIONS, TaskStatus

log = logging.getLogger("mrr_hil.service.tasks")


class TaskError(Exception):
    """A request refused: a short, stable `error`, an actionable `detail`, and `extra` fields for the
    answer (the task it is about).  Which HTTP status each type answers with is the API's business
    (api/errors.py)."""

    error = "task error"

    def __init__(self, detail: str, error: str | None = None, **extra: Any):
        super().__init__(detail)
        self.detail = detail
        if error is not None:
            self.error = error
        self.extra = extra


class TaskBusy(TaskError):
    error = "a motion task is already running"


class IdempotencyConflict(TaskError):
    error = "Idempotency-Key reused with a different request"


class TaskNotFound(TaskError):
    error = "no such task"


class TaskFinished(TaskError):
    error = "the task has already finished"


class IllegalTransition(RuntimeError):
    pass


@dataclass(frozen=True)
class ProgressReport:
    """A runner's report; None (and an empty message) leaves the record's value as it is."""

    phase: str | None = None
    progress: float | None = None          # 0..1 over the whole task
    message: str | None = None
    fields: Mapping[str, Any] = field(default_factory=dict)    # the kind's own record fields


@dataclass(frozen=True)
class Outcome:
    """What a runner that returned reports: whether it succeeded, the result to record, the kind's own
    record fields the result settles (None: unchanged), and why it did not succeed."""

    success: bool
    result: Mapping[str, Any]
    fields: Mapping[str, Any] = field(default_factory=dict)
    reason: str | None = None


class TaskFailure(Exception):
    """The task failed in `phase` (None: the current one) because of `reason`; the runner made the
    robot safe.  `error` is the record's short label of it."""

    def __init__(self, reason: str, phase: str | None = None, error: str = "task failed"):
        super().__init__(reason)
        self.reason, self.phase, self.error = reason, phase, error


R = TypeVar("R", bound=TaskRecord)
Runner = Callable[[R, Callable[[ProgressReport], None]], Awaitable[Outcome]]


def request_hash(kind: str, request: dict[str, Any]) -> str:
    canonical = json.dumps({"kind": kind, "request": _clean(request)}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


ABORT_PENDING = "e-stop (its reason did not arrive)"
ABORT_REASON_WAIT_S = 1.5


@dataclass(frozen=True)
class Aborted:
    """An e-stop: the task ends failed with `reason`.  `known` is set once the reason has arrived
    (None: it came with the abort)."""

    reason: str
    known: asyncio.Event | None = None


@dataclass(frozen=True)
class Shutdown:
    """The service stops: the task ends interrupted."""


@dataclass
class _Running:
    """The running task: its record and what the manager knows of it that is not recorded."""

    task: TaskRecord
    aio: asyncio.Task | None = None
    ending: Aborted | Shutdown | None = None     # how it ends once stopped (None: cancelled)
    cancel_sent: bool = False          # its asyncio task was cancelled (a cancel, an abort or the shutdown)


def _given(fields: Mapping[str, Any]) -> dict[str, Any]:
    """A report's or an outcome's record fields, JSON-safe, without those it leaves as they are (None)."""
    return {k: _clean(v) for k, v in fields.items() if v is not None}


def _own_fields(record: type[TaskRecord]) -> tuple[str, ...]:
    """The fields a kind adds to TaskRecord."""
    return tuple(k for k in record.model_fields if k not in TaskRecord.model_fields)


class TaskManager:
    """Runs motion tasks one at a time on the current asyncio loop and records them."""

    def __init__(self, store: RecordStore, recorder_factory: Callable[[TaskRecord], TaskRecorder | None] | None = None,
                 timeout_s: float = 600.0, progress_write_s: float = 1.0):
        self.store = store
        self.recorder_factory = recorder_factory
        self.timeout_s = timeout_s
        self.progress_write_s = progress_write_s
        self._running: _Running | None = None
        self._lock = threading.Lock()
        self._last_write = 0.0
        self.finished_counts: dict[str, int] = {}
        self._recorder: TaskRecorder | None = None      # the active task's: progress goes to its MCAP too

    @property
    def active(self) -> TaskRecord | None:
        """The running (or queued) task's record, live."""
        r = self._running
        return None if r is None else r.task

    # Start-up ------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Mark what a previous process left queued or running as interrupted."""
        ids = self.store.mark_interrupted("the service stopped while the task was running; the robot's state "
                                          "after that is unknown: check GET /joints before starting another task")
        if ids:
            log.warning("tasks interrupted by the last shutdown: %s", ", ".join(ids))
        return ids

    # Submitting ------------------------------------------------------------------------
    def submit(self, record: type[R], request: dict[str, Any], runner: Runner[R],
               idempotency_key: str | None = None) -> tuple[TaskRecord, bool]:
        """Start a task of `record`'s kind; returns (its record, created): with an Idempotency-Key used
        before, the task it started.  Call on the event loop's thread (no await between the busy check
        and the start, so two concurrent POSTs cannot both start)."""
        h = request_hash(record.KIND, request)
        if idempotency_key is not None:
            prev = self.store.by_idempotency_key(idempotency_key)
            if prev is not None:
                if prev.request_hash != h:
                    raise IdempotencyConflict(
                        f"Idempotency-Key {idempotency_key!r} was first used for task {prev.id} with another "
                        "request body; use a new key for a new request", task_id=prev.id)
                a = self.active
                return (a if a is not None and a.id == prev.id else prev), False
        if self._running is not None:
            a = self._running.task
            raise TaskBusy(f"task {a.id} ({a.kind}) is {a.status.value} (phase {a.phase or '-'}); wait for it to "
                           f"finish or cancel it with POST /tasks/{a.id}/cancel", task_id=a.id,
                           task_url=f"/tasks/{a.id}")
        task = record(id=uuid.uuid4().hex[:12], kind=record.KIND, status=TaskStatus.QUEUED, request=request,
                      idempotency_key=idempotency_key, request_hash=h, created_at=time.time())
        self.store.insert(task)
        run = self._running = _Running(task)
        run.aio = asyncio.get_running_loop().create_task(self._run(run, runner), name=f"task-{task.id}")
        run.aio.add_done_callback(lambda _f: self._finish_unstarted(run))
        return task, True

    def _finish_unstarted(self, run: _Running) -> None:
        """A task cancelled before its coroutine ever ran never reaches _run's handlers."""
        task = run.task
        if task.status.terminal:
            return
        if isinstance(run.ending, Shutdown):
            self._transition(task, TaskStatus.INTERRUPTED)
        elif isinstance(run.ending, Aborted):
            reason = run.ending.reason
            self._transition(task, TaskStatus.FAILED, message=reason, errors=[
                *task.errors, {"phase": None, "error": "aborted", "detail": reason, "at": time.time()}])
        else:
            self._transition(task, TaskStatus.CANCELLED, message=task.message or "cancelled")
        self._finished(run)

    def _finished(self, run: _Running) -> None:
        with self._lock:
            status = run.task.status.value
            self.finished_counts[status] = self.finished_counts.get(status, 0) + 1
            if self._running is run:
                self._running = None

    # Control ---------------------------------------------------------------------------
    def _cancel(self, run: _Running, why: str) -> None:
        # Once only: cancelling twice could interrupt the task's own clean-up.
        if not run.cancel_sent:
            run.cancel_sent = True
            if run.aio is not None:
                run.aio.cancel(why)

    def cancel(self, task_id: str, reason: str = "cancelled by the operator") -> dict[str, Any]:
        run = self._running
        # (a task that has ended but not yet let go of the runner, its clean-up still awaited, is finished:
        # GET /tasks/{id} already says so, and a second cancel must not be accepted for it)
        if run is not None and run.task.id == task_id and not run.task.status.terminal:
            if not run.cancel_sent:
                run.task.message = reason
                self._cancel(run, reason)
            return self.view(run.task)
        rec = self.store.get(task_id)
        if rec is None:
            raise TaskNotFound(f"task {task_id!r} does not exist; GET /tasks lists them")
        raise TaskFinished(f"task {task_id} is {rec.status.value}; nothing to cancel", task_id=task_id)

    def abort_pending(self) -> None:
        """An e-stop is on the bus and its reason still arriving (abort_active follows): should the task
        fail on its own meanwhile, the failure is the e-stop's, and its record waits (at most
        ABORT_REASON_WAIT_S) for the reason.  On the event loop's thread."""
        run = self._running
        if run is not None and run.ending is None:
            run.ending = Aborted(ABORT_PENDING, asyncio.Event())

    async def _final_abort_reason(self, run: _Running) -> None:
        ending = run.ending
        if isinstance(ending, Aborted) and ending.known is not None:
            try:
                await asyncio.wait_for(ending.known.wait(), ABORT_REASON_WAIT_S)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass

    def abort_active(self, reason: str) -> str | None:
        """Fail the running task (e-stop): it ends `failed` with `reason`, whatever else was asked of
        it before.  Returns its id."""
        run = self._running
        if run is None:
            return None
        before, run.ending = run.ending, Aborted(reason)
        if isinstance(before, Aborted) and before.known is not None:
            before.known.set()
        self._cancel(run, reason)
        return run.task.id

    async def wait_idle(self, timeout: float) -> bool:
        run = self._running
        aio = None if run is None else run.aio
        if aio is None or aio.done():
            return True
        done, _ = await asyncio.wait({aio}, timeout=timeout)
        return bool(done)

    async def shutdown(self, timeout: float = 10.0) -> None:
        """Stop the running task (the runner brings the robot to a safe state); it ends interrupted."""
        run = self._running
        if run is None:
            return
        if not run.cancel_sent:                # a cancel or an e-stop already under way keeps its outcome
            run.ending = Shutdown()
            self._cancel(run, "service shutting down")
        if not await self.wait_idle(timeout):
            log.error("task %s did not stop within %.0f s of the shutdown", run.task.id, timeout)

    # Reading ---------------------------------------------------------------------------
    def view(self, t: TaskRecord) -> dict[str, Any]:
        """The task as the API shows it (api/schemas.py: TaskView)."""
        with self._lock:             # the live record changes on the runner's reports
            d = t.model_dump(mode="json", exclude=set(t.PRIVATE_FIELDS))
        d["url"] = f"/tasks/{t.id}"
        d["recording_url"] = (f"/tasks/{t.id}/recording.mcap"
                              if (self.store.tasks_dir / t.id / MCAP_NAME).exists() else None)
        return d

    def get(self, task_id: str) -> dict[str, Any]:
        a = self.active
        if a is not None and a.id == task_id:
            return self.view(a)
        rec = self.store.get(task_id)
        if rec is None:
            raise TaskNotFound(f"task {task_id!r} does not exist; GET /tasks lists them")
        return self.view(rec)

    def list(self, limit: int = 50, status: str | None = None) -> list[dict[str, Any]]:
        a = self.active
        return [self.view(a if a is not None and r.id == a.id else r) for r in self.store.list(limit, status)]

    # Running ---------------------------------------------------------------------------
    def _transition(self, task: TaskRecord, to: TaskStatus, **fields: Any) -> None:
        with self._lock:
            if to not in TRANSITIONS[task.status]:
                raise IllegalTransition(f"task {task.id}: {task.status.value} -> {to.value}")
            task.status = to
            now = time.time()
            if to is TaskStatus.RUNNING:
                task.started_at = now
            if to.terminal:
                task.finished_at = now
                if task.phases and task.phases[-1].get("ended_at") is None:
                    task.phases[-1]["ended_at"] = now
            for k, v in fields.items():
                setattr(task, k, v)
            task.updated_at = now
            rec = task.model_dump(exclude={"id"})
        self.store.update(task.id, **rec)
        self._last_write = time.monotonic()

    def on_progress(self, task: TaskRecord, p: ProgressReport) -> None:
        """The runner's progress callback (thread-safe)."""
        now = time.time()
        rec = self._recorder
        if rec is not None:
            rec.progress({"phase": p.phase, "progress": p.progress, "message": p.message, **p.fields})
        with self._lock:
            phase_changed = p.phase is not None and p.phase != task.phase
            if phase_changed:
                if task.phases and task.phases[-1].get("ended_at") is None:
                    task.phases[-1]["ended_at"] = now
                task.phases.append({"phase": p.phase, "started_at": now, "ended_at": None, "message": p.message})
                task.phase = p.phase
            if p.progress is not None:
                task.progress = max(0.0, min(1.0, float(p.progress)))
            for k, v in _given(p.fields).items():
                setattr(task, k, v)
            if p.message:
                task.message = p.message
            task.updated_at = now
            due = phase_changed or time.monotonic() - self._last_write >= self.progress_write_s
            if due:
                fields = {k: getattr(task, k) for k in ("phase", "progress", "message", "phases", "updated_at",
                                                         *_own_fields(type(task)))}
        if due:
            self.store.update(task.id, **fields)
            self._last_write = time.monotonic()

    async def _run(self, run: _Running, runner: Runner) -> None:
        task = run.task
        recorder = None
        try:
            if self.recorder_factory is not None:
                try:
                    recorder = self.recorder_factory(task)
                except Exception as exc:     # records are wanted, but not worth refusing the task for
                    log.exception("task %s: no CAN log / telemetry", task.id)
                    task.errors.append({"phase": None, "error": "recording failed", "detail": str(exc),
                                        "at": time.time()})
            if recorder is not None:
                task.can_log = None if recorder.can_path is None else str(recorder.can_path)
                task.telemetry_file = None if recorder.telemetry_path is None else str(recorder.telemetry_path)
                self._recorder = recorder
            self._transition(task, TaskStatus.RUNNING)
            out = await asyncio.wait_for(runner(task, lambda p: self.on_progress(task, p)), self.timeout_s)
            res = _clean(dict(out.result))
            settled = _given(out.fields)
            if out.success:
                self._transition(task, TaskStatus.SUCCEEDED, result=res, progress=1.0, message="done", **settled)
            else:
                err = {"phase": task.phase, "error": "task did not succeed", "detail": out.reason or "see the result",
                       "at": time.time()}
                self._transition(task, TaskStatus.FAILED, result=res, errors=[*task.errors, err], **settled)
        except asyncio.CancelledError:
            await self._final_abort_reason(run)
            now = time.time()
            if isinstance(run.ending, Shutdown):
                err = {"phase": task.phase, "error": "interrupted", "detail": "the service was shut down while the "
                       "task ran; the robot was brought to a safe stop", "at": now}
                self._transition(task, TaskStatus.INTERRUPTED, errors=[*task.errors, err])
            elif isinstance(run.ending, Aborted):
                reason = run.ending.reason
                err = {"phase": task.phase, "error": "aborted", "detail": reason, "at": now}
                self._transition(task, TaskStatus.FAILED, errors=[*task.errors, err], message=reason)
            else:
                self._transition(task, TaskStatus.CANCELLED, message=task.message or "cancelled")
        except asyncio.TimeoutError:
            err = {"phase": task.phase, "error": "timed out",
                   "detail": f"the task took longer than {self.timeout_s:g} s (task_timeout_s)", "at": time.time()}
            self._transition(task, TaskStatus.FAILED, errors=[*task.errors, err])
        except Exception as exc:
            await self._final_abort_reason(run)
            failure = exc if isinstance(exc, TaskFailure) else None
            if failure is None:
                log.exception("task %s failed", task.id)
            if isinstance(run.ending, Aborted):
                # e-stopped: the runner may fail on its own before it sees the cancellation
                err = {"phase": (failure and failure.phase) or task.phase, "error": "aborted",
                       "detail": run.ending.reason, "cause": failure.reason if failure else str(exc), "at": time.time()}
            elif failure is not None:
                err = {"phase": failure.phase or task.phase, "error": failure.error, "detail": failure.reason,
                       "at": time.time()}
            else:
                err = {"phase": task.phase, "error": type(exc).__name__, "detail": str(exc) or repr(exc),
                       "at": time.time()}
            self._transition(task, TaskStatus.FAILED, errors=[*task.errors, err], message=err["detail"])
        finally:
            self._recorder = None
            if recorder is not None:
                ok = task.status is TaskStatus.SUCCEEDED
                why = None if ok else (task.errors[-1]["detail"] if task.errors else task.message)
                recorder.note(f"task {task.status.value}" + (f": {why}" if why else ""), "info" if ok else "error")
                try:
                    await asyncio.shield(asyncio.to_thread(recorder.stop))
                except asyncio.CancelledError:      # the task is ending anyway; the thread finishes the files
                    pass
                if recorder.error:
                    log.warning("task %s: %s", task.id, recorder.error)
            self._finished(run)
