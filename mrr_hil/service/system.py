"""The whole host on one bus: bus owner, hardware interface, control loop, and
(optionally) the emulated robot in the same process.

    sim="realtime": the emulated robot in a process of its own (sim.robot_process), pacing
                    itself by the wall clock, over vcan0 where it is up, else over the
                    Unix-domain datagram bus (firmware_interface.unix_datagram_bus); the
                    host's bus is the same transport; the loop paced in real time.
    sim="lockstep": the emulated robot advances one period per SYNC; the loop
                    runs free, as fast as the plant answers (tests, sweeps).  On the
                    default (virtual) bus the robot answers on the host's own thread
                    through an in-process bus (firmware_interface.inprocess_bus), and
                    `run_with(task)` runs the loop and the task on one event loop:
                    the same scenario and seed give the same result, to the last digit.
    sim="none":     whatever is on the bus: `mrr-hil sim` elsewhere, or the robot.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import itertools
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Awaitable, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from firmware_interface.bus import BusConfig, BusOwner, make_bus
from firmware_interface.codec import Codec
from mrr_hil.control.can_hardware import CanHardware
from mrr_hil.control.config import ControlConfig, LoopConfig
from mrr_hil.control.control_loop import ControlLoop
from mrr_hil.control.joint_drivers import driver_factories, robot_bus_load
from mrr_hil.robot.robot_description import RobotDescription, load_robot
from mrr_hil.service.settings import ServiceSettings, SimMode, field_of      # SimMode: still importable from here

T = TypeVar("T")

BASE_DIVIDER = 10   # the base is commanded and reports every 10th cycle ...
BASE_WATCHDOG_S = 0.1  # ... unless that would starve its command watchdog


def base_divider(rate_hz: float) -> int:
    """Every how many cycles the base is commanded: at most 10, and at least 4 commands per watchdog period."""
    return max(1, min(BASE_DIVIDER, int(rate_hz * BASE_WATCHDOG_S / 4)))


@dataclass(frozen=True)
class EstopStamp:
    """When the ESTOP frame was handed to the bus (its send returned): time.monotonic() (CLOCK_MONOTONIC,
    comparable across processes on this host) and time.time(); None if the send failed."""

    sent_monotonic: float | None
    sent_wall: float | None
    latched_now: bool           # False: the e-stop was already latched (a repeat)


def vcan0_up() -> bool:
    try:
        return int(Path("/sys/class/net/vcan0/flags").read_text(), 16) & 0x1 == 1   # IFF_UP
    except (OSError, ValueError):
        return False


_robot_channels = itertools.count()


def _split_cpus(robot_cpus: list[int] | None, pin: bool) -> tuple[list[int] | None, set[int] | None]:
    """(the robot process' CPUs, the loop thread's CPUs): apart where there are two or more CPUs."""
    try:
        mine = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return robot_cpus, None
    if robot_cpus is None:
        if not pin or len(mine) < 2:
            return None, None
        robot_cpus = [mine[-1]]
    rest = set(mine) - set(robot_cpus)
    return list(robot_cpus), (rest or None)


def robot_bus_config(bus: BusConfig, transport: str = "auto") -> BusConfig:
    """The bus between the host and the robot's own process: python-can's virtual bus cannot leave the
    process, so it becomes vcan0 (where it is up) or a private Unix-domain datagram channel; any other
    interface (socketcan, unixdgram, ...) already crosses processes and is kept."""
    if bus.interface != "virtual":
        return bus
    if transport == "vcan" or (transport == "auto" and vcan0_up()):
        return bus.model_copy(update={"interface": "socketcan", "channel": "vcan0"})
    from firmware_interface.unix_datagram_bus import INTERFACE_NAME
    channel = f"{bus.channel}-{os.getpid()}-{next(_robot_channels)}"
    return bus.model_copy(update={"interface": INTERFACE_NAME, "channel": channel})


class NoSimulator(RuntimeError):
    """Asked of the emulated robot while the robot is real (sim none)."""


class SystemSettings(BaseModel):
    """What System is built from.  The settings it shares with the service are ServiceSettings' fields
    (mrr_hil.service.settings: default, bounds, description, declared there once), the bus' are BusConfig's; the
    rest are the runtime's own, not service options.  `mrr-hil serve` builds it with
    ServiceSettings.system_settings(); tests, open-door and sweeps build it directly."""

    model_config = ConfigDict(extra="forbid")

    bus: BusConfig = Field(default_factory=BusConfig)
    sim: SimMode = field_of(ServiceSettings, "sim")
    scenario: Path | None = field_of(ServiceSettings, "scenario")
    robot: Path | None = field_of(ServiceSettings, "robot")
    rate_hz: float = field_of(ServiceSettings, "rate_hz")
    watchdog_s: float = Field(0.05, gt=0, le=10, description="the modules' command watchdog")
    liveness_timeout_s: float = Field(0.5, gt=0, le=60, description="heartbeat age after which a node is dead")
    control: ControlConfig | None = Field(None, description="gains and limits (default: mrr_hil.control.config defaults)")
    host_clock: Literal["auto", "realtime", "lockstep"] = Field(
        "auto", description="lockstep: send a SYNC and wait for the robot's answer every cycle (for a "
                            "`mrr-hil sim --clock lockstep` elsewhere); auto: lockstep iff sim=lockstep")
    feedback_timeout_s: float = Field(0.25, gt=0, le=60, description="lockstep: wall time to wait for feedback")
    # Off unless asked for, unlike the service's 50: a System built directly (tests, scripts) keeps normal
    # scheduling; SCHED_FIFO is the service's choice, not the runtime's.  Its bounds are the service's.
    realtime_priority: int | None = field_of(ServiceSettings, "realtime_priority", default=None)
    cpu_latency_us: int | None = field_of(ServiceSettings, "cpu_latency_us", default=None)
    robot_transport: Literal["auto", "vcan", "unix"] = Field(
        "auto", description="sim=realtime with an in-process bus (virtual): the bus between the host and the "
                            "robot's process; auto: vcan0 where it is up, else the Unix-domain datagram bus")
    robot_cpus: list[int] | None = Field(None, description="sim=realtime: CPUs the robot's process is pinned to "
                                         "(default: the last CPU, the loop's thread on the others, where there "
                                         "are two or more and pin_robot)")
    pin_robot: bool = Field(True, description="sim=realtime: keep the robot's process and the loop's thread on "
                                              "different CPUs (two SCHED_FIFO threads on one CPU trip the "
                                              "kernel's RT throttling, which stalls both for tens of ms)")


class System:
    """Everything the service drives, built from settings; start() and stop() it."""

    def __init__(self, settings: SystemSettings | None = None, robot: RobotDescription | None = None,
                 scenario: Any = None):
        self.settings = s = settings or SystemSettings()
        self.robot = robot or load_robot(s.robot)
        # Refused here, before anything opens, if the bus cannot carry the cycle.
        self.base_divider = base_divider(s.rate_hz)
        # The project's codec knows the nodes of the modules that speak its protocol; the others' frames
        # are their drivers' (mrr_hil.control.joint_drivers), and so is their share of the bus.
        self.codec = Codec(joint_nodes=self.robot.mrr_node_ids, base_node=self.robot.base_node_id, fd=s.bus.fd)
        self.bus_load = robot_bus_load(s.bus, s.rate_hz, self.robot, self.base_divider)
        self.plant = None
        self.emulator = None
        self.scenario = None
        self.robot_process = None
        self._loop_cpus: set[int] | None = None
        self._buses = []
        lockstep = s.sim is SimMode.LOCKSTEP if s.host_clock == "auto" else s.host_clock == "lockstep"
        self._lockstep = lockstep
        # Lockstep with the robot in this process: no thread hand-off per cycle (see the docstring).
        self._inprocess = lockstep and s.sim is SimMode.LOCKSTEP and s.bus.interface == "virtual"
        if s.sim is SimMode.REALTIME:
            s = self._prepare_robot_process(scenario)      # replaces settings.bus by the cross-process one
        elif s.sim is not SimMode.NONE:
            self._build_sim(scenario)
        host_bus = self._open_bus()
        self._buses.append(host_bus)
        self.owner = BusOwner(host_bus, self.codec, liveness_timeout=s.liveness_timeout_s,
                              drivers=driver_factories(self.robot, s.control, s.rate_hz))
        period = 1.0 / s.rate_hz
        # In-process, the robot has answered a SYNC before `send` returns: waiting for a module that did
        # not answer (a fault) would only cost wall time, 0.25 s a cycle.
        self.hardware = CanHardware(self.owner, period, lockstep=lockstep, base_divider=self.base_divider,
                                    feedback_timeout=0.0 if self._inprocess else s.feedback_timeout_s)
        base_cfg = s.control or ControlConfig()
        loop_update: dict[str, Any] = {"rate_hz": s.rate_hz, "pacing": "free" if lockstep else "realtime"}
        if s.realtime_priority is not None and not lockstep:
            # (a free-running lockstep loop at SCHED_FIFO would take a whole core from everything else)
            loop_update["realtime_priority"] = s.realtime_priority
        if s.cpu_latency_us is not None and not lockstep:
            loop_update["cpu_latency_us"] = s.cpu_latency_us
        # (sim=realtime: the robot is its own process, as separate as real modules: the real robot's
        # staleness limits hold for it too.)
        loop_cfg = base_cfg.loop.model_copy(update=loop_update)
        cfg = base_cfg.model_copy(update={"loop": loop_cfg})
        self.loop = ControlLoop(self.hardware, self.robot, cfg)
        self.estop_latched = False
        self.estop_reason: str | None = None
        self._estop_lock = threading.Lock()
        self.started_at: float | None = None
        self._forward_phase = any(f.at_phase for f in getattr(self.scenario, "faults", ()))
        self.phase = "idle"     # the running task's phase, for probes and telemetry

    # The task's phase: also told to the emulated robot, for faults scheduled at a phase.
    @property
    def phase(self) -> str:
        return self._phase

    @phase.setter
    def phase(self, value: str) -> None:
        self._phase = value
        if self.emulator is not None:
            self.emulator.set_phase(value)
        elif self.robot_process is not None and self._forward_phase and self.robot_process.alive:
            self.robot_process.request(("set_phase", value))

    # Faults in the emulated robot (sim/faults.py) ---------------------------------------
    def _no_simulator(self) -> None:
        if self.emulator is None and self.robot_process is None:
            raise NoSimulator("the robot is real (sim none): there is no emulated robot to insert faults in")

    def add_fault(self, spec: Any) -> dict[str, Any]:
        """Schedule a fault in the emulated robot; its listing entry.  NoSimulator with a real robot,
        sim.faults.FaultError if the spec is invalid."""
        from sim.faults import check_fits, parse_fault
        self._no_simulator()
        spec = parse_fault(spec)
        check_fits(spec, self.robot)        # here too: the robot's own process would answer with a RuntimeError
        if spec.at_phase is not None:
            self._forward_phase = True
        if self.emulator is not None:
            fid = self.emulator.add_fault(spec)
        else:
            fid = self.robot_process.request(("add_fault", spec.model_dump(mode="json")))
        return next((f for f in self.list_faults() if f["id"] == fid), {"id": fid, "state": "scheduled"})

    def list_faults(self) -> list[dict[str, Any]]:
        self._no_simulator()
        if self.emulator is not None:
            return self.emulator.list_faults()
        return self.robot_process.request(("list_faults", None))

    def remove_fault(self, fault_id: str) -> bool:
        self._no_simulator()
        if self.emulator is not None:
            return self.emulator.remove_fault(fault_id)
        return bool(self.robot_process.request(("remove_fault", fault_id)))

    def _build_sim(self, scenario) -> None:
        from sim.emulator import Clock, Emulator
        from sim.plant import Plant
        from sim.scenario import load_scenario
        s = self.settings
        self.scenario = scenario if scenario is not None else load_scenario(s.scenario)
        self.plant = Plant(self.robot, self.scenario)
        sim_bus = self._open_bus()
        self._buses.append(sim_bus)
        clock = Clock.LOCKSTEP if s.sim is SimMode.LOCKSTEP else Clock.REALTIME
        self.emulator = Emulator(sim_bus, self.codec, self.robot, self.plant, clock,
                                 watchdog_timeout=s.watchdog_s, base_feedback_divider=self.base_divider,
                                 faults=self.scenario.faults)

    def _open_bus(self):
        if self._inprocess:
            from firmware_interface.inprocess_bus import InProcessBus
            return InProcessBus(self.settings.bus.channel, fd=self.settings.bus.fd)
        return make_bus(self.settings.bus)

    # The emulated robot in real time: its own process (sim.robot_process) --------------
    def _prepare_robot_process(self, scenario) -> SystemSettings:
        from sim.robot_process import RobotProcess
        from sim.scenario import load_scenario
        s = self.settings
        self.scenario = scenario if scenario is not None else load_scenario(s.scenario)
        bus = robot_bus_config(s.bus, s.robot_transport)
        self.settings = s = s.model_copy(update={"bus": bus})
        prio = None if s.realtime_priority is None else s.realtime_priority - 10
        robot_cpus, self._loop_cpus = _split_cpus(s.robot_cpus, s.pin_robot)
        self.robot_process = RobotProcess(bus, self.robot, self.scenario, watchdog_s=s.watchdog_s,
                                          base_divider=self.base_divider, realtime_priority=prio,
                                          cpus=robot_cpus)
        return s

    def _pin_loop_thread(self) -> None:
        tid = getattr(getattr(self.loop, "_thread", None), "native_id", None)
        if tid and self._loop_cpus:
            try:
                os.sched_setaffinity(tid, self._loop_cpus)
            except (AttributeError, OSError):
                pass

    def robot_status(self) -> dict[str, Any] | None:
        """sim=realtime: the robot process' ground truth and figures (door angle, lag); None otherwise."""
        rp = self.robot_process
        if rp is None:
            return None
        try:
            return {"pid": rp.pid, "alive": rp.alive, **rp.truth()}
        except Exception as exc:   # reported, not raised: a probe of a simulator
            return {"pid": rp.pid, "alive": rp.alive, "error": str(exc)}

    @property
    def lockstep(self) -> bool:
        return self._lockstep

    def _start_robot(self) -> None:
        if self.robot_process is not None:
            from sim.robot_process import RemotePlant
            self.robot_process.start()         # returns once its nodes are on the bus
            self.plant = RemotePlant(self.robot_process)
        if self.emulator is not None and not self.emulator.attach():
            # Below the loop, above everything else: its feedback is what the loop waits for.
            prio = self.settings.realtime_priority
            prio = None if prio is None or self.settings.sim is not SimMode.REALTIME else prio - 10
            self.emulator.start(realtime_priority=prio)
        # Modules that need configuring before the first cycle (CiA 402 drives: SDO, PDO mapping, NMT start),
        # here, before the loop's thread exists: a drive that refuses it stops the start with its reason.
        self.owner.start_drivers()

    async def run_with(self, main: Awaitable[T]) -> T:
        """Run the control loop on the current event loop, one cycle per turn of it, while `main`
        (the task) runs there too; stop the loop (it brakes every joint) when `main` ends.

        In lockstep this is what makes a run deterministic: the task's requests reach the loop in
        loop time, not in a race with another thread.  Use instead of start()/stop()."""
        if not self._lockstep:
            raise RuntimeError("run_with() is for lockstep (a real-time loop has its own thread)")
        self._start_robot()
        self.started_at = time.time()
        # Everything built so far (models, plant, tables) lives as long as the run: out of the
        # collector's sight, a full collection costs microseconds instead of milliseconds.
        gc.collect()
        gc.freeze()
        cycles = asyncio.ensure_future(self.loop.run())
        try:
            return await main
        finally:
            self.loop.request_stop()
            await cycles
            self._stop_robot()
            gc.unfreeze()

    def start(self) -> "System":
        self._start_robot()
        self.loop.start()
        if self.robot_process is not None:
            self._pin_loop_thread()
        self.started_at = time.time()
        return self

    def stop(self) -> None:
        """Stop the loop (its last cycle brakes every joint and stops the base), then the robot."""
        self.loop.stop()
        self._stop_robot()

    def _stop_robot(self) -> None:
        if self.emulator is not None:
            self.emulator.stop()
        if self.robot_process is not None:
            self.robot_process.stop()
        for b in self._buses:
            try:
                b.shutdown()
            except Exception:   # shutting down; the bus may already be gone
                pass
        self._buses.clear()

    # E-stop: straight onto the bus from the caller's thread (under the bus owner's send lock, which
    # the loop's cycles take too), then the loop's own latch.
    def estop_now(self) -> EstopStamp:
        """The ESTOP frame onto the bus and the host's latch, nothing else (the fast path's first step;
        `estop(reason, stamp)` completes it)."""
        with self._estop_lock:
            sent = self.owner.estop_timed(0)     # every protocol's stop: the broadcast, then the others'
            wall = time.time()
            was = self.estop_latched
            self.estop_latched = True
            if not was:
                self.estop_reason = "operator"
        return EstopStamp(sent, wall if sent is not None else None, not was)

    def estop(self, reason: str = "operator", stamp: EstopStamp | None = None) -> EstopStamp:
        """Latch the e-stop in every module (ESTOP frame) and in the host, and safe-stop the loop.
        With the `stamp` of an estop_now() already done, the frame is not sent again."""
        if stamp is None:
            stamp = self.estop_now()
        with self._estop_lock:
            self.estop_reason = reason
        self.loop.safe_stop(f"e-stop: {reason}")
        return stamp

    def estop_reset(self) -> concurrent.futures.Future:
        """Ask the loop to clear the e-stop latch and the faults in every module (its thread sends the
        frames); the host's latch clears once they are on the bus. The loop must be running."""
        if not self.loop.snapshot().running:
            raise RuntimeError("the control loop is not running: nothing can clear the modules' e-stop")

        def sent(fut: concurrent.futures.Future) -> None:
            if not fut.cancelled() and fut.exception() is None:
                with self._estop_lock:
                    self.estop_latched = False
                    self.estop_reason = None

        fut = self.loop.reset_faults()
        fut.add_done_callback(sent)
        return fut

    def __enter__(self) -> "System":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
