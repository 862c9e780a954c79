"""The emulated robot in real time as a process of its own (sim.robot_process, System sim=realtime)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.service.system import SimMode, System, SystemSettings
from sim.robot_process import RobotProcessError

ROOT = Path(__file__).resolve().parent.parent


def _gone(pid: int, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:        # a zombie child of ours counts as gone
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return True
        except ChildProcessError:
            pass
        time.sleep(0.05)
    return False


def test_the_realtime_system_runs_its_robot_in_another_process_and_stops_it(virtual_channel):
    system = System(SystemSettings(sim=SimMode.REALTIME, bus=BusConfig(channel=virtual_channel),
                                   robot_transport="unix"))
    system.start()
    try:
        rp = system.robot_process
        assert rp.alive and rp.pid != os.getpid()
        knob = system.plant.observe_knob()            # the task's "vision", answered by the robot's process
        assert knob.shape == (3,) and np.all(np.isfinite(knob)) and 0.5 < knob[2] < 1.5
        end = time.monotonic() + 15.0
        while max(system.loop.snapshot().feedback_age) > 2 or system.owner.base.status is None:
            assert time.monotonic() < end, "no feedback from the robot's process"
            time.sleep(0.05)
        st = system.robot_status()
        assert st["alive"] and abs(st["door_angle_rad"]) < 1e-3 and st["stats"]["syncs"] > 0, st
        pid = rp.pid
    finally:
        system.stop()
    assert _gone(pid)
    assert rp.final is not None and rp.final["stats"]["syncs"] > 0


HOST = textwrap.dedent("""
    import sys, time
    from firmware_interface.bus import BusConfig
    from mrr_hil.service.system import System, SystemSettings
    s = System(SystemSettings(bus=BusConfig(channel=sys.argv[1]), robot_transport="unix")).start()
    print(s.robot_process.pid, flush=True)
    time.sleep(60)
""")


def test_the_robot_dies_with_its_host(virtual_channel):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    host = subprocess.Popen([sys.executable, "-c", HOST, virtual_channel], stdout=subprocess.PIPE, text=True, env=env)
    try:
        robot = int(host.stdout.readline())
        os.kill(host.pid, signal.SIGKILL)            # no clean stop: the robot must notice by itself
        host.wait(5)
        assert _gone(robot)
    finally:
        host.kill()


HOST_DIES_ASKING = textwrap.dedent("""
    import os, signal, sys
    from firmware_interface.bus import BusConfig
    from mrr_hil.service.system import System, SystemSettings
    s = System(SystemSettings(bus=BusConfig(channel=sys.argv[1]), robot_transport="unix"))
    s.robot_process.report_path = sys.argv[2]
    s.start()
    print(s.robot_process.pid, flush=True)
    s.robot_process._conn.send("truth")       # a request in flight (the recorder asks at 50 Hz) ...
    os.kill(os.getpid(), signal.SIGKILL)      # ... and the host dies before reading its answer
""")


def test_the_orphaned_robot_reports_even_when_the_host_dies_asking(virtual_channel, tmp_path):
    report = tmp_path / "robot-after-host.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    host = subprocess.Popen([sys.executable, "-c", HOST_DIES_ASKING, virtual_channel, str(report)],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        robot = int(host.stdout.readline())
        host.wait(10)
        assert _gone(robot)
    finally:
        host.kill()
    assert report.exists(), "the robot's answer to its dead host failed and it wrote no report"
    assert json.loads(report.read_text())["pid"] == robot


def test_the_report_path_cannot_change_under_a_running_robot(virtual_channel):
    system = System(SystemSettings(sim=SimMode.REALTIME, bus=BusConfig(channel=virtual_channel),
                                   robot_transport="unix"))
    system.start()
    try:
        with pytest.raises(RobotProcessError, match="before start"):
            system.robot_process.report_path = "/tmp/elsewhere.json"
        assert system.robot_process.alive
    finally:
        system.stop()


def test_a_reset_service_keeps_the_robots_after_host_report_path(tmp_path):
    # POST /sim/reset builds a fresh System: its robot process must still know where to write its report
    # if the host dies (the report path was only set at the service's first start).
    import asyncio

    from mrr_hil.service.service import ROBOT_AFTER_HOST_FILE, Service
    from mrr_hil.service.settings import ServiceSettings
    svc = Service(ServiceSettings(sim="realtime", data_dir=tmp_path, channel=f"reset-{os.getpid()}",
                                  api_token="t", realtime_priority=None, http_realtime_priority=None))

    async def main():
        await svc.start()
        try:
            want = tmp_path / ROBOT_AFTER_HOST_FILE
            assert svc.system.robot_process.report_path == want
            first = svc.system.robot_process.pid
            await svc.reset_sim()
            assert svc.system.robot_process.pid != first and svc.system.robot_process.alive
            assert svc.system.robot_process.report_path == want
        finally:
            await svc.stop()

    asyncio.run(main())
