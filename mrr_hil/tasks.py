"""Tasks: the state machine, one motion task at a time, idempotency, and their records.

    queued -> running -> succeeded | failed | cancelled
       \\         \\-> interrupted   (the service stopped or died while it ran; set at the next start)
        \\-> cancelled | failed | interrupted

Every status or phase change is committed to the record store at once; progress and door angle
are written at most every `progress_write_s` in between (and always with the next phase change).
A task runs as an asyncio task on the service's event loop; `runner(task, on_progress)` does the
work and returns a result dict (`success` False -> failed).  Cancelling cancels that asyncio task:
the runner brings the robot to a safe state and re-raises CancelledError.  An abort (e-stop) is a
cancellation that ends `failed` with the abort's reason.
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
from typing import Any, Awaitable, Callable

from mrr_hil.records import MCAP_NAME, RecordStore, TaskRecorder, _clean
from mrr_hil.task_status import TRANSITIONS, TaskStatus

log = logging.getLogger("mrr_hil.tasks")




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


Runner = Callable[["Task", Callable[[Any], None]], Awaitable[Any]]


def request_hash(kind: str, request: dict[str, Any]) -> str:
    canonical = json.dumps({"kind": kind, "request": _clean(request)}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


ABORT_PENDING = "e-stop (its reason did not arrive)"
ABORT_REASON_WAIT_S = 1.5


@dataclass
class Task:
    id: str
    kind: str
    request: dict[str, Any]
    status: TaskStatus = TaskStatus.QUEUED
    phase: str | None = None
    progress: float = 0.0
    door_angle_deg: float | None = None
    estimate: dict[str, Any] | None = None
    message: str | None = None
    result: dict[str, Any] | None = None
    errors: list[dict[str, Any]] = field(default_factory=list)
    phases: list[dict[str, Any]] = field(default_factory=list)
    idempotency_key: str | None = None
    request_hash: str | None = None
    can_log: str | None = None
    telemetry_file: str | None = None
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    updated_at: float = field(default_factory=time.time)
    # not recorded
    abort_reason: str | None = field(default=None, repr=False)
    cancel_requested: bool = field(default=False, repr=False)
    abort_reason_known: asyncio.Event | None = field(default=None, repr=False)

    def record(self) -> dict[str, Any]:
        return {k: (v.value if isinstance(v, TaskStatus) else v) for k, v in self.__dict__.items()
                if k not in ("abort_reason", "cancel_requested", "abort_reason_known")}


def _progress_fields(p: Any) -> dict[str, Any]:
    """The sequence's Progress (a dataclass or a dict) as plain fields."""
    get = p.get if isinstance(p, dict) else (lambda k, d=None: getattr(p, k, d))
    return {"phase": get("phase"), "progress": get("progress"), "door_angle_deg": get("door_angle_deg"),
            "estimate": get("estimate"), "message": get("message")}


def _result_dict(r: Any) -> dict[str, Any]:
    if r is None:
        return {}
    if isinstance(r, dict):
        return r
    if hasattr(r, "to_dict"):
        return r.to_dict()
    if hasattr(r, "model_dump"):
        return r.model_dump(mode="json")
    return {"value": repr(r)}


