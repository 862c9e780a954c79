"""The fault table, run: every row of docs/faults.md as a short lockstep run with its fault inserted.

Each row is a fault (sim/faults.py) on a rig - the robot holding its start pose
through the control loop (`hold`), holding with J1 passive (`passive`), braked
by a safe stop (`brake`), driving its base (`drive`), or a whole opening
(`opening`) - and the reaction docs/faults.md decides for it.  `run_row(row)`
measures what happened: whether and how the host reacted, how many control
cycles after the fault began, how far the true joint moved, the bus counters,
and (with `record=True`) whether the CAN log the service would have written
reads back to its last frame.  tests/faults asserts each row's reaction;
bench/faults.py prints the table.

Lockstep through the in-process bus, the task on the loop's own event loop:
the same row gives the same figures in every run.
"""
from __future__ import annotations

import asyncio
import itertools
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from firmware_interface.bus import BusConfig
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.service.system import SimMode, System, SystemSettings

FAULT_AT_S = 0.3          # the rigs' fault starts here (simulated s; the hold is settled by then)
_channels = itertools.count()

Rig = Literal["hold", "passive", "brake", "drive", "opening"]


@dataclass(frozen=True)
class Row:
    name: str
    fault: dict[str, Any]            # a sim.faults.FaultSpec as data (at_s defaults to FAULT_AT_S)
    rig: Rig = "hold"
    after_s: float = 0.6             # simulated s the rig runs on after the fault starts
    reaction: str = "none"           # what the host should do: none | safe stop
    detector: str = ""               # the words the safe stop's reason must contain
    note: str = ""
    target_deg: float = 20.0         # opening rows: the door angle the task opens to


@dataclass
class RowResult:
    row: Row
    safe_stopped: bool
    reason: str | None
    latency_cycles: int | None       # host cycle of the reaction - the SYNC the fault began at
    fault_cycle: int | None
    joint_excursion_rad: float       # the target joint's largest true move from where it was at the fault
    bus: dict[str, int]
    host: dict[str, int]
    fault: dict[str, Any]
    odometry_drift_m: float | None = None
    odometry_travel_m: float | None = None
    task: dict[str, Any] | None = None
    log: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def reaction(self) -> str:
        return "safe stop" if self.safe_stopped else "none"


def _row(name: str, kind: str, target: str, **kw) -> Row:
    fault = {"kind": kind, "target": target}
    row_kw = {k: kw.pop(k) for k in list(kw) if k in ("rig", "after_s", "reaction", "detector", "note", "target_deg")}
    fault.update(kw)
    return Row(name, fault, **row_kw)


def _silent_rows() -> list[Row]:
    rows = []
    for frames in ("feedback", "all", "heartbeat"):
        for cycles in (1, 5, 20, None):
            dur = {"cycles": cycles} if cycles else {}
            label = f"{cycles} cycles" if cycles else "for good"
            if frames == "heartbeat":
                stop = cycles is None
                rows.append(_row(f"J2 silent ({frames}) {label}", "silent", "J2", frames=frames, **dur,
                                 after_s=0.8 if stop else 0.3, reaction="safe stop" if stop else "none",
                                 detector="heartbeat lost" if stop else ""))
            else:
                stop = cycles is None or cycles > 5
                rows.append(_row(f"J2 silent ({frames}) {label}", "silent", "J2", frames=frames, **dur,
                                 after_s=0.3, reaction="safe stop" if stop else "none",
                                 detector="feedback stale" if stop else ""))
    return rows


ROWS: tuple[Row, ...] = (
    *_silent_rows(),
    _row("J3 reboot (off 2 cycles)", "reboot", "J3", cycles=2, after_s=0.3, reaction="safe stop",
         detector="rebooted"),
    _row("J3 reboot (off 20 cycles)", "reboot", "J3", cycles=20, after_s=0.3, reaction="safe stop",
         detector="feedback stale"),
    _row("J2 commands lost 5 cycles", "commands_lost", "J2", cycles=5, after_s=0.3),
    _row("J2 commands lost for good", "commands_lost", "J2", after_s=0.3, reaction="safe stop",
         detector="WATCHDOG"),
    _row("J2 encoder glitch +2000 counts, 1 cycle", "encoder_glitch", "J2", counts=2000, cycles=1,
         after_s=0.3, reaction="safe stop", detector="encoder implausible"),
    _row("J2 encoder glitch +100 counts, for good", "encoder_glitch", "J2", counts=100, after_s=0.3,
         note="below the plausibility bound: the host's angle is 1.2 mrad off, the hold's PD torque for it "
              "is below J2's static friction"),
    _row("J1 torque bias +10 N m (J1 passive)", "torque_bias", "J1", bias_nm=10.0, rig="passive", after_s=1.0,
         note="not detected: the passive law reads the bias as a push from outside and feeds it forward "
              "(capped below J1's static friction, so J1 stays put at rest: a pull then feels it)"),
    _row("J1 no fault (J1 passive: the bias row's baseline)", "torque_bias", "J1", bias_nm=0.0, rig="passive",
         after_s=1.0),
    _row("J2 brake fails, then a safe stop", "brake_fails", "J2", rig="brake", after_s=0.8,
         reaction="safe stop", detector="brake failed"),
    _row("base wheel slip 20 %", "wheel_slip", "base", slip=0.2, rig="drive", after_s=1.2,
         note="not detected: odometry has no absolute reference"),
    _row("bus: 4 error frames per cycle, 100 cycles", "error_frames", "bus", per_cycle=4, cycles=100),
    _row("bus: flood of 12 bad frames per cycle, 100 cycles", "frame_flood", "bus", per_cycle=12, cycles=100),
    _row("bus down 3 cycles", "bus_down", "bus", cycles=3, after_s=0.3),
    _row("bus down 20 cycles", "bus_down", "bus", cycles=20, after_s=0.3, reaction="safe stop",
         detector="feedback stale"),
)

