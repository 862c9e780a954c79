"""One driver per protocol, chosen per joint from the robot description (the host's driver layer).

`driver_factories(robot, cfg)` is what the bus owner builds its joints from: None for a module of the
project's own protocol (firmware_interface.bus.JointModule), a factory of the protocol's driver for
the others.  `joint_cycles(robot)` is each joint's share of the bus' cycle, for the load model.
The control loop sees none of this: every driver gives it the same feedback, statuses and acks.
"""
from __future__ import annotations

from typing import Sequence

from cantools.database import Database

from firmware_interface.bus import BusConfig, DriverFactory, robot_cycle_load
from firmware_interface.bus_load import FrameSpec, LoadReport
from firmware_interface.codec import Codec
from firmware_interface import cia402_protocol as cp
from firmware_interface.cia402_driver import Cia402Joint
from firmware_interface.dbc_export import Cia402Node, MitNode, cia402_database, mit_database, odrive_database
from firmware_interface.mit_driver import MitJoint
from firmware_interface import odrive_protocol as op
from firmware_interface.mit_protocol import COMMAND_LENGTH as MIT_COMMAND, REPLY_LENGTH as MIT_REPLY
from firmware_interface.odrive_driver import OdriveJoint
from mrr_hil.control.config import ControlConfig
from mrr_hil.robot.module_specs import Cia402Module, MitModule, OdriveModule
from mrr_hil.robot.robot_description import RobotDescription

# One joint's traffic: (frames every cycle: payload lengths, frames on their own clocks).
JointCycle = tuple[list[int | tuple[int, float]], list[FrameSpec]]


def driver_factories(robot: RobotDescription, cfg: ControlConfig | None = None,
                     rate_hz: float | None = None) -> list[DriverFactory | None] | None:
    """Per joint, None (mrr) or its driver's factory; None altogether when every joint is mrr.
    `rate_hz`: the loop's rate (default: cfg's), which sets how often an ODrive's hold is refreshed."""
    if all(p == "mrr" for p in robot.protocols):
        return None
    cfg = cfg or ControlConfig()
    rate = cfg.loop.rate_hz if rate_hz is None else rate_hz
    out: list[DriverFactory | None] = []
    for i, (spec, node) in enumerate(zip(robot.joints, robot.protocol_node_ids)):
        m = spec.module
        kp, kd = cfg.post_active.kp[i], cfg.post_active.kd[i]
        if isinstance(m, MitModule):
            out.append(_mit(node, m, kp, kd, spec.max_velocity))
        elif isinstance(m, OdriveModule):
            # Its position hold needs a frame only to move the target and to feed the watchdog: at least
            # four per watchdog period, and every fifth cycle at most.
            hold_every = max(1, min(5, int(m.watchdog_timeout_s * rate / 4)))
            out.append(_odrive(node, m, kp, kd, spec.gear_ratio, spec.max_velocity, hold_every))
        elif isinstance(m, Cia402Module):
            # Its CSP hold needs an RPDO only to move the target and to feed its deadline monitoring: at least
            # four per deadline, and every fifth cycle at most.
            hold_every = max(1, min(5, int(m.rpdo_deadline_ms / 1000.0 * rate / 4)))
            out.append(_cia402(node, m, spec, kp, kd, 1.0 / rate, hold_every))
        else:
            out.append(None)
    return out


def _mit(node: int, m: MitModule, kp: float, kd: float, max_velocity: float) -> DriverFactory:
    def make(owner, name: str, index: int) -> MitJoint:
        return MitJoint(owner, node, name, index, master_id=m.master_id, ranges=m.ranges(), hold_kp=kp, hold_kd=kd,
                        max_velocity=max_velocity, brake_on_rest=m.brake == "on_rest", model=m.model)
    return make


def _odrive(node: int, m: OdriveModule, kp: float, kd: float, gear_ratio: float, max_velocity: float,
            hold_every: int) -> DriverFactory:
    def make(owner, name: str, index: int) -> OdriveJoint:
        return OdriveJoint(owner, node, name, index, gear_ratio=gear_ratio, hold_kp=kp, hold_kd=kd,
                           max_velocity=max_velocity, watchdog_timeout=m.watchdog_timeout_s,
                           mechanical_brake=m.brake == "mechanical", hold_every=hold_every)
    return make


def _cia402(node: int, m: Cia402Module, spec, kp: float, kd: float, period: float, hold_every: int) -> DriverFactory:
    def make(owner, name: str, index: int) -> Cia402Joint:
        return Cia402Joint(owner, node, name, index, rated_torque_nm=m.rated_torque_nm,
                           encoder_counts=spec.encoder_counts, max_torque=spec.max_torque,
                           max_velocity=spec.max_velocity, lower=spec.lower, upper=spec.upper, hold_kp=kp, hold_kd=kd,
                           brake=m.brake == "drive", heartbeat_ms=m.heartbeat_rate_ms,
                           rpdo_deadline_ms=m.rpdo_deadline_ms, torque_rate_ms=m.torque_rate_ms, period=period,
                           hold_every=hold_every, eds=m.eds)
    return make


