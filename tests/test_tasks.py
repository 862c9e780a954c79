"""The task state machine and manager, with stand-in runners (no robot)."""
from __future__ import annotations

import asyncio
from typing import Any, ClassVar

import pytest

from mrr_hil.service.records import RecordStore
from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.task_status import TERMINAL, TRANSITIONS, TaskStatus
from mrr_hil.service.tasks import (IdempotencyConflict, IllegalTransition, Outcome, ProgressReport as P, TaskBusy,
                           TaskFailure, TaskFinished, TaskManager, TaskNotFound)


class Opening(TaskRecord):   # a kind with fields of its own, as the door task's record has
    KIND: ClassVar[str] = "open-door"
    door_angle_deg: float | None = None
    estimate: dict[str, Any] | None = None


def door(angle=None, estimate=None):
    return {"door_angle_deg": angle, "estimate": estimate}


def run(coro):
    return asyncio.run(coro)


@pytest.fixture
def store(tmp_path):
    s = RecordStore(tmp_path, kinds=(Opening,))
    yield s
    s.close()


async def succeed(task, on_progress):
    for i, ph in enumerate(("prepare", "approach", "pull")):
        on_progress(P(ph, i / 3, "", door(10.0 * i, {"radius_m": 0.8} if i else None)))
        await asyncio.sleep(0.01)
    return Outcome(True, {"success": True}, door(90.0, {"radius_m": 0.8}))


async def forever(task, on_progress):
    on_progress(P("approach", 0.1))
    try:
        await asyncio.sleep(60)
    except asyncio.CancelledError:
        on_progress(P("safe-stop", 0.1, "robot made safe"))
        raise


async def fail(task, on_progress):
    on_progress(P("set-j2", 0.3))
    raise TaskFailure("J2 not reached within 10 s", phase="set-j2", error="sequence failed")


async def not_opened(task, on_progress):
    on_progress(P("pull", 0.8, fields=door(60.0)))
    return Outcome(False, {"success": False}, door(61.0), reason="door at 61.0 deg (stalled)")


async def bug(task, on_progress):
    on_progress(P("plan", 0.4))
    raise ZeroDivisionError("division by zero")


def test_transition_table():
    assert TaskStatus.RUNNING in TRANSITIONS[TaskStatus.QUEUED]
    for s in TERMINAL:
        assert not TRANSITIONS[s] and s.terminal
    m = TaskManager.__new__(TaskManager)
    m.store, m._lock = None, __import__("threading").Lock()
    t = TaskRecord(id="x", kind="k", request={}, status=TaskStatus.SUCCEEDED, created_at=0.0)
    with pytest.raises(IllegalTransition):
        m._transition(t, TaskStatus.RUNNING)


def test_success_records_phases_and_result(store):
    async def main():
        m = TaskManager(store)
        t, created = m.submit(Opening, {"side": "left"}, succeed)
        assert created and m.active is t and isinstance(t, Opening)
        with pytest.raises(TaskBusy) as e:
            m.submit(Opening, {"side": "right"}, succeed)
        assert t.id in e.value.detail and e.value.extra["task_id"] == t.id
        await m.wait_idle(5)
        return t.id
    tid = run(main())
    rec = store.get(tid)
    assert isinstance(rec, Opening)
    assert rec.status is TaskStatus.SUCCEEDED and rec.progress == 1.0 and rec.door_angle_deg == 90.0
    assert [p["phase"] for p in rec.phases] == ["prepare", "approach", "pull"]
    assert all(p["ended_at"] is not None for p in rec.phases)
    assert rec.estimate == {"radius_m": 0.8} and rec.result["success"] is True


def test_failure_keeps_phase_and_reason(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, fail)
        await m.wait_idle(5)
        return m.get(t.id)
    t = run(main())
    assert t["status"] == "failed" and t["message"] == "J2 not reached within 10 s"
    assert t["errors"][-1] == {"phase": "set-j2", "error": "sequence failed", "detail": "J2 not reached within 10 s",
                               "at": t["errors"][-1]["at"]}


def test_an_outcome_short_of_success_fails_the_task_and_keeps_its_fields(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, not_opened)
        await m.wait_idle(5)
        return m.get(t.id)
    t = run(main())
    assert t["status"] == "failed" and t["door_angle_deg"] == 61.0 and t["result"] == {"success": False}
    assert t["errors"][-1]["error"] == "task did not succeed" and "stalled" in t["errors"][-1]["detail"]


def test_an_unexpected_exception_fails_the_task_with_its_type(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, bug)
        await m.wait_idle(5)
        return m.get(t.id)
    t = run(main())
    assert t["status"] == "failed"
    assert t["errors"][-1]["error"] == "ZeroDivisionError" and t["errors"][-1]["phase"] == "plan"