OPENING_ROWS: tuple[Row, ...] = (
    _row("opening: J1 silent for good at phase pull", "silent", "J1", at_phase="pull", rig="opening",
         reaction="safe stop", detector="feedback stale"),
    _row("opening: J3 reboot at door 10 deg", "reboot", "J3", cycles=2, at_door_deg=10.0, rig="opening",
         reaction="safe stop", detector="rebooted"),
    _row("opening: wheel slip 10 % from phase pull", "wheel_slip", "base", slip=0.1, at_phase="pull",
         rig="opening", note="not detected: the door ends off its target"),
    _row("opening: bus down 20 cycles at door 10 deg", "bus_down", "bus", cycles=20, at_door_deg=10.0,
         rig="opening", reaction="safe stop", detector="feedback stale"),
)


def row_named(name: str) -> Row:
    for r in (*ROWS, *OPENING_ROWS):
        if r.name == name:
            return r
    raise KeyError(name)


def _target_index(row: Row) -> int | None:
    t = row.fault["target"]
    return int(t[1]) - 1 if t.startswith("J") else None


def _system(row: Row, scenario=None) -> System:
    from sim.scenario import load_scenario
    fault = dict(row.fault)
    if row.rig != "opening" and not any(k in fault for k in ("at_s", "at_phase", "at_door_deg")):
        fault["at_s"] = FAULT_AT_S
    scenario = scenario or load_scenario()
    scenario = scenario.model_copy(update={"faults": (*scenario.faults, _spec(fault))})
    return System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=f"fault-row-{next(_channels)}")),
                  scenario=scenario)


def _spec(fault: dict[str, Any]):
    from sim.faults import parse_fault
    return parse_fault(fault)


async def _done(fut) -> Any:
    return await asyncio.wrap_future(fut)


async def _rig(system: System, row: Row) -> None:
    loop = system.loop
    owner = system.owner
    # As the task's prepare phase: feedback and a heartbeat from every node before any switch.
    await _done(loop.wait_until(lambda lp: max(lp.snapshot().feedback_age) < 3 and lp.base is not None and
                                all(j.status is not None for j in owner.joints) and owner.base.status is not None,
                                5.0, "feedback and heartbeats"))
    await _done(loop.switch_modes({j: HostMode.POST_ACTIVE for j in range(loop.n)}))
    if row.rig == "passive":
        await _done(loop.switch_modes({0: HostMode.PASSIVE}))
    now = loop.snapshot().time
    await _done(loop.after(max(0.0, FAULT_AT_S - now)))
    if row.rig == "brake":
        await _done(loop.after(0.1))
        loop.safe_stop("operator: stop")        # every joint to BRAKED: J2's brake does not engage
    elif row.rig == "drive":
        await _done(loop.set_base_velocity(0.1, 0.0))
        await _done(loop.after(row.after_s - 0.2))
        await _done(loop.set_base_velocity(0.0, 0.0))
    end = FAULT_AT_S + row.after_s
    await _done(loop.after(max(0.0, end - loop.snapshot().time)))


class _Probe:
    """Ground truth every SYNC: the target joint's true angle, the door, the base."""

    def __init__(self, system: System, joint: int | None):
        self.system, self.joint = system, joint
        self.q: list[float] = []
        self.tau: list[float] = []        # the host's command to that joint (lockstep: the same thread)
        self.door: list[float] = []
        self.base: list[tuple[float, float, float]] = []

    def __call__(self, plant) -> None:
        if self.joint is not None:
            self.q.append(float(plant.arm_configuration()[self.joint]))
            self.tau.append(float(self.system.loop.tau_cmd[self.joint]))
        self.door.append(float(plant.truth.door_angle))
        if self.system.phase == "idle":
            self.base.append(tuple(float(x) for x in plant.truth.base_pose_in_G()))


