"""The emulated robot on the bus: firmware in front of the MuJoCo plant."""
import os
import time

import can
import numpy as np
import pytest

from firmware_interface.bus import BusOwner
from firmware_interface.codec import Codec
from firmware_interface.types import Fault, JointCommand, Mode, ModuleState
from mrr_hil.robot.robot_description import load_robot
from sim.emulator import Clock, Emulator
from sim.plant import Plant
from sim.scenario import load_scenario

PERIOD = 0.002


def _rig(channel, clock=Clock.LOCKSTEP):
    robot, scenario = load_robot(), load_scenario()
    plant = Plant(robot, scenario)
    codec = Codec()
    sim_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(sim_bus, codec, robot, plant, clock)
    host = BusOwner(host_bus, codec, clock=lambda: plant.time)
    return plant, codec, emu, host, (sim_bus, host_bus)


def _pump(emu, host):
    while (m := emu.bus.recv(timeout=0)) is not None:
        emu.handle(m)
    host.poll()


def _run(channel, torques, cycles=150):
    """Lockstep: J1 active with the given torque profile; returns every frame the robot sent."""
    plant, codec, emu, host, buses = _rig(channel)
    spy = can.Bus(interface="virtual", channel=channel)
    try:
        host.joints[0].send_mode(Mode.ACTIVE)
        _pump(emu, host)
        for k in range(cycles):
            host.send_cycle([codec.command(1, JointCommand(Mode.ACTIVE, torques(k))), codec.sync(k, PERIOD)])
            _pump(emu, host)
        frames = []
        while (m := spy.recv(timeout=0)) is not None:
            if m.arbitration_id >> 5 != 0 and m.arbitration_id & 31 in (2, 3, 5):
                frames.append((m.arbitration_id, bytes(m.data)))
        return frames, plant, host
    finally:
        spy.shutdown()
        for b in buses:
            b.shutdown()


def test_lockstep_is_deterministic(virtual_channel):
    a, plant_a, _ = _run(virtual_channel + "a", lambda k: 20.0 * np.sin(k * 0.05))
    b, plant_b, _ = _run(virtual_channel + "b", lambda k: 20.0 * np.sin(k * 0.05))
    assert len(a) > 150 and a == b
    c, _, _ = _run(virtual_channel + "c", lambda k: 20.0 * np.sin(k * 0.05) + 1.0)
    assert c != a


def test_torque_through_the_firmware_turns_j1_the_way_the_model_says(virtual_channel):
    frames, plant, host = _run(virtual_channel, lambda k: 5.0, cycles=100)
    fb = host.joints[0].feedback
    assert fb.position > 0.01 and fb.velocity > 0.0   # +z torque: J1 turns counter-clockwise
    assert plant.arm_configuration()[0] == pytest.approx(fb.position, abs=1e-4)


def test_watchdog_brakes_the_plant_joint(virtual_channel):
    plant, codec, emu, host, buses = _rig(virtual_channel)
    try:
        host.joints[1].send_mode(Mode.POST_ACTIVE)
        _pump(emu, host)
        hold = plant.arm_configuration()[1]
        # The gravity torque (what the sensor reads at rest) fed forward for a while, then nothing: the module must brake.
        for k in range(30):
            host.send_cycle([codec.command(2, JointCommand(Mode.POST_ACTIVE, 15.9)), codec.sync(k, PERIOD)])
            _pump(emu, host)
        assert emu.joints[1].state is ModuleState.READY
        for k in range(30, 130):
            host.send(codec.sync(k, PERIOD))
            _pump(emu, host)
        assert Fault.WATCHDOG in emu.joints[1].faults and emu.joints[1].mode is Mode.BRAKED
        assert plant.brake_engaged(1)
        q_braked = plant.arm_configuration()[1]
        for k in range(130, 630):   # one more second: the brake holds the arm against gravity
            host.send(codec.sync(k, PERIOD))
            _pump(emu, host)
        assert abs(plant.arm_configuration()[1] - q_braked) < 1e-3
        assert abs(q_braked - hold) < 0.05
    finally:
        for b in buses:
            b.shutdown()


