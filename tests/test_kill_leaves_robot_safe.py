"""`kill -9` of the service while the robot moves: the emulated robot, a process of its own as a real
robot is separate hardware, is left to its modules' watchdogs; they brake it, and it says so.

The service runs as `make run` starts it (the robot in real time, its own process).  The kill comes
while the task drives the arm (the approach: joints ACTIVE, brakes released).  The orphaned robot
watches itself for a second (sim.robot_process.after_host_report) and the next service on the same
data directory shows that report in /health beside the interrupted task.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from mrr_hil.service.service import ROBOT_AFTER_HOST_FILE
from realtime_gate import MIN_HEADROOM, robot_headroom

REPO = Path(__file__).resolve().parent.parent
TOKEN = "kill-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

pytestmark = [pytest.mark.timeout(240), pytest.mark.realtime]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(data: Path, port: int, log) -> subprocess.Popen:
    env = {**os.environ, "MRR_HIL_API_TOKEN": TOKEN, "PYTHONPATH": str(REPO)}
    env.pop("MRR_HIL_SIM", None)          # the default: the robot in real time, in its own process
    return subprocess.Popen([sys.executable, "-m", "mrr_hil", "serve", "--port", str(port), "--data-dir",
                             str(data), "--log-level", "warning"], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=log)


def _wait_up(url: str, proc: subprocess.Popen, err: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert proc.poll() is None, err.read_text()
        assert time.monotonic() < deadline, "mrr-hil serve did not come up"
        time.sleep(0.1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _start_moving(url: str, attempts: int = 3) -> str:
    """An opening into its approach (the arm moving on active joints); its id.  On a busy machine the
    real-time loop can safe-stop on stale feedback before or during that (issue 16's trips): then
    clear it as an operator would and try again, since what is tested is what follows the kill."""
    why = []
    for _ in range(attempts):
        if httpx.get(url + "/health").json()["loop"]["safe_stopped"]:
            httpx.post(url + "/estop/reset", headers=AUTH)
        r = httpx.post(url + "/tasks/open-door", json={}, headers=AUTH)
        if r.status_code != 202:
            why.append(r.text)
            time.sleep(0.5)
            continue
        tid = r.json()["id"]
        deadline = time.monotonic() + 60
        while (t := httpx.get(f"{url}/tasks/{tid}").json())["phase"] in (None, "prepare") and \
                t["status"] in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)                    # into the approach
        t = httpx.get(f"{url}/tasks/{tid}").json()
        if t["status"] == "running" and t["phase"] == "approach":
            return tid
        why.append(f"{t['status']} in {t['phase']}: {t['message']}")
        httpx.post(f"{url}/tasks/{tid}/cancel", headers=AUTH)
        deadline = time.monotonic() + 30
        while httpx.get(f"{url}/tasks/{tid}").json()["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, "the task did not end after its cancel"
            time.sleep(0.1)
    pytest.fail(f"no opening reached its approach in {attempts} tries: {why}")


def test_kill_9_mid_motion_leaves_the_robot_braked_and_reported(tmp_path):
    # The robot must be driven when the host dies: in real time, which a machine slowed several times
    # by its neighbours cannot hold at 500 Hz (the loop safe-stops, braking the arm before the kill).
    headroom = robot_headroom()
    if headroom < MIN_HEADROOM:
        pytest.skip(f"the emulated robot runs at {headroom:.2f}x real time in lockstep on this machine now "
                    f"(needs >= {MIN_HEADROOM}x for 500 Hz in real time beside the host): too slow for the test")
    data = tmp_path / "data"
    data.mkdir()
    err = tmp_path / "serve.stderr"
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    with err.open("wb") as log:
        proc = _serve(data, port, log)
    try:
        _wait_up(url, proc, err)
        robot = httpx.get(url + "/health").json()["robot_process"]
        assert robot and robot["alive"], robot
        tid = _start_moving(url)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    report_file = data / ROBOT_AFTER_HOST_FILE
    deadline = time.monotonic() + 20
    while not report_file.exists():
        assert time.monotonic() < deadline, f"the orphaned robot wrote no report; stderr:\n{err.read_text()[-4000:]}"
        time.sleep(0.05)
    report = json.loads(report_file.read_text())
    print(json.dumps({k: report[k] for k in ("safe", "safe_after_ms", "watchdog_s", "sim_time_watched_s")}))
    # The host was driving: some joint's brake was released when it died, and after it every node went safe.
    released = [n for n, v in report["at_host_death"].items() if n != "base" and not v["brake"]]
    assert released, report["at_host_death"]
    assert report["safe"], report["final"]
    for name in released:
        node = report["final"][name]
        assert node["brake"] and "WATCHDOG" in node["faults"], (name, node)
        # the module's own watchdog (50 ms) acted, not a timeout of ours: well inside the watched second
        assert report["safe_after_ms"][name] is not None and report["safe_after_ms"][name] < 500, report
    assert report["sim_time_watched_s"] > 0.5          # the robot kept running, unattended
    deadline = time.monotonic() + 10
    while _alive(report["pid"]):                        # and then went away by itself
        assert time.monotonic() < deadline, f"the orphaned robot (pid {report['pid']}) did not exit"
        time.sleep(0.05)

    # The next service on the same data: the task interrupted, the robot's report in /health.
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    with err.open("ab") as log:
        proc = _serve(data, port, log)
    try:
        _wait_up(url, proc, err)
        health = httpx.get(url + "/health").json()
        assert health["interrupted_at_start"] == [tid]
        assert health["robot_after_last_host"] == report
        assert httpx.get(f"{url}/tasks/{tid}").json()["status"] == "interrupted"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
