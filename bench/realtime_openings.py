"""Openings in a row through the HTTP API, in real time, the emulated robot in its own process.

    .venv/bin/python bench/realtime_openings.py                   # 5 at 500 Hz, then 5 at 1 kHz on CAN FD
    .venv/bin/python bench/realtime_openings.py --mode 500 --n 1 --body '{"target_angle_deg": 45, "calibrate_odometry": false}'
                                                                  # what CI runs (tests/test_realtime_openings.py)
    .venv/bin/python bench/realtime_openings.py --json

For each mode the service is started as `make run` starts it (its own process: `python -m mrr_hil
serve`, sim realtime, a temporary data dir, MRR_HIL_API_TOKEN set, a free port), and then, --n times:
POST /sim/reset (the door closed and the robot at its start again; not before the first), POST
/tasks/open-door {} (or --body's JSON), GET /tasks/{id} until it ends, and GET /health (the loop's timing over the task's
cycles and the robot process' ground truth) and GET /joints (module faults).  Per opening it prints
the outcome, the message, the true door angle (the plant's) and the host's estimate, the duration,
the loop's lateness p50/p99/max and overruns over the opening, the module faults and whether the
loop tripped on stale feedback.  Modes: 500 (classic CAN) and 1000fd (`--rate 1000 --fd`: classic
CAN cannot carry 1 kHz, the bus-load model refuses it).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "bench-realtime-openings"
MODES = {"500": ["--rate", "500"], "1000fd": ["--rate", "1000", "--fd"]}
TERMINAL = {"succeeded", "failed", "cancelled", "interrupted"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """`python -m mrr_hil serve` in a process of its own."""

    def __init__(self, mode: str, data_dir: Path, extra: list[str] | None = None, log_path: Path | None = None):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ, MRR_HIL_API_TOKEN=TOKEN,
                   PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
        for k in list(env):            # nothing of the caller's service settings leaks in
            if k.startswith("MRR_HIL_") and k != "MRR_HIL_API_TOKEN":
                env.pop(k)
        self.log_path = log_path or data_dir / "serve.log"
        self._log = open(self.log_path, "w")
        cmd = [sys.executable, "-m", "mrr_hil", "serve", "--port", str(self.port), "--data-dir", str(data_dir),
               "--log-level", "warning", *MODES[mode], *(extra or [])]
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=str(ROOT))

    def wait_ready(self, client, timeout: float = 90.0) -> dict:
        h = _wait_healthy(client, self.url, timeout, check=self._check_alive)
        if not h.get("ok"):
            raise RuntimeError(f"the service did not become healthy within {timeout:g} s: {h}")
        return h

    def _check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"the service exited ({self.proc.returncode}): {self.log_tail()}")

    def log_tail(self, n: int = 20) -> str:
        try:
            return "".join(self.log_path.read_text().splitlines(True)[-n:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()       # uvicorn's graceful shutdown: the loop brakes, the robot stops
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


def _wait_healthy(client, url: str, timeout: float = 30.0, check=None) -> dict:
    """The first healthy /health answer within timeout, else the last answer; check() each try."""
    end = time.monotonic() + timeout
    h: dict = {}
    while time.monotonic() < end:
        if check is not None:
            check()
        try:
            r = client.get(f"{url}/health")
            h = r.json()
            if r.status_code == 200 and h.get("ok"):
                return h
        except Exception:
            pass
        time.sleep(0.2)
    return h


def one_opening(client, url: str, timeout: float = 300.0, body: dict | None = None) -> dict:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    t0 = time.monotonic()
    r = client.post(f"{url}/tasks/open-door", json=body or {}, headers=auth)
    tid, task = None, {}
    if r.status_code != 202:
        task = {"status": "refused", "message": f"{r.status_code}: {r.text[:300]}"}
    else:
        tid = r.json()["id"]
    while tid is not None and time.monotonic() - t0 < timeout:
        task = client.get(f"{url}/tasks/{tid}").json()
        if task.get("status") in TERMINAL:
            break
        time.sleep(0.5)
    duration = time.monotonic() - t0
    health = client.get(f"{url}/health").json()
    joints = client.get(f"{url}/joints").json()
    last = health.get("last_task") or {}
    if tid is None or last.get("id") != tid:
        last = {"robot": health.get("robot_process") or {}}
    loop = last.get("loop") or {}
    robot = last.get("robot") or {}
    errors = task.get("errors") or []
    msg = task.get("message") or ""
    if errors:
        msg = "; ".join(f"{e.get('phase')}: {e.get('detail')}" for e in errors)
    safe = health.get("loop", {}).get("safe_stop_reason") or ""
    tripped_at = health.get("loop", {}).get("safe_stop_at_monotonic")
    faults = {j["name"]: j["faults"] for j in joints if j.get("faults")}
    true_angle = robot.get("door_angle_rad")
    stats = robot.get("stats") or {}
    return {
        "id": tid, "outcome": task.get("status", "timeout"), "message": msg, "duration_s": round(duration, 1),
        "mcap": None if tid is None else mcap_summary(client, url, tid),
        "door_true_deg": None if true_angle is None else round(true_angle * 180 / 3.141592653589793, 2),
        "door_host_deg": task.get("door_angle_deg"),
        "lateness_us": loop.get("lateness_us"), "compute_us": loop.get("compute_us"), "overruns": loop.get("overruns"),
        "missed_deadlines": loop.get("missed_deadlines"), "cycles": loop.get("cycles"), "rate_hz": loop.get("rate_hz"),
        "module_faults": faults, "stale_trip": "stale" in (safe + " " + msg).lower(), "safe_stop_reason": safe or None,
        "robot_max_lag_ms": None if "max_lag_s" not in stats else round(stats["max_lag_s"] * 1e3, 2),
        # stalls of the robot's process beyond its catch-up, which its plant sat out (sim.emulator)
        "robot_pauses": stats.get("pauses"),
        "robot_paused_ms": None if "paused_s" not in stats else round(stats["paused_s"] * 1e3, 1),
        "robot_realtime_set": robot.get("realtime_set"),
        "robot_stall_before_trip_ms": stall_before(stats.get("stalls") or [], tripped_at),
    }


def stall_before(stalls: list, tripped_at: float | None, window_s: float = 0.1) -> float | None:
    """The longest stall of the robot's process (its (end, length) on the machine's monotonic clock) that
    overlapped the `window_s` before the loop's safe stop; None without a trip, 0.0 if none did."""
    if tripped_at is None:
        return None
    near = [length for end, length in stalls if end >= tripped_at - window_s and end - length <= tripped_at]
    return round(max(near, default=0.0) * 1e3, 1)