def test_cancel_and_abort(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, forever)
        await asyncio.sleep(0.05)
        m.cancel(t.id)
        await m.wait_idle(5)
        with pytest.raises(TaskFinished):
            m.cancel(t.id)
        with pytest.raises(TaskNotFound):
            m.cancel("nope")
        t2, _ = m.submit(Opening, {}, forever)
        await asyncio.sleep(0.05)
        assert m.abort_active("e-stop: operator") == t2.id
        await m.wait_idle(5)
        return m.get(t.id), m.get(t2.id)
    a, b = run(main())
    assert a["status"] == "cancelled" and a["phases"][-1]["phase"] == "safe-stop"
    assert b["status"] == "failed" and b["errors"][-1]["detail"] == "e-stop: operator"


def test_cancel_before_the_runner_started(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, forever)
        m.cancel(t.id)                    # before the event loop ran the task's first step
        await m.wait_idle(5)
        await asyncio.sleep(0)
        return m, t.id
    m, tid = run(main())
    assert store.get(tid).status is TaskStatus.CANCELLED and m.active is None


def test_idempotency(store):
    async def main():
        m = TaskManager(store)
        t, created = m.submit(Opening, {"side": "left", "target_angle_deg": 90.0}, forever, "key-1")
        again, created2 = m.submit(Opening, {"target_angle_deg": 90.0, "side": "left"}, forever, "key-1")
        assert created and not created2 and again is t            # the live record, while it runs
        with pytest.raises(IdempotencyConflict) as e:
            m.submit(Opening, {"side": "right"}, forever, "key-1")
        assert t.id in e.value.detail and e.value.extra["task_id"] == t.id
        m.cancel(t.id)
        await m.wait_idle(5)
        # after it ended, the same key still answers with the same (finished) task
        later, created3 = m.submit(Opening, {"side": "left", "target_angle_deg": 90.0}, forever, "key-1")
        assert not created3 and later.id == t.id and later.status is TaskStatus.CANCELLED
    run(main())


def test_restart_marks_running_tasks_interrupted(tmp_path):
    s1 = RecordStore(tmp_path, kinds=(Opening,))
    s1.insert(Opening(id="abc", kind="open-door", request={"side": "left"}, status=TaskStatus.RUNNING, phase="pull",
                      created_at=1.0))
    s1.insert(Opening(id="old", kind="open-door", request={}, status=TaskStatus.SUCCEEDED, created_at=0.0))
    # no close(): the process "died"
    s2 = RecordStore(tmp_path, kinds=(Opening,))
    m = TaskManager(s2)
    assert m.recover() == ["abc"]
    r = s2.get("abc")
    assert r.status is TaskStatus.INTERRUPTED and r.errors[-1]["phase"] == "pull" and r.finished_at
    assert s2.get("old").status is TaskStatus.SUCCEEDED
    assert m.recover() == []


def test_shutdown_stops_the_running_task_as_interrupted(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, forever)
        await asyncio.sleep(0.05)
        await m.shutdown(timeout=5)
        return m, t.id
    m, tid = run(main())
    r = store.get(tid)
    assert r.status is TaskStatus.INTERRUPTED and "shut down" in r.errors[-1]["detail"] and m.active is None


def test_a_failure_while_an_e_stop_reason_arrives_is_the_e_stops(store):
    async def fails_when_stopped(task, on_progress):
        on_progress(P("pull", 0.5))
        await asyncio.sleep(0.1)             # the modules stop: the runner fails on its own
        raise TaskFailure("J1 stopped answering", phase="pull", error="sequence failed")

    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, fails_when_stopped)
        await asyncio.sleep(0.02)
        m.abort_pending()                    # the ESTOP frame is out, its reason still on its way
        await asyncio.sleep(0.2)
        assert m.active is t                 # the record waits for the reason
        m.abort_active("e-stop: person in the doorway")
        await m.wait_idle(5)
        return m.get(t.id)
    t = run(main())
    assert t["status"] == "failed" and t["message"] == "e-stop: person in the doorway"
    assert t["errors"][-1]["error"] == "aborted" and t["errors"][-1]["cause"] == "J1 stopped answering"


def test_a_shutdown_keeps_a_cancel_under_way(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit(Opening, {}, forever)
        await asyncio.sleep(0.05)
        m.cancel(t.id)
        await m.shutdown(timeout=5)
        return m.get(t.id)
    assert run(main())["status"] == "cancelled"


class _SlowRecorder:
    """A task recorder whose files take a while to close (recorder.stop() on a thread)."""
    can_path = telemetry_path = None
    error = None

    def note(self, text, level):
        pass

    def progress(self, fields):
        pass

    def stop(self):
        import time
        time.sleep(0.5)


def test_a_task_that_has_ended_is_not_cancelled_again_while_its_records_close(store):
    """GET says cancelled while the recorder still closes its files: a second cancel is refused (409 in
    the API), as for any finished task, not accepted for a task that has already ended."""
    async def main():
        m = TaskManager(store, recorder_factory=lambda task: _SlowRecorder())
        t, _ = m.submit(Opening, {}, forever)
        await asyncio.sleep(0.05)
        m.cancel(t.id)
        while m.get(t.id)["status"] != "cancelled":
            await asyncio.sleep(0.01)
        assert m.active is not None            # the records still closing
        with pytest.raises(TaskFinished):
            m.cancel(t.id)
        await m.wait_idle(5)
    run(main())
