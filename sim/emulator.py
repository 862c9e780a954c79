"""Emulated module firmware on the bus: one node per joint module and one for the base.

Each node runs the module-side protocol handler of firmware_interface
(`JointFirmware`, `BaseFirmware`) against the plant: torque commands reach
the plant through the firmware (watchdog, limits, brake) and the plant's
joint-module physics, never straight into MuJoCo.

Clocks:
- lockstep: a SYNC from the host advances the plant by exactly the period it
  carries, then the nodes answer with feedback. Same frames in, same frames
  out, bit for bit; as fast as the host goes.
- realtime: the plant paces itself by the wall clock in its own thread; a
  SYNC is answered at once with the plant's present state.
"""
from __future__ import annotations

import enum
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol as TypingProtocol, Sequence

import can

from firmware_interface import cia402_protocol as cp
from firmware_interface.cia402_firmware import Cia402Firmware
from firmware_interface.codec import Codec, UnknownFrame
from firmware_interface.mit_firmware import MitFirmware
from firmware_interface.odrive_firmware import OdriveFirmware
from firmware_interface.module_firmware import BaseFirmware, JointFirmware
from firmware_interface.filters import install_node_filters
from firmware_interface.protocol import NODE_SHIFT, FrameError
from firmware_interface.types import BaseSpeeds, GripperAction, Sync
from mrr_hil.robot.robot_description import RobotDescription
from sim.faults import FaultInjector, FaultSpec