def test_idle_lockstep_runs_faster_than_real_time(virtual_channel):
    plant, codec, emu, host, buses = _rig(virtual_channel)
    try:
        stats = emu.run_idle(1.0, PERIOD)
        assert stats.sim_time_s == pytest.approx(1.0)
        assert stats.steps == round(1.0 / plant.timestep)
        assert stats.real_time_factor > 1.0
    finally:
        for b in buses:
            b.shutdown()


@pytest.mark.realtime
def test_realtime_clock_keeps_real_time(virtual_channel):
    """The realtime plant paces itself by the wall clock over 10 s: every wall second simulated or, where
    this process stalled beyond the catch-up, sat out and counted; never faster than real time."""
    plant, codec, emu, host, buses = _rig(virtual_channel, Clock.REALTIME)
    try:
        emu.start()
        time.sleep(10.0)
        emu.stop()
        s = emu.stats
        assert s.wall_time_s == pytest.approx(10.0, abs=0.5)
        # (a fixed 1.00 +- 0.02 on the factor failed when the VM's host took this process' CPU for more
        # than 0.2 s of the 10: those stalls are sat out, on record, and accounted for here)
        assert s.sim_time_s + s.paused_s == pytest.approx(s.wall_time_s, abs=0.02)
        assert s.sim_time_s <= s.wall_time_s + 1e-3
        assert s.paused_s == pytest.approx(sum(b - emu.max_catch_up_s for _, b in s.stalls), abs=1e-9) \
            or len(s.stalls) == emu.stalls_kept      # every stall on record (while fewer than are kept)
        assert s.paused_s < 0.5 * s.wall_time_s, s.stalls       # the plant ran, mostly
    finally:
        for b in buses:
            b.shutdown()


@pytest.mark.realtime
def test_a_stall_of_the_robots_process_is_sat_out_not_run_through_faster(virtual_channel):
    """A stall of the emulator's process (a VM's stolen CPU: tens of ms) is sat out by its plant beyond
    `max_catch_up_s`: caught up at once, its motion would reach the host compressed into a few periods
    (J1 10 mrad in 2 ms after a 54 ms stall: "encoder implausible")."""
    plant, codec, emu, host, buses = _rig(virtual_channel, Clock.REALTIME)
    answered = []            # (wall, plant time) at each SYNC the robot answers
    stalled = []             # time.monotonic() at the stall's start

    def probe(p):
        answered.append((time.perf_counter(), p.time))
        if len(answered) == 100:
            stalled.append(time.monotonic())
            time.sleep(0.060)        # the robot's process stalls 60 ms

    emu.probes.append(probe)
    try:
        emu.start()
        t0 = time.perf_counter()
        for k in range(300):
            host.send_cycle([codec.sync(k, PERIOD)])
            time.sleep(max(0.0, t0 + (k + 1) * PERIOD - time.perf_counter()))
        emu.stop()
    finally:
        for b in buses:
            b.shutdown()
    s = emu.stats
    assert s.pauses >= 1 and s.max_lag_s > 0.05
    # Every stall sat out is on record, with what it cost beyond the catch-up. A shared machine adds
    # stalls of its own (13 pauses, 76 ms sat out, in one CI run): the injected one is the longest.
    kept = sum(behind - emu.max_catch_up_s for _, behind in s.stalls)
    if s.pauses <= emu.stalls_kept:
        assert len(s.stalls) == s.pauses and s.paused_s == pytest.approx(kept, abs=1e-9), s.stalls
    else:                                   # only the last stalls_kept are kept
        assert len(s.stalls) == emu.stalls_kept and s.paused_s >= kept - 1e-9, s.stalls
    # the stall as the host's staleness can be told it: its end and length on the machine's clock
    end, length = max(s.stalls, key=lambda st: st[1])
    assert 0.055 < length < 0.075 and abs((end - length) - stalled[0]) < 0.005, (s.stalls, stalled)
    # between two answers, never more plant time than wall time plus the catch-up (and a chunk)
    worst = max((t1 - t0) - (w1 - w0) for (w0, t0), (w1, t1) in zip(answered, answered[1:]))
    assert worst <= emu.max_catch_up_s + 0.0015, worst
    assert len(answered) > 250