def run_row(row: Row, record: bool = False, scenario=None) -> RowResult:
    """Run one row in lockstep and measure it (see the module's doc)."""
    system = _system(row, scenario)
    joint = _target_index(row)
    probe = _Probe(system, joint)
    system.emulator.probes.append(probe)
    rec = recorder = None
    tmp = None
    if record:
        from mrr_hil.service.records import TaskRecorder
        tmp = tempfile.TemporaryDirectory(prefix="mrr-fault-row-")
        recorder = TaskRecorder(Path(tmp.name), lambda: {"cycle": system.loop.snapshot().cycle}).start(system.owner)
    task: dict[str, Any] | None = None
    try:
        if row.rig == "opening":
            task, rec = _run_opening(system, row)
        else:
            asyncio.run(system.run_with(_rig(system, row)))
    finally:
        system.stop()
        if recorder is not None:
            recorder.stop()
    try:
        return _measure(system, row, probe, task, rec, recorder)
    finally:
        if tmp is not None:
            tmp.cleanup()


def _run_opening(system: System, row: Row):
    from mrr_hil.service.open_door_command import Recording
    from mrr_hil.door.sequence import OpenDoorRequest, SequenceError, open_door
    rec = Recording()
    system.emulator.probes.append(rec.probe(system))
    req = OpenDoorRequest(target_angle_deg=row.target_deg)
    try:
        result = asyncio.run(system.run_with(open_door(system, req)))
        task = {"success": result.success, "message": result.message}
    except SequenceError as exc:
        task = {"success": False, "message": str(exc), "failed_phase": exc.phase}
    return task, rec


def _measure(system: System, row: Row, probe: _Probe, task, rec, recorder) -> RowResult:
    loop = system.loop
    period = loop.period
    joint = _target_index(row)
    faults = system.emulator.list_faults()
    f = faults[-1]
    fault_cycle = None if f["started_s"] is None else round(f["started_s"] / period) - 1
    stop_ev = next((e for e in loop.events() if e.kind == "safe_stop"), None)
    reason = loop.snapshot().safe_stop_reason
    # The loop's own exit ("control loop stopped") is not a reaction.
    reacted = stop_ev is not None and "control loop stopped" not in stop_ev.message
    latency = None
    if row.rig == "brake":
        # The brake fails when it is asked to engage: from the safe stop that asks it to the slip seen.
        slip = next((e for e in loop.events() if "brake failed" in e.message), None)
        reacted = slip is not None
        if slip is not None and stop_ev is not None:
            latency = slip.cycle - stop_ev.cycle
            stop_ev = slip
    elif reacted and fault_cycle is not None:
        latency = stop_ev.cycle - fault_cycle
    excursion = 0.0
    if probe.q and fault_cycle is not None:
        q0 = probe.q[min(fault_cycle, len(probe.q) - 1)]
        excursion = max(abs(q - q0) for q in probe.q[fault_cycle:]) if fault_cycle < len(probe.q) else 0.0
    c = system.owner.counters
    bus = {"error_frames": c.error_frames, "malformed": c.malformed, "unknown_ids": c.unknown_ids,
           "filtered": c.filtered, "tx_errors": c.tx_errors}
    host = {"feedback_jumps": loop.feedback_jumps, "brake_slips": loop.brake_slips,
            "dropped_out": loop.dropped_out, "loop_errors": loop.errors}
    out = RowResult(row, reacted, stop_ev.message.removeprefix("safe stop: ") if reacted else None,
                    latency, fault_cycle, excursion, bus, host, f)
    if row.rig == "drive" and probe.base and loop.base is not None:
        x0, y0, yaw0 = probe.base[0]
        x1, y1, _ = probe.base[-1]
        dx, dy = x1 - x0, y1 - y0
        along = math.cos(yaw0) * dx + math.sin(yaw0) * dy
        across = -math.sin(yaw0) * dx + math.cos(yaw0) * dy
        out.odometry_travel_m = math.hypot(dx, dy)
        out.odometry_drift_m = math.hypot(loop.base.x - along, loop.base.y - across)
    if task is not None:
        task = dict(task)
        if rec is not None:
            pull = [r for r, _, _ in rec.grasp.get("pull", [])]     # the phase the opening rows fault in
            task["peak_radial_n"] = max((abs(r) for r in pull), default=None)
        at = f["started_s"]
        k = None if at is None else min(len(probe.door) - 1, max(0, round(at / period) - 1))
        task["door_at_fault_deg"] = None if k is None else math.degrees(probe.door[k])
        task["door_final_deg"] = math.degrees(probe.door[-1]) if probe.door else None
        out.task = task
    if recorder is not None:
        out.log = _read_back(recorder)
    if joint is not None:
        late = probe.tau[-150:-50]        # the last 0.2 s before the rig's end (and the loop's exit)
        out.extra["tau_command_nm"] = sum(late) / len(late) if late else None
    if reason is not None and not reacted:
        out.extra["exit_reason"] = reason
    return out


def _read_back(recorder) -> dict[str, Any]:
    """The CAN log as written: every frame the recorder took, readable to the last one."""
    import can
    n = 0
    last = None
    with can.ASCReader(recorder.can_path) as reader:
        for msg in reader:
            n += 1
            last = msg
    return {"frames_written": recorder.frames, "frames_read": n, "intact": n == recorder.frames and n > 0,
            "last_id": None if last is None else last.arbitration_id}