class Clock(str, enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class PlantPort(TypingProtocol):
    """What the emulator needs of a plant (sim.plant.Plant implements it)."""

    timestep: float
    time: float

    def step(self, duration: float, before_substep: Callable[[float], None] | None = None) -> None: ...
    def actuate_joints(self, torques: list[float], brakes: list[bool]) -> None: ...
    def all_joint_sensors(self) -> list[Any]: ...
    def set_base_velocity(self, speed: float, yaw_rate: float) -> None: ...
    def base_odometry(self) -> tuple[float, float, float]: ...
    def base_speeds(self) -> tuple[float, float]: ...
    grasped: bool
    knob_turned: bool

    def grasp(self) -> bool: ...
    def release(self) -> None: ...
    def turn_knob(self, angle: float) -> None: ...
    def release_knob(self) -> None: ...


class _CanopenBroadcast:
    """The CiA 402 drives' shared identifiers: NMT (0x000, 2 bytes) and SYNC (0x080), to every drive (the
    emulator hands it on, drive by drive, so that each reply is known as its drive's)."""

    def __init__(self, drives: list[Cia402Firmware]):
        self.drives = drives

    @staticmethod
    def theirs(msg: can.Message) -> bool:
        """False for a frame on 0x000 of another length than NMT's: the project's ESTOP (1 byte), the codec's."""
        return msg.arbitration_id != 0 or len(msg.data) == 2


@dataclass
class EmulatorStats:
    syncs: int = 0
    frames_in: int = 0
    frames_out: int = 0
    malformed: int = 0
    unknown_ids: int = 0
    error_frames: int = 0
    tx_errors: int = 0
    rx_errors: int = 0          # receive calls that failed (e.g. ENETDOWN: the interface set down)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    real_time_factor: float = 0.0
    max_lag_s: float = 0.0      # realtime: how far the plant fell behind the wall clock
    pauses: int = 0             # realtime: stalls of this process the plant sat out (Emulator.max_catch_up_s)
    paused_s: float = 0.0       # realtime: the plant time those stalls took from the wall clock's
    # realtime: the latest stalls beyond the catch-up, (time.monotonic() at their end, their length in s):
    # CLOCK_MONOTONIC is the machine's, so the host can tell whether its stale feedback was this process.
    stalls: list[tuple[float, float]] = field(default_factory=list)
    steps: int = 0              # plant substeps


class Emulator:
    """The robot's CAN nodes in front of a plant."""

    def __init__(self, bus: can.BusABC, codec: Codec, robot: RobotDescription, plant: PlantPort,
                 clock: Clock = Clock.LOCKSTEP, *, watchdog_timeout: float = 0.05, heartbeat_rate: float = 10.0,
                 base_feedback_divider: int = 10, faults: "Sequence[FaultSpec | dict]" = ()):
        self.bus = bus
        self.codec = codec
        self.robot = robot
        self.plant = plant
        self.clock = Clock(clock)
        self._firmware_args = (watchdog_timeout, heartbeat_rate, base_feedback_divider)
        # Per joint, the firmware of the protocol its module speaks (robot.toml's [joints.module]); the
        # project's own modules take the codec's joint nodes in order.
        self._mrr_index = [i for i, j in enumerate(robot.joints) if j.module.protocol == "mrr"] \
            if len(robot.joints) != len(codec.joint_nodes) else list(range(len(codec.joint_nodes)))
        self.joints = [self._joint_firmware(i) for i in range(len(robot.joints))]
        self.base = self._base_firmware()
        self._by_node = {fw.node: fw for fw in self.joints if isinstance(fw, JointFirmware)}
        self._by_node[self.base.node] = self.base
        # Spread over a period as modules booting apart have them: together, every module's heartbeat
        # came in one SYNC's burst, 13 frames into a host's 10-datagram `unixdgram` queue, and a late
        # host lost the last of them (J5's: "heartbeat lost" safe stops in real time).
        for k, fw in enumerate(self._by_node.values()):
            fw.heartbeat_phase = k / len(self._by_node)
        # Other protocols' firmware by the identifiers each listens on (an MIT module's CAN id, an
        # ODrive's node block): checked before the project's codec, which does not know them.
        self.foreign = [fw for fw in self.joints if not isinstance(fw, JointFirmware)]
        self._foreign_ids = {i: fw for fw in self.foreign for i in fw.receive_ids()}
        drives = [fw for fw in self.foreign if isinstance(fw, Cia402Firmware)]
        self._canopen = _CanopenBroadcast(drives) if drives else None
        if drives:
            self._foreign_ids[0x000] = self._foreign_ids[cp.SYNC_ID] = self._canopen
        if self.foreign:
            # What they would answer before the first SYNC: the joints as they are (not zeros, which
            # the host would take for an encoder jump on its next reading).
            for fw, s in zip(self.joints, plant.all_joint_sensors()):
                if not isinstance(fw, JointFirmware):
                    fw.sense(s)
        # Fault insertion (sim.faults): None until a fault is scheduled; each hook None while no
        # active fault needs it, so a robot without faults pays one None test per frame / substep.
        self.faults: FaultInjector | None = None
        # The drop hooks are told the module (its firmware object) a frame is for / from; None: a broadcast
        # (in), nobody's (out: the injector's own floods).
        self._drop_in: Callable[[Any], bool] | None = None
        self._drop_out: Callable[[can.Message, Any], bool] | None = None
        self._sensor_hook: Callable[[list], list] | None = None
        self._brake_hook: Callable[[list], list] | None = None
        self._odometry_hook: Callable[[tuple], tuple] | None = None
        self._phase: str | None = None
        for spec in faults:
            self.add_fault(spec)
        self.stats = EmulatorStats()
        # Ground-truth probes: called with the plant after every SYNC, on the emulator's thread.
        self.probes: list[Callable[[Any], None]] = []
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.realtime_set = False       # SCHED_FIFO was granted to the serving thread
        self.attached = False           # answering on the sender's thread (attach())
        self._listen = {0, *self._by_node}
        self.kernel_filters = install_node_filters(bus, self._listen, self._foreign_ids)
        self._heartbeats()    # the nodes boot and announce themselves

    @property
    def now(self) -> float:
        return self.plant.time

    def _joint_firmware(self, i: int) -> Any:
        watchdog, heartbeat, _ = self._firmware_args
        spec = self.robot.joints[i]
        m = spec.module
        if m.protocol == "mit":
            return MitFirmware(self.robot.protocol_node_ids[i], m.master_id, m.ranges(), spec.max_torque,
                               brake_on_rest=m.brake == "on_rest", name=spec.name,
                               link_torque_sensor=m.torque_sensor == "link")
        if m.protocol == "odrive":
            return OdriveFirmware(self.robot.protocol_node_ids[i], spec.gear_ratio, spec.max_torque, spec.max_velocity,
                                  heartbeat_rate_ms=m.heartbeat_rate_ms, encoder_rate_ms=m.encoder_rate_ms,
                                  torques_rate_ms=m.torques_rate_ms, watchdog_timeout=m.watchdog_timeout_s,
                                  mechanical_brake=m.brake == "mechanical", name=spec.name)
        if m.protocol == "cia402":
            return Cia402Firmware(self.robot.protocol_node_ids[i], encoder_counts=spec.encoder_counts,
                                  rated_torque_nm=m.rated_torque_nm, brake=m.brake == "drive", eds=m.eds,
                                  name=spec.name)
        node = self.codec.joint_nodes[self._mrr_index.index(i)]
        return JointFirmware(node, spec, self.codec, watchdog_timeout=watchdog, heartbeat_rate=heartbeat)

    def _base_firmware(self) -> BaseFirmware:
        _, heartbeat, divider = self._firmware_args
        b = self.robot.base
        return BaseFirmware(self.codec, max_speed=b.max_speed, max_yaw_rate=b.max_yaw_rate, max_accel=b.max_accel,
                            max_yaw_accel=b.max_yaw_accel, heartbeat_rate=heartbeat, feedback_divider=divider)

    # Faults (sim.faults) ----------------------------------------------------------
    def add_fault(self, spec: "FaultSpec | dict") -> str:
        """Schedule a fault in this robot (any thread; it takes effect at the next SYNC)."""
        if self.faults is None:
            self.faults = FaultInjector(self)
            self.faults.set_phase(self._phase)
        return self.faults.add(spec)

    def remove_fault(self, fault_id: str) -> bool:
        return self.faults is not None and self.faults.remove(fault_id)

    def list_faults(self) -> list[dict]:
        return [] if self.faults is None else self.faults.listing()

    def set_phase(self, phase: str) -> None:
        """The host's task phase, for faults scheduled at a phase."""
        self._phase = phase
        if self.faults is not None:
            self.faults.set_phase(phase)

    def reboot_module(self, key: int | str) -> None:
        """A module's firmware as after a power glitch: booting, every state and counter reset (an ODrive
        IDLE, a CiA 402 drive PRE-OPERATIONAL, an MIT module at rest).  `key`: the joint's index, or "base"."""
        if key == "base":
            self.base = fw = self._base_firmware()
            self._by_node[fw.node] = fw
            return
        old = self.joints[key]
        self.joints[key] = fw = self._joint_firmware(key)
        if isinstance(fw, JointFirmware):
            self._by_node[fw.node] = fw
            return
        # Another protocol's: its identifiers (the same: its node's) routed to the new firmware.
        self.foreign[self.foreign.index(old)] = fw
        for i in fw.receive_ids():
            self._foreign_ids[i] = fw
        if self._canopen is not None and old in self._canopen.drives:
            self._canopen.drives[self._canopen.drives.index(old)] = fw
        fw.sense(self.plant.all_joint_sensors()[key])

    def send_raw(self, msg: can.Message) -> bool:
        """A frame onto the bus as it is (the fault injector's floods); False if the send failed."""
        n = self.stats.frames_out
        self._send(msg)
        return self.stats.frames_out > n

    # The plant under the firmware ----------------------------------------------
    def advance(self, duration: float) -> None:
        """Step the plant by `duration`, the firmware deciding each substep's torque."""
        dt = self.plant.timestep
        n = max(1, round(duration / dt))
        self.plant.step(n * dt, self._tick)
        self.stats.steps += n
        self.stats.sim_time_s = self.plant.time
        self._apply_gripper()

    def _tick(self, t: float) -> None:
        """Every substep: each module's drive from its sensors, and the base's tracks."""
        plant = self.plant
        acts = [fw.actuate(t, s) for fw, s in zip(self.joints, plant.all_joint_sensors())]
        brakes = [a.brake for a in acts]
        if self._brake_hook is not None:
            brakes = self._brake_hook(brakes)
        plant.actuate_joints([a.torque for a in acts], brakes)
        plant.set_base_velocity(*self.base.actuate(t))

    def _apply_gripper(self) -> None:
        before = (self.base.gripper_closed, self.base.knob_turned)
        for action in self.base.take_gripper_actions():
            if action.action is GripperAction.CLOSE:
                self.plant.grasp(action.speed)
            elif action.action is GripperAction.OPEN:
                self.plant.release()
            elif action.action is GripperAction.TURN_KNOB:
                self.plant.turn_knob(action.angle)
            elif action.action is GripperAction.RELEASE_KNOB:
                self.plant.release_knob()
        # What the gripper's own sensors report (the knob turns over a few hundred ms).
        self.base.gripper_closed = bool(self.plant.gripper_closed)
        self.base.knob_turned = bool(self.plant.knob_turned)
        if (self.base.gripper_closed, self.base.knob_turned) != before:
            self._send(self.base.status_frame(), self.base)

    # Frames ----------------------------------------------------------------------
    def _send(self, msg: can.Message, module: Any = None) -> None:
        """A frame onto the bus; `module`: the firmware that sends it (for the fault injector's silences)."""
        if self._drop_out is not None and self._drop_out(msg, module):
            return
        try:
            self.bus.send(msg)
            self.stats.frames_out += 1
        except (can.CanError, OSError) as exc:
            self.stats.tx_errors += 1
            self.last_error = f"send failed: {exc}"

    def handle(self, msg: can.Message) -> None:
        """One received frame: decode once, hand to the node(s) it is for, send replies."""
        self.stats.frames_in += 1
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return
        if self._foreign_ids:
            fw = self._foreign_ids.get(msg.arbitration_id)
            if fw is not None and not msg.is_extended_id and self._foreign_frame(fw, msg):
                return
        if not self.kernel_filters and msg.arbitration_id >> NODE_SHIFT not in self._listen:
            self.stats.frames_in -= 1
            return
        try:
            d = self.codec.decode(msg)
        except UnknownFrame:
            self.stats.unknown_ids += 1
            return
        except (FrameError, ValueError) as exc:
            self.stats.malformed += 1
            self.last_error = str(exc)
            return
        if isinstance(d.payload, Sync):
            self._on_sync(d.payload)    # the simulation's clock: never lost (its answers may be)
            return
        now = self.plant.time
        if d.role != "broadcast":
            # A node's own frame (the cycle's COMMANDs): to that node alone.
            fw = self._by_node.get(d.node)
            if fw is not None:
                if self._drop_in is not None and self._drop_in(fw):
                    return
                for reply in fw.receive(d, now):
                    self._send(reply, fw)
            return
        if self._drop_in is not None and self._drop_in(None):
            return
        for fw in self._by_node.values():
            if self._drop_in is not None and self.faults.deaf(fw):
                continue
            for reply in fw.receive(d, now):
                self._send(reply, fw)

    def _foreign_frame(self, fw: Any, msg: can.Message) -> bool:
        """A frame on one of another protocol's identifiers, to its module (or to every CiA 402 drive: NMT,
        SYNC); False if it is not theirs after all (the ESTOP on 0x000), for the codec."""
        now = self.plant.time
        drop = self._drop_in
        if fw is not self._canopen:
            if drop is not None and drop(fw):
                return True
            replies = fw.receive_frame(msg, now)
            if replies is None:
                return False
            for reply in replies:
                self._send(reply, fw)
            return True
        if not fw.theirs(msg):
            return False
        # The CANopen SYNC clocks the drives' cycle as the project's SYNC does its modules': a drive that
        # hears no commands (commands_lost, off in a reboot) still hears it; the bus down loses it too.
        sync = msg.arbitration_id == cp.SYNC_ID
        if drop is not None and drop(None):
            return True
        for d in fw.drives:
            if drop is not None and not sync and self.faults.deaf(d):
                continue
            for reply in d.receive_frame(msg, now):
                self._send(reply, d)
        return True

    def _on_sync(self, sync: Sync) -> None:
        self.stats.syncs += 1
        if self.clock is Clock.LOCKSTEP:
            self.advance(sync.period)
        if self.faults is not None:
            self.faults.on_sync(sync.period)
        self._emit_cycle(sync.counter)
        for probe in self.probes:
            probe(self.plant)

    def _emit_cycle(self, counter: int) -> None:
        # The base answers first: a host that has all five joints' feedback has the base's too.
        now = self.now
        v, w = self.plant.base_speeds()
        half = self.robot.base.track_gauge / 2
        speeds = BaseSpeeds(v - w * half, v + w * half, v, w)
        odometry = self.plant.base_odometry()
        if self._odometry_hook is not None:
            odometry = self._odometry_hook(odometry)
        base = self.base
        for f in base.on_sync(counter, now, odometry, speeds):
            self._send(f, base)
        sensors_all = self.plant.all_joint_sensors()
        if self._sensor_hook is not None:
            sensors_all = self._sensor_hook(sensors_all)
        for fw, sensors in zip(self.joints, sensors_all):
            for f in fw.on_sync(counter, now, sensors):
                self._send(f, fw)
        self._heartbeats()

    def _heartbeats(self) -> None:
        now = self.now
        for fw in self._by_node.values():
            for f in fw.poll(now):
                self._send(f, fw)
        for fw in self.foreign:     # their cyclic messages on their own clocks (an ODrive's), if any
            for f in fw.poll(now):
                self._send(f, fw)

    # Running -----------------------------------------------------------------------
    def run_idle(self, duration: float, period: float = 0.002) -> EmulatorStats:
        """Lockstep with no host: advance as fast as possible, answering nothing but heartbeats."""
        wall0 = time.perf_counter()
        end = self.plant.time + duration - 1e-12
        while self.plant.time < end:
            self.advance(period)
            self._heartbeats()
        return self._finish(wall0)

    def _finish(self, wall0: float) -> EmulatorStats:
        s = self.stats
        s.wall_time_s = time.perf_counter() - wall0
        s.sim_time_s = self.plant.time
        s.real_time_factor = s.sim_time_s / s.wall_time_s if s.wall_time_s > 0 else 0.0
        return s

    def serve_forever(self) -> EmulatorStats:
        """Answer the bus until stop(): lockstep on SYNCs, or realtime by the wall clock."""
        wall0 = time.perf_counter()
        sim0 = self.plant.time
        self._heartbeats()
        if self.clock is Clock.LOCKSTEP:
            while not self._stop.is_set():
                msg = self._recv(0.05)
                if msg is not None:
                    self.handle(msg)
        else:
            self._run_realtime(wall0, sim0)
        return self._finish(wall0)

    def _recv(self, timeout: float) -> can.Message | None:
        """A frame, or None; a failed receive (the interface down: ENETDOWN) is counted and waited out,
        as a module rides out a bus that comes back."""
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanError as exc:
            self.stats.rx_errors += 1
            self.last_error = f"receive failed: {exc}"
            time.sleep(min(timeout, 0.001) if timeout > 0 else 0.0)
            return None

    # How far behind the wall clock the real-time plant catches up.  Catching up runs the plant faster
    # than real time, so the host sees the motion of the lag compressed into a few periods: after a stall
    # of this process (tens of ms, when the VM's CPU is taken from it) J1 moved 10 mrad between two
    # feedbacks 2 ms apart and the host rightly judged the encoder implausible (5 rad/s).  A real module's
    # physics does not stall; an emulator that has stalled cannot give the motion it missed in time, so
    # the plant sits out what is beyond this (the world paused with the process), counted in the stats.
    # 4 ms: a joint at half its max velocity moves 2 max velocities x 1 ms in it, inside the host's limit.
    max_catch_up_s = 0.004
    stalls_kept = 32

    def _run_realtime(self, wall0: float, sim0: float, chunk: float = 0.001) -> None:
        recv, plant, stats = self._recv, self.plant, self.stats
        while not self._stop.is_set():
            # Answer everything that has arrived, then catch the plant up with the wall clock.  (Bringing the
            # plant to each queued frame's arrival time first, by its timestamp, was tried: after a stall of
            # this process it delayed the answers to the queued SYNCs by the whole catch-up, and the host's
            # staleness limit tripped where answers at once had kept it fed: 1/3 real-time openings, not 3/3.)
            while (msg := recv(0.0)) is not None:
                self.handle(msg)
            target = sim0 + (time.perf_counter() - wall0)
            behind = target - plant.time
            if behind > self.max_catch_up_s:
                stats.max_lag_s = max(stats.max_lag_s, behind - chunk)
                skipped = behind - self.max_catch_up_s
                sim0 -= skipped
                stats.pauses += 1
                stats.paused_s += skipped
                stats.stalls.append((time.monotonic(), behind))
                if len(stats.stalls) > self.stalls_kept:
                    del stats.stalls[0]
                behind = self.max_catch_up_s
            if behind >= chunk:
                self._advance_chunk(chunk, behind)
            else:
                # Sleep until the next chunk is due, waking for frames.
                msg = recv(max(0.0, chunk - behind))
                if msg is not None:
                    self.handle(msg)

    def _advance_chunk(self, chunk: float, behind: float) -> None:
        """One chunk of plant time in real time, `behind` s after the wall clock had it due."""
        self.advance(chunk)
        self.stats.max_lag_s = max(self.stats.max_lag_s, behind - chunk)
        if self.foreign:
            # Their cyclic messages (an ODrive's encoder estimates) on their own clocks, every
            # chunk: not only after the host's SYNC, which is not their protocol.
            now = self.plant.time
            for fw in self.foreign:
                for f in fw.poll(now):
                    self._send(f, fw)
        if self.stats.steps % 50 == 0:
            if self.faults is not None:
                self.faults.on_sync()     # faults end on time even while no SYNC gets through
            self._heartbeats()

    def attach(self) -> bool:
        """Lockstep on a bus that can hand frames to a handler (firmware_interface.inprocess_bus):
        answer every frame on the sender's thread, no thread of our own. False if the bus cannot."""
        if self.clock is not Clock.LOCKSTEP or not hasattr(self.bus, "set_handler"):
            return False
        self.bus.set_handler(self.handle)
        self.attached = True
        return True

    def start(self, realtime_priority: int | None = None) -> "Emulator":
        """Serve on a thread of its own; SCHED_FIFO at `realtime_priority` where permitted."""
        self._stop.clear()
        self.realtime_set = False
        self._thread = threading.Thread(target=self._serve_guarded, args=(realtime_priority,),
                                        name="mrr-hil-emulator", daemon=True)
        self._thread.start()
        return self

    def _serve_guarded(self, realtime_priority: int | None = None) -> None:
        if realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
                self.realtime_set = True
            except (AttributeError, PermissionError, OSError):
                pass        # not permitted here: normal scheduling, as `realtime_set` says
        try:
            self.serve_forever()
        except Exception as exc:   # reported, not swallowed: the host sees the nodes go silent
            self.last_error = f"emulator stopped: {exc!r}"
            raise

    def stop(self, timeout: float = 2.0) -> None:
        if self.attached:
            self.bus.set_handler(None)
            self.attached = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
