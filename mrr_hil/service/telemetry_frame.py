"""One telemetry sample of the robot from the control loop's snapshot: what GET /telemetry streams, the
task's telemetry.jsonl holds and the MCAP's /telemetry channel carries."""
from __future__ import annotations

import time
from typing import Any

from mrr_hil.service.records import _clean
from mrr_hil.service.task_model import TaskRecord


def telemetry_frame(system: Any, task: TaskRecord | None = None) -> dict[str, Any]:
    """The loop's latest snapshot of `system` (mrr_hil.service.system.System) and `task`'s progress (its
    LIVE_FIELDS), or None."""
    snap = system.loop.snapshot()
    b = snap.base
    return _clean({
        "t": time.time(), "cycle": snap.cycle, "loop_time": snap.time,
        "joints": [{"id": i + 1, "mode": snap.modes[i].value, "q": snap.q[i], "qd": snap.qd[i],
                    "tau": snap.tau_measured[i], "tau_cmd": snap.tau_command[i]} for i in range(len(snap.q))],
        "base": None if b is None else {"x": b.x, "y": b.y, "yaw": b.yaw,
                                        "speed_cmd": snap.base_command.speed,
                                        "yaw_rate_cmd": snap.base_command.yaw_rate},
        "safe_stopped": snap.safe_stopped, "estop": system.estop_latched,
        "task": None if task is None else task.live(),
    })