def test_mrr_hil_sim_runs_the_scenarios_faults(tmp_path, capsys):
    """`mrr-hil sim --scenario F` schedules F's [[faults]] (it once built the emulator without them)."""
    import json
    from importlib import resources

    from mrr_hil.service.cli import main
    scenario = tmp_path / "with-fault.toml"
    scenario.write_text(resources.files("sim").joinpath("scenarios/default.toml").read_text()
                        + '\n[[faults]]\nkind = "frame_flood"\ntarget = "bus"\nper_cycle = 3\ncycles = 10\nat_s = 5.0\n')
    assert main(["sim", "--bus", "virtual", "--channel", f"sim-faults-{id(tmp_path)}", "--clock", "lockstep",
                 "--duration", "0.1", "--scenario", str(scenario), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [(f["spec"]["kind"], f["state"]) for f in out["faults"]] == [("frame_flood", "scheduled")]
    assert out["rx_errors"] == 0



def test_mrr_hil_sim_in_real_time_holds_the_cpu_wakeup_latency_request(tmp_path, capsys, monkeypatch):
    """The robot run alone in real time (against someone else's host) asks the machine what the service's
    robot process has: the PM QoS request while it serves (mrr_hil.realtime), and none with `none`."""
    import json
    import struct

    from mrr_hil.realtime import CpuWakeupLatency
    from mrr_hil.service.cli import main
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(dev))
    args = ["sim", "--bus", "virtual", "--channel", f"sim-rt-{id(tmp_path)}", "--duration", "0.2", "--json",
            "--rt-priority", "none"]      # no mlockall in the test's own process
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["cpu_latency"] == {"requested_us": 0, "held": True, "error": None}
    assert struct.unpack("=i", dev.read_bytes()) == (0,)
    assert out["realtime_set"] is False and out["memory_locked"] is False and out["sim_time_s"] > 0.1
    assert main(args + ["--cpu-latency-us", "none"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cpu_latency"] is None
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(tmp_path / "missing"))
    assert main(args) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out.strip().splitlines()[-1])["cpu_latency"]["held"] is False
    assert "not held" in captured.err


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO and mlockall need root here")
def test_mrr_hil_sim_in_real_time_runs_its_robot_as_the_services_robot_process():
    """SCHED_FIFO on the emulator's thread and the process' memory locked, as sim.robot_process does."""
    import json
    import subprocess
    import sys
    run = subprocess.run([sys.executable, "-m", "mrr_hil", "sim", "--duration", "0.3", "--json",
                          "--cpu-latency-us", "none"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["realtime_set"] is True and out["memory_locked"] is True and out["pauses"] == 0


def test_the_modules_heartbeats_are_spread_over_their_period(virtual_channel):
    """Modules booted together keep their heartbeats apart (as modules booting apart have them): all in
    one SYNC's burst, after its feedback, they were 13 frames into a host's 10-datagram unixdgram queue,
    and a late host lost J5's every time ("heartbeat lost" safe stops in real time)."""
    from firmware_interface.module_firmware import HEARTBEAT
    plant, codec, emu, host, buses = _rig(virtual_channel)
    sent = []
    send = emu._send

    def spy(msg, module=None):
        if module is not None and module.frame_kind(msg) == HEARTBEAT:
            sent.append((round(plant.time / PERIOD), module.node))
        send(msg, module)
    emu._send = spy
    try:
        emu.run_idle(0.45, PERIOD)
    finally:
        for b in buses:
            b.shutdown()
    nodes = {n for _, n in sent}
    assert nodes == {1, 2, 3, 4, 5, 8}
    later = [(c, n) for c, n in sent if c > 0]            # after the boot's announcement, all at once
    per_cycle = {}
    for c, n in later:
        per_cycle.setdefault(c, set()).add(n)
    assert max(len(v) for v in per_cycle.values()) == 1, per_cycle
    # still 10 Hz each
    for n in nodes:
        cycles = [c for c, m in later if m == n]
        assert all(b - a == round(0.1 / PERIOD) for a, b in zip(cycles, cycles[1:])), (n, cycles)
