"""The open-door task as the task manager runs it: its record's own fields, its reports and its outcome.

The sequence (mrr_hil/door/sequence.py) knows nothing of tasks; this is where its Progress, its result
and its SequenceError become the manager's ProgressReport, Outcome and TaskFailure.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, ClassVar

from pydantic import Field

from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.tasks import Outcome, ProgressReport, TaskFailure

if TYPE_CHECKING:       # the sequence (scipy and all) is imported when a task runs, not with the service
    from mrr_hil.door.sequence import OpenDoorResult, Progress

__all__ = ["OpenDoorRecord", "outcome", "progress_report", "run_open_door"]


class OpenDoorRecord(TaskRecord):
    """An open-door task: the generic record and what the door task adds to it."""

    KIND: ClassVar[str] = "open-door"
    LIVE_FIELDS: ClassVar[tuple[str, ...]] = (*TaskRecord.LIVE_FIELDS, "door_angle_deg")

    door_angle_deg: float | None = Field(None, description="the door's angle as the host believes it (deg)")
    estimate: dict[str, Any] | None = Field(None, description="the door's estimate (radius, base position, knob "
                                            "height, ...), once the task has made it")


def progress_report(p: Progress) -> ProgressReport:
    return ProgressReport(p.phase, p.progress, p.message,
                          {"door_angle_deg": p.door_angle_deg, "estimate": p.estimate})


def outcome(r: OpenDoorResult) -> Outcome:
    return Outcome(r.success, r.to_dict(), {"door_angle_deg": r.final_door_angle_deg, "estimate": r.estimate or None},
                   reason=r.message or None)


async def run_open_door(system: Any, task: OpenDoorRecord, report: Callable[[ProgressReport], None]) -> Outcome:
    """The task's runner: the sequence on `system` with the task's request."""
    from mrr_hil.door.sequence import OpenDoorRequest, SequenceError, open_door
    req = OpenDoorRequest.model_validate(task.request)
    try:
        result = await open_door(system, req, lambda p: report(progress_report(p)))
    except SequenceError as exc:
        raise TaskFailure(exc.reason, phase=exc.phase, error="sequence failed") from exc
    return outcome(result)