def mcap_summary(client, url: str, tid: str) -> dict:
    """The task's recording.mcap: its size and message count per topic (from the file's summary)."""
    import io
    from mcap.reader import make_reader
    deadline = time.monotonic() + 60.0
    while True:             # 409 while the file is built, a few seconds after the task's end
        r = client.get(f"{url}/tasks/{tid}/recording.mcap")
        if r.status_code != 409 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    if r.status_code != 200:
        return {"error": f"{r.status_code}: {r.text[:200]}"}
    s = make_reader(io.BytesIO(r.content)).get_summary()
    return {"size_mb": round(len(r.content) / 1e6, 2),
            "counts": {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}}


def run_mode(mode: str, n: int, extra: list[str] | None = None, verbose: bool = True, keep: Path | None = None,
             body: dict | None = None) -> dict:
    """n openings on one service in `mode`; body: the POST /tasks/open-door request (None: {}, the default task)."""
    import httpx
    tmp = tempfile.TemporaryDirectory(prefix=f"mrr-rt-{mode}-")
    data = Path(tmp.name)
    svc = Service(mode, data, extra)
    out: dict = {"mode": mode, "args": MODES[mode] + (extra or []), "body": body or {}, "openings": []}
    try:
        with httpx.Client(timeout=30.0) as c:
            h = svc.wait_ready(c)
            out["bus"] = h.get("bus")
            rp = h.get("robot_process") or {}
            out["robot_pid"], out["robot_realtime_set"] = rp.get("pid"), rp.get("realtime_set")
            out["cpu_latency"] = (h.get("loop") or {}).get("cpu_latency")     # the PM QoS request (docs/sim.md)
            if verbose:
                print(f"[{mode}] service up on {svc.url}, bus {out['bus']}, robot process {out['robot_pid']}, "
                      f"CPU wake-up latency {_latency_text(out['cpu_latency'])}", file=sys.stderr, flush=True)
            for i in range(n):
                if i > 0:
                    r = c.post(f"{svc.url}/sim/reset", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=120.0)
                    if r.status_code != 200:
                        out["openings"].append({"outcome": "reset failed", "message": r.text[:300]})
                        break
                    _wait_healthy(c, svc.url)
                row = one_opening(c, svc.url, body=body)
                out["openings"].append(row)
                if verbose:
                    print(f"[{mode}] {i + 1}/{n} " + _line(row), file=sys.stderr, flush=True)
    except Exception as exc:
        out["error"] = f"{exc!r}; log: {svc.log_tail()}"
    finally:
        svc.stop()
        if keep is not None:
            keep.write_text(svc.log_path.read_text() if svc.log_path.exists() else "")
        tmp.cleanup()
    out["succeeded"] = sum(o.get("outcome") == "succeeded" for o in out["openings"])
    return out


