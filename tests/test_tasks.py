"""The task state machine and manager, with stand-in runners (no robot)."""
from __future__ import annotations

import asyncio
from dataclasses import dataclass

import pytest

from mrr_hil.records import RecordStore
from mrr_hil.task_status import TERMINAL, TRANSITIONS, TaskStatus
from mrr_hil.tasks import IdempotencyConflict, IllegalTransition, Task, TaskBusy, TaskFinished, TaskManager, TaskNotFound


@dataclass
class P:                     # the sequence's Progress, as far as the manager cares
    phase: str
    progress: float
    door_angle_deg: float | None = None
    estimate: dict | None = None
    message: str = ""


class Boom(Exception):
    def __init__(self, phase, reason):
        super().__init__(reason)
        self.phase, self.reason = phase, reason


def run(coro):
    return asyncio.run(coro)


@pytest.fixture
def store(tmp_path):
    s = RecordStore(tmp_path)
    yield s
    s.close()


async def succeed(task, on_progress):
    for i, ph in enumerate(("prepare", "approach", "pull")):
        on_progress(P(ph, i / 3, door_angle_deg=10.0 * i, estimate={"radius_m": 0.8} if i else None))
        await asyncio.sleep(0.01)
    return {"success": True, "final_door_angle_deg": 90.0, "estimate": {"radius_m": 0.8}}


async def forever(task, on_progress):
    on_progress(P("approach", 0.1))
    try:
        await asyncio.sleep(60)
    except asyncio.CancelledError:
        on_progress(P("safe-stop", 0.1, message="robot made safe"))
        raise


async def fail(task, on_progress):
    on_progress(P("set-j2", 0.3))
    raise Boom("set-j2", "J2 not reached within 10 s")


def test_transition_table():
    assert TaskStatus.RUNNING in TRANSITIONS[TaskStatus.QUEUED]
    for s in TERMINAL:
        assert not TRANSITIONS[s] and s.terminal
    m = TaskManager.__new__(TaskManager)
    m.store, m._lock = None, __import__("threading").Lock()
    t = Task("x", "k", {}, status=TaskStatus.SUCCEEDED)
    with pytest.raises(IllegalTransition):
        m._transition(t, TaskStatus.RUNNING)


def test_success_records_phases_and_result(store):
    async def main():
        m = TaskManager(store)
        t, created = m.submit("open-door", {"side": "left"}, succeed)
        assert created and m.active is t
        with pytest.raises(TaskBusy) as e:
            m.submit("open-door", {"side": "right"}, succeed)
        assert t.id in e.value.detail and e.value.extra["task_id"] == t.id
        await m.wait_idle(5)
        return t.id
    tid = run(main())
    rec = store.get(tid)
    assert rec["status"] == "succeeded" and rec["progress"] == 1.0 and rec["door_angle_deg"] == 90.0
    assert [p["phase"] for p in rec["phases"]] == ["prepare", "approach", "pull"]
    assert all(p["ended_at"] is not None for p in rec["phases"])
    assert rec["estimate"] == {"radius_m": 0.8} and rec["result"]["success"] is True


def test_failure_keeps_phase_and_reason(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit("open-door", {}, fail)
        await m.wait_idle(5)
        return m.get(t.id)
    t = run(main())
    assert t["status"] == "failed"
    assert t["errors"][-1]["phase"] == "set-j2" and "10 s" in t["errors"][-1]["detail"]


def test_cancel_and_abort(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit("open-door", {}, forever)
        await asyncio.sleep(0.05)
        m.cancel(t.id)
        await m.wait_idle(5)
        with pytest.raises(TaskFinished):
            m.cancel(t.id)
        with pytest.raises(TaskNotFound):
            m.cancel("nope")
        t2, _ = m.submit("open-door", {}, forever)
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
        t, _ = m.submit("open-door", {}, forever)
        m.cancel(t.id)                    # before the event loop ran the task's first step
        await m.wait_idle(5)
        await asyncio.sleep(0)
        return m, t.id
    m, tid = run(main())
    assert store.get(tid)["status"] == "cancelled" and m.active is None


def test_idempotency(store):
    async def main():
        m = TaskManager(store)
        t, created = m.submit("open-door", {"side": "left", "target_angle_deg": 90.0}, forever, "key-1")
        again, created2 = m.submit("open-door", {"target_angle_deg": 90.0, "side": "left"}, forever, "key-1")
        assert created and not created2 and again["id"] == t.id
        with pytest.raises(IdempotencyConflict) as e:
            m.submit("open-door", {"side": "right"}, forever, "key-1")
        assert t.id in e.value.detail and e.value.extra["task_id"] == t.id
        m.cancel(t.id)
        await m.wait_idle(5)
        # after it ended, the same key still answers with the same (finished) task
        later, created3 = m.submit("open-door", {"side": "left", "target_angle_deg": 90.0}, forever, "key-1")
        assert not created3 and later["id"] == t.id and later["status"] == "cancelled"
    run(main())


def test_restart_marks_running_tasks_interrupted(tmp_path):
    s1 = RecordStore(tmp_path)
    t = Task("abc", "open-door", {"side": "left"}, status=TaskStatus.RUNNING, phase="pull")
    s1.insert(t.record())
    s1.insert(Task("old", "open-door", {}, status=TaskStatus.SUCCEEDED).record())
    # no close(): the process "died"
    s2 = RecordStore(tmp_path)
    m = TaskManager(s2)
    assert m.recover() == ["abc"]
    r = s2.get("abc")
    assert r["status"] == "interrupted" and r["errors"][-1]["phase"] == "pull" and r["finished_at"]
    assert s2.get("old")["status"] == "succeeded"
    assert m.recover() == []


def test_shutdown_stops_the_running_task_as_interrupted(store):
    async def main():
        m = TaskManager(store)
        t, _ = m.submit("open-door", {}, forever)
        await asyncio.sleep(0.05)
        await m.shutdown(timeout=5)
        return m, t.id
    m, tid = run(main())
    r = store.get(tid)
    assert r["status"] == "interrupted" and "shut down" in r["errors"][-1]["detail"] and m.active is None
