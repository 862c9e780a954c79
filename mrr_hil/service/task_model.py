"""A task's record, its fields declared once.

`TaskRecord` is what every task has, whatever its kind; a kind adds its own fields by subclassing it
(the open-door task's door angle and estimate: mrr_hil/service/door_task.py).  From these models come the
task the manager runs (mrr_hil/service/tasks.py), the record store's SQLite columns (mrr_hil/service/records.py) and
the API's view of a task (api/schemas.py's TaskView).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, Field

from mrr_hil.service.task_status import TaskStatus

__all__ = ["Column", "TaskRecord"]


@dataclass(frozen=True)
class Column:
    """A SQLite column constraint of a record field (Annotated metadata: pydantic ignores it)."""

    constraint: str


class TaskRecord(BaseModel):
    """A task of any kind: what it was asked, where it is, how it ended, and its files."""

    # The kind's name (`kind` of its records; request_hash covers it).  Set by each kind's subclass.
    KIND: ClassVar[str] = ""
    # What a telemetry sample carries of the running task (mrr_hil/service/telemetry_frame.py).
    LIVE_FIELDS: ClassVar[tuple[str, ...]] = ("id", "status", "phase", "progress")
    # Kept in the record store, never shown by the API.
    PRIVATE_FIELDS: ClassVar[frozenset[str]] = frozenset({"request_hash"})

    id: Annotated[str, Column("PRIMARY KEY")]
    kind: str
    status: TaskStatus
    phase: str | None = None
    progress: float = 0.0
    message: str | None = None
    request: dict[str, Any]
    result: dict[str, Any] | None = None
    errors: list[dict[str, Any]] = []       # {"phase", "error", "detail", "at"} each
    phases: list[dict[str, Any]] = []       # {"phase", "started_at", "ended_at", "message"} each
    idempotency_key: Annotated[str | None, Column("UNIQUE")] = None
    request_hash: str | None = None
    can_log: str | None = Field(None, description="the task's CAN log (python-can ASC/BLF; replay with "
                                "`python -m can.player`)")
    telemetry_file: str | None = Field(None, description="joint states sampled during the task (JSONL)")
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    updated_at: float = Field(default_factory=time.time)

    def live(self) -> dict[str, Any]:
        """The running task as a telemetry sample carries it."""
        return self.model_dump(mode="json", include=set(self.LIVE_FIELDS))
