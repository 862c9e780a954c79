"""Ending a motion task safely: the base stopped and every driven joint holding where it is."""
from __future__ import annotations

import asyncio

from mrr_hil.control.joint_modes import HostMode

_HOLDABLE = (HostMode.ACTIVE, HostMode.PASSIVE, HostMode.POST_ACTIVE)


async def hold_where_they_are(loop, reason: str, failed: str, timeout_s: float = 2.0) -> None:
    """Cancel the loop's controller, stop the base and switch every driven joint to POST_ACTIVE (a
    POST_ACTIVE one again: it then holds where it is now).  If holding cannot be had (refused, timed
    out, or the task cancelled meanwhile), the loop's own safe stop, with `failed` as its reason,
    brakes everything; a cancellation is passed on after it."""
    try:
        loop.cancel_controller(reason)
        loop.set_base_velocity(0.0, 0.0)
        snap = loop.snapshot()
        if snap.safe_stopped:
            return
        holdable = {j: HostMode.POST_ACTIVE for j, m in enumerate(snap.modes) if m in _HOLDABLE}
        if holdable:
            await asyncio.wait_for(asyncio.wrap_future(loop.switch_modes(holdable)), timeout_s)
    except BaseException as exc:
        loop.safe_stop(failed)
        if not isinstance(exc, Exception):
            raise
