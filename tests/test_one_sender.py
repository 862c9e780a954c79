"""The bus has one sender: the loop's thread, and the e-stop under the bus owner's lock.

Requests from any thread (mode switches, the gripper, fault clearing) are queued to the loop;
the e-stop goes straight out under the send lock. Several threads at once must leave every
frame well-formed and every frame counted on both sides.
"""
import concurrent.futures
import threading

import can
import pytest

from firmware_interface.bus import BusConfig
from firmware_interface.types import Estop, GripperAction, Mode
from mrr_hil.control.joint_modes import ModeTransitionError
from mrr_hil.service.system import SimMode, System, SystemSettings

ROUNDS = 15


def _wait(fut: concurrent.futures.Future):
    try:
        return fut.result(timeout=10.0)
    except ModeTransitionError as exc:      # refused while e-stopped: still frames, still counted
        return exc


@pytest.fixture
def running(virtual_channel):
    system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=virtual_channel)))
    sent: list[tuple[int, bytes, bool]] = []
    system.owner.taps = [lambda m: sent.append((m.arbitration_id, bytes(m.data), m.is_rx))]
    system.start()
    try:
        _wait(system.loop.wait_until(lambda lp: all(st is not None for st in lp.snapshot().joint_status), 5.0,
                                     "every joint's heartbeat"))
        yield system, sent
    finally:
        system.stop()


def test_requests_and_estops_from_many_threads_leave_every_frame_well_formed_and_counted(running):
    system, tapped = running
    loop = system.loop
    errors: list[BaseException] = []

    def estops():
        for _ in range(ROUNDS):
            system.estop_now()

    def modes():
        for k in range(ROUNDS):
            try:
                _wait(loop.switch_modes({k % 5: Mode.POST_ACTIVE if k % 2 else Mode.BRAKED}))
            except ModeTransitionError:     # refused up front (an e-stopped joint): no frame at all
                pass

    def gripper_and_reset():
        for k in range(ROUNDS):
            _wait(loop.gripper(GripperAction.CLOSE if k % 2 else GripperAction.OPEN))
            _wait(system.estop_reset())

    def guarded(fn):
        def run():
            try:
                fn()
            except BaseException as exc:   # reported by the assertion below
                errors.append(exc)
        return run

    threads = [threading.Thread(target=guarded(f)) for f in (estops, modes, gripper_and_reset)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60.0)
    assert not errors, errors
    system.loop.stop()
    system.owner.poll()        # what the robot answered to the last cycles, still queued for the host

    sent = [(i, d) for i, d, rx in tapped if not rx]
    codec = system.codec
    decoded = [codec.decode(can.Message(arbitration_id=i, data=d, is_extended_id=False)) for i, d in sent]
    assert sum(isinstance(d.payload, Estop) for d in decoded) == ROUNDS
    owner, robot = system.owner.counters, system.emulator.stats
    assert owner.frames_out == len(sent) == robot.frames_in
    assert robot.malformed == robot.unknown_ids == robot.tx_errors == 0
    assert owner.malformed == owner.tx_errors == 0
    boot_heartbeats = len(system.owner.joints) + 1     # announced before the host's bus was open
    assert robot.frames_out == owner.frames_in + owner.filtered + boot_heartbeats
    assert loop.errors == 0, loop.last_error


def test_a_mode_ack_never_changes_a_status_already_handed_out(running):
    system, _ = running
    loop = system.loop
    before = loop.snapshot().joint_status[4]
    assert before.mode is not Mode.BRAKED
    _wait(loop.switch_modes({4: Mode.BRAKED}))
    after = loop.snapshot().joint_status[4]
    assert after.mode is Mode.BRAKED
    assert before.mode is not Mode.BRAKED      # the snapshot a reader held is as it was


def test_a_stopped_loop_refuses_to_clear_the_estop_rather_than_send_itself(running):
    system, _ = running
    system.stop()
    with pytest.raises(RuntimeError, match="not running"):
        system.estop_reset()