def _latency_text(req: dict | None) -> str:
    if req is None:
        return "not asked for (the machine's idle policy)"
    if req.get("held"):
        return f"<= {req.get('requested_us')} us (held)"
    return f"<= {req.get('requested_us')} us NOT held: {req.get('error')}"


def _line(o: dict) -> str:
    lat = o.get("lateness_us") or {}
    f = (lambda v: "-" if v is None else f"{v:.0f}")
    return (f"{o.get('outcome'):9s} {o.get('duration_s', 0):5.1f} s  door true {o.get('door_true_deg')} deg "
            f"(host {None if o.get('door_host_deg') is None else round(o['door_host_deg'], 1)})  "
            f"lateness p50/p99/max {f(lat.get('p50'))}/{f(lat.get('p99'))}/{f(lat.get('max'))} us  "
            f"compute p99/max {f((o.get('compute_us') or {}).get('p99'))}/{f((o.get('compute_us') or {}).get('max'))} us  "
            f"overruns {o.get('overruns')}  faults {o.get('module_faults') or 'none'}  "
            f"stale {'YES' if o.get('stale_trip') else 'no'}  robot lag max {o.get('robot_max_lag_ms')} ms"
            f" (sat out {o.get('robot_pauses')}x, {o.get('robot_paused_ms')} ms)"
            + ("" if o.get("robot_stall_before_trip_ms") is None
               else f"  robot stalled {o['robot_stall_before_trip_ms']} ms before the trip")
            + (f"  | {o['message']}" if o.get("outcome") != "succeeded" and o.get("message") else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5, help="openings per mode (default 5)")
    ap.add_argument("--mode", action="append", choices=sorted(MODES), help="500 and/or 1000fd (default both)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--body", type=json.loads, default=None,
                    help="the open-door request as JSON (default {}: the whole default opening)")
    ap.add_argument("serve_args", nargs="*", help="extra `mrr-hil serve` options (after --)")
    a = ap.parse_args(argv)
    if a.body is not None and not isinstance(a.body, dict):
        ap.error(f"--body must be a JSON object, got {a.body!r}")
    results = [run_mode(m, a.n, a.serve_args, verbose=not a.json, body=a.body) for m in (a.mode or ["500", "1000fd"])]
    if a.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            print(f"== {r['mode']} ({' '.join(r['args'])}), body {json.dumps(r['body'])}, bus {r.get('bus')}, "
                  f"CPU wake-up latency {_latency_text(r.get('cpu_latency'))}: "
                  f"{r['succeeded']}/{len(r['openings'])} "
                  f"succeeded" + (f"; error: {r['error']}" if r.get("error") else ""))
            for i, o in enumerate(r["openings"]):
                print(f"  {i + 1}. " + _line(o))
    return 0 if all(r["succeeded"] == a.n for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