def joint_cycles(robot: RobotDescription, codec_lengths: tuple[int, int, int], heartbeat_hz: float = 10.0,
                 ) -> list[JointCycle]:
    """Each joint's frames on the bus: `codec_lengths` = the mrr COMMAND, FEEDBACK and HEARTBEAT lengths."""
    out: list[JointCycle] = []
    canopen_sync = False
    for spec in robot.joints:
        m = spec.module
        if isinstance(m, Cia402Module):
            # RPDO1 (controlword, target torque) and the SYNC-driven TPDO1 (position, velocity) every cycle (CST:
            # the heaviest; the CSP hold sends RPDO1 + RPDO2 every few cycles); the statusword/torque TPDO2 on its
            # event timer (and on changes), the heartbeat on its period; the drives' one SYNC with the first.
            per_cycle: list[int | tuple[int, float]] = [cp.map_length(cp.RPDO_MAPS[1]), cp.map_length(cp.TPDO_MAPS[1])]
            if not canopen_sync:
                per_cycle.append(0)
                canopen_sync = True
            out.append((per_cycle, [
                FrameSpec(f"{spec.name} statusword/torque TPDO2", cp.map_length(cp.TPDO_MAPS[2]),
                          1000.0 / m.torque_rate_ms),
                FrameSpec(f"{spec.name} heartbeat", 1, 1000.0 / m.heartbeat_rate_ms)]))
        elif isinstance(m, MitModule):
            # A command and its reply every cycle, and nothing else (no heartbeat).
            out.append(([MIT_COMMAND, MIT_REPLY], []))
        elif isinstance(m, OdriveModule):
            periodic = [FrameSpec(f"{spec.name} encoder estimates", op.LENGTHS["Get_Encoder_Estimates"],
                                  1000.0 / m.encoder_rate_ms),
                        FrameSpec(f"{spec.name} heartbeat", op.LENGTHS["Heartbeat"], 1000.0 / m.heartbeat_rate_ms)]
            if m.torques_rate_ms:
                periodic.append(FrameSpec(f"{spec.name} torques", op.LENGTHS["Get_Torques"], 1000.0 / m.torques_rate_ms))
            # The host's heaviest cycle: Set_Input_Torque every cycle (ACTIVE, PASSIVE); the position hold
            # sends Set_Input_Pos every HOLD_EVERY-th cycle, less than that.
            out.append(([op.LENGTHS["Set_Input_Torque"]], periodic))
        else:
            command, feedback, heartbeat = codec_lengths
            out.append(([command, feedback], [FrameSpec(f"{spec.name} heartbeat", heartbeat, heartbeat_hz)]))
    return out


def protocols_label(protocols: Sequence[str]) -> str:
    kinds = sorted(set(protocols))
    return kinds[0] if len(kinds) == 1 else "mixed (" + ", ".join(f"{p} x{list(protocols).count(p)}" for p in kinds) + ")"


def robot_bus_load(config: BusConfig, rate_hz: float, robot: RobotDescription, base_divider: int = 10) -> LoadReport:
    """The worst-case load of this robot's cycle (each joint's protocol); refused above the maximum."""
    if all(p == "mrr" for p in robot.protocols):
        return robot_cycle_load(config, rate_hz, robot.n, base_divider)
    jp = Codec().protocol.joint
    return robot_cycle_load(config, rate_hz, base_divider=base_divider, what=protocols_label(robot.protocols),
                            joints=joint_cycles(robot, (jp["COMMAND"].length, jp["FEEDBACK"].length,
                                                        jp["HEARTBEAT"].length)))


def robot_databases(robot: RobotDescription) -> dict[str, Database]:
    """The DBCs that decode this robot's other-protocol frames: {"mit_mode.dbc": ..., "odrive_cansimple.dbc": ...,
    "cia402_pdos.dbc": ... (the drives' PDOs, EMCY, heartbeats as mapped from the EDS)}
    for the protocols it has (the mrr frames decode with firmware_interface/mrr_joint.dbc)."""
    mit = [MitNode(j.name, n, j.module.master_id, j.module.ranges())
           for j, n in zip(robot.joints, robot.protocol_node_ids) if isinstance(j.module, MitModule)]
    od = [(j.name, n) for j, n in zip(robot.joints, robot.protocol_node_ids) if isinstance(j.module, OdriveModule)]
    co = [Cia402Node(j.name, n, j.encoder_counts, j.module.rated_torque_nm)
          for j, n in zip(robot.joints, robot.protocol_node_ids) if isinstance(j.module, Cia402Module)]
    out: dict[str, Database] = {}
    if co:
        out["cia402_pdos.dbc"] = cia402_database(co)
    if mit:
        out["mit_mode.dbc"] = mit_database(mit)
    if od:
        out["odrive_cansimple.dbc"] = odrive_database(od)
    return out