class TaskManager:
    """Runs motion tasks one at a time on the current asyncio loop and records them."""

    def __init__(self, store: RecordStore, recorder_factory: Callable[[Task], TaskRecorder | None] | None = None,
                 timeout_s: float = 600.0, progress_write_s: float = 1.0):
        self.store = store
        self.recorder_factory = recorder_factory
        self.timeout_s = timeout_s
        self.progress_write_s = progress_write_s
        self.active: Task | None = None
        self._aio: asyncio.Task | None = None
        self._lock = threading.Lock()
        self._last_write = 0.0
        self.finished_counts: dict[str, int] = {}
        self._recorder: TaskRecorder | None = None      # the active task's: progress goes to its MCAP too

    # Start-up ------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Mark what a previous process left queued or running as interrupted."""
        ids = self.store.mark_interrupted("the service stopped while the task was running; the robot's state "
                                          "after that is unknown: check GET /joints before starting another task")
        if ids:
            log.warning("tasks interrupted by the last shutdown: %s", ", ".join(ids))
        return ids

    # Submitting ------------------------------------------------------------------------
    def submit(self, kind: str, request: dict[str, Any], runner: Runner,
               idempotency_key: str | None = None) -> tuple[Task | dict[str, Any], bool]:
        """Start a task; returns (task, created).  Call on the event loop's thread (no await between
        the busy check and the start, so two concurrent POSTs cannot both start)."""
        h = request_hash(kind, request)
        if idempotency_key is not None:
            prev = self.store.by_idempotency_key(idempotency_key)
            if prev is not None:
                if prev["request_hash"] != h:
                    raise IdempotencyConflict(
                        f"Idempotency-Key {idempotency_key!r} was first used for task {prev['id']} with another "
                        "request body; use a new key for a new request", task_id=prev["id"])
                return (self.get(prev["id"]), False)
        if self.active is not None:
            a = self.active
            raise TaskBusy(f"task {a.id} ({a.kind}) is {a.status.value} (phase {a.phase or '-'}); wait for it to "
                           f"finish or cancel it with POST /tasks/{a.id}/cancel", task_id=a.id,
                           task_url=f"/tasks/{a.id}")
        task = Task(id=uuid.uuid4().hex[:12], kind=kind, request=request, idempotency_key=idempotency_key,
                    request_hash=h)
        self.store.insert(task.record())
        self.active = task
        self._aio = asyncio.get_running_loop().create_task(self._run(task, runner), name=f"task-{task.id}")
        self._aio.add_done_callback(lambda _f, t=task: self._finish_unstarted(t))
        return task, True

    def _finish_unstarted(self, task: Task) -> None:
        """A task cancelled before its coroutine ever ran never reaches _run's handlers."""
        if task.status.terminal:
            return
        reason = task.abort_reason
        if reason == "__shutdown__":
            self._transition(task, TaskStatus.INTERRUPTED)
        elif reason:
            self._transition(task, TaskStatus.FAILED, message=reason, errors=[
                *task.errors, {"phase": None, "error": "aborted", "detail": reason, "at": time.time()}])
        else:
            self._transition(task, TaskStatus.CANCELLED, message=task.message or "cancelled")
        with self._lock:
            self.finished_counts[task.status.value] = self.finished_counts.get(task.status.value, 0) + 1
            if self.active is task:
                self.active = None
                self._aio = None

    # Control ---------------------------------------------------------------------------
    def cancel(self, task_id: str, reason: str = "cancelled by the operator") -> dict[str, Any]:
        a = self.active
        if a is not None and a.id == task_id:
            if not a.cancel_requested:
                a.cancel_requested = True
                a.message = reason
                if self._aio is not None:
                    self._aio.cancel(reason)
            return self.view(a)
        rec = self.store.get(task_id)
        if rec is None:
            raise TaskNotFound(f"task {task_id!r} does not exist; GET /tasks lists them")
        raise TaskFinished(f"task {task_id} is {rec['status']}; nothing to cancel", task_id=task_id)

    def abort_pending(self) -> None:
        """An e-stop is on the bus and its reason still arriving (abort_active follows): should the task
        fail on its own meanwhile, the failure is the e-stop's, and its record waits (at most
        ABORT_REASON_WAIT_S) for the reason.  On the event loop's thread."""
        a = self.active
        if a is not None and not a.abort_reason:
            a.abort_reason = ABORT_PENDING
            a.abort_reason_known = asyncio.Event()

    async def _final_abort_reason(self, task: Task) -> None:
        ev = task.abort_reason_known
        if task.abort_reason == ABORT_PENDING and ev is not None:
            try:
                await asyncio.wait_for(ev.wait(), ABORT_REASON_WAIT_S)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass

    def abort_active(self, reason: str) -> str | None:
        """Fail the running task (e-stop): it ends `failed` with `reason`.  Returns its id."""
        a = self.active
        if a is None:
            return None
        a.abort_reason = reason
        if a.abort_reason_known is not None:
            a.abort_reason_known.set()
        if not a.cancel_requested:          # cancelling twice could interrupt the task's own clean-up
            a.cancel_requested = True
            if self._aio is not None:
                self._aio.cancel(reason)
        return a.id

    async def wait_idle(self, timeout: float) -> bool:
        aio = self._aio
        if aio is None or aio.done():
            return True
        done, _ = await asyncio.wait({aio}, timeout=timeout)
        return bool(done)

    async def shutdown(self, timeout: float = 10.0) -> None:
        """Stop the running task (the runner brings the robot to a safe state); it ends interrupted."""
        a = self.active
        if a is None:
            return
        if not a.cancel_requested:                # a cancel or an e-stop already under way keeps its outcome
            a.abort_reason = "__shutdown__"
            a.cancel_requested = True
            if self._aio is not None:
                self._aio.cancel("service shutting down")
        if not await self.wait_idle(timeout):
            log.error("task %s did not stop within %.0f s of the shutdown", a.id, timeout)

    # Reading ---------------------------------------------------------------------------
    def view(self, t: Task | dict[str, Any]) -> dict[str, Any]:
        d = t.record() if isinstance(t, Task) else dict(t)
        d.pop("request_hash", None)
        d["url"] = f"/tasks/{d['id']}"
        d["recording_url"] = (f"/tasks/{d['id']}/recording.mcap"
                              if (self.store.tasks_dir / d["id"] / MCAP_NAME).exists() else None)
        return d

    def get(self, task_id: str) -> dict[str, Any]:
        a = self.active
        if a is not None and a.id == task_id:
            with self._lock:
                return self.view(a)
        rec = self.store.get(task_id)
        if rec is None:
            raise TaskNotFound(f"task {task_id!r} does not exist; GET /tasks lists them")
        return self.view(rec)

    def list(self, limit: int = 50, status: str | None = None) -> list[dict[str, Any]]:
        out = [self.view(r) for r in self.store.list(limit, status)]
        a = self.active
        if a is not None:
            with self._lock:
                live = self.view(a)
            out = [live if r["id"] == a.id else r for r in out]
        return out

    # Running ---------------------------------------------------------------------------
    def _transition(self, task: Task, to: TaskStatus, **fields: Any) -> None:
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
            rec = task.record()
        rec.pop("id")
        self.store.update(task.id, **rec)
        self._last_write = time.monotonic()

    def on_progress(self, task: Task, p: Any) -> None:
        """The runner's progress callback (thread-safe)."""
        f = _progress_fields(p)
        now = time.time()
        rec = self._recorder
        if rec is not None:
            rec.progress(f)
        with self._lock:
            phase_changed = f["phase"] is not None and f["phase"] != task.phase
            if phase_changed:
                if task.phases and task.phases[-1].get("ended_at") is None:
                    task.phases[-1]["ended_at"] = now
                task.phases.append({"phase": f["phase"], "started_at": now, "ended_at": None,
                                    "message": f["message"]})
                task.phase = f["phase"]
            if f["progress"] is not None:
                task.progress = max(0.0, min(1.0, float(f["progress"])))
            if f["door_angle_deg"] is not None:
                task.door_angle_deg = float(f["door_angle_deg"])
            if f["estimate"] is not None:
                task.estimate = _clean(f["estimate"])
            if f["message"]:
                task.message = f["message"]
            task.updated_at = now
            due = phase_changed or time.monotonic() - self._last_write >= self.progress_write_s
            if due:
                fields = {k: getattr(task, k) for k in ("phase", "progress", "door_angle_deg", "estimate",
                                                         "message", "phases", "updated_at")}
        if due:
            self.store.update(task.id, **fields)
            self._last_write = time.monotonic()

    async def _run(self, task: Task, runner: Runner) -> None:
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
            result = await asyncio.wait_for(runner(task, lambda p: self.on_progress(task, p)), self.timeout_s)
            res = _clean(_result_dict(result))
            ok = bool(res.get("success", True))
            est = res.get("estimate") or task.estimate
            angle = res.get("final_door_angle_deg", task.door_angle_deg)
            if ok:
                self._transition(task, TaskStatus.SUCCEEDED, result=res, estimate=est, door_angle_deg=angle,
                                 progress=1.0, message="done")
            else:
                err = {"phase": task.phase, "error": "task did not succeed",
                       "detail": res.get("message") or res.get("reason") or "see the result", "at": time.time()}
                self._transition(task, TaskStatus.FAILED, result=res, estimate=est, door_angle_deg=angle,
                                 errors=[*task.errors, err])
        except asyncio.CancelledError:
            await self._final_abort_reason(task)
            now = time.time()
            if task.abort_reason == "__shutdown__":
                err = {"phase": task.phase, "error": "interrupted", "detail": "the service was shut down while the "
                       "task ran; the robot was brought to a safe stop", "at": now}
                self._transition(task, TaskStatus.INTERRUPTED, errors=[*task.errors, err])
            elif task.abort_reason:
                err = {"phase": task.phase, "error": "aborted", "detail": task.abort_reason, "at": now}
                self._transition(task, TaskStatus.FAILED, errors=[*task.errors, err], message=task.abort_reason)
            else:
                self._transition(task, TaskStatus.CANCELLED, message=task.message or "cancelled")
        except asyncio.TimeoutError:
            err = {"phase": task.phase, "error": "timed out",
                   "detail": f"the task took longer than {self.timeout_s:g} s (task_timeout_s)", "at": time.time()}
            self._transition(task, TaskStatus.FAILED, errors=[*task.errors, err])
        except Exception as exc:
            await self._final_abort_reason(task)
            if task.abort_reason and task.abort_reason != "__shutdown__":
                # e-stopped: the sequence may fail on its own before it sees the cancellation
                err = {"phase": getattr(exc, "phase", task.phase), "error": "aborted", "detail": task.abort_reason,
                       "cause": getattr(exc, "reason", str(exc)), "at": time.time()}
            else:
                err = {"phase": getattr(exc, "phase", None) or task.phase,
                       "error": type(exc).__name__ if not hasattr(exc, "reason") else "sequence failed",
                       "detail": getattr(exc, "reason", None) or str(exc) or repr(exc), "at": time.time()}
            if not hasattr(exc, "reason"):
                log.exception("task %s failed", task.id)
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
            with self._lock:
                self.finished_counts[task.status.value] = self.finished_counts.get(task.status.value, 0) + 1
                if self.active is task:
                    self.active = None
                    self._aio = None
