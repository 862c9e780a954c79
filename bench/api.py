"""API latency under load, and what that load does to the control loop.

    .venv/bin/python bench/api.py                     # 10 s idle, 10 s at 200 req/s of GET /joints
    .venv/bin/python bench/api.py --seconds 5 --rate 100 --json

The service runs in this process as it does in production: uvicorn on 127.0.0.1 (a free port), the
control loop on its thread at its rate, the emulated robot in real time in a process of its own
(sim.robot_process, over vcan0 or the unixdgram bus; the README's table predates that: the robot then
shared this process' GIL).
A separate process (so its own Python work does not compete for this process' GIL) sends
GET /joints at a steady rate from --concurrency keep-alive connections, bounded by --seconds and
--max-requests, loopback only.  Reported side by side: the loop's wake-up lateness (p50/p99/max),
overruns and missed deadlines over the idle phase and over the loaded phase; the API's latency
p50/p99/max and the rate achieved; and the latency of one POST /estop sent near the end of the
loaded phase.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

TOKEN = "bench-token"


# ------------------------------------------------------------------ the load process
def _worker(url: str, rate: float, seconds: float, max_requests: int, concurrency: int) -> None:
    import httpx

    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    t0 = time.perf_counter() + 0.2
    per = max(1, max_requests // concurrency)

    def run(k: int) -> None:
        with httpx.Client(base_url=url, timeout=5.0) as c:
            c.get("/health")
            for i in range(per):
                due = t0 + (i * concurrency + k) / rate
                if due - t0 > seconds:
                    break
                d = due - time.perf_counter()
                if d > 0:
                    time.sleep(d)
                s = time.perf_counter()
                try:
                    ok = c.get("/joints").status_code == 200
                except httpx.HTTPError:
                    ok = False
                e = time.perf_counter() - s
                with lock:
                    lat.append(e)
                    errors[0] += not ok

    ths = [threading.Thread(target=run, args=(k,)) for k in range(concurrency)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    wall = time.perf_counter() - t0
    print(json.dumps({"latencies_s": lat, "errors": errors[0], "wall_s": wall}))


# ------------------------------------------------------------------ the bench
def _summary_us(a) -> dict[str, float]:
    a = np.asarray(a, float) * 1e6
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


def _loop_window(stats, c0: int, c1: int):
    """Lateness samples (s) of cycles c0..c1-1 from the loop's ring buffer."""
    n = min(c1 - c0, stats.window)
    idx = np.arange(c1 - n, c1) % stats.window
    return stats._late[idx].copy()


class _Phase:
    def __init__(self, loop):
        self.loop = loop

    def __enter__(self):
        s = self.loop.stats
        self.c0, self.o0, self.m0 = s.cycles, s.overruns, s.missed
        self.t0 = time.perf_counter()
        return self

    def stop(self):
        s = self.loop.stats
        self.wall = time.perf_counter() - self.t0
        self.cycles = s.cycles - self.c0
        self.late = _summary_us(_loop_window(s, self.c0, s.cycles))
        self.overruns, self.missed = s.overruns - self.o0, s.missed - self.m0

    def __exit__(self, *exc):
        if not hasattr(self, "late"):
            self.stop()

    def row(self) -> dict:
        return {"cycles": self.cycles, "rate_hz": self.cycles / self.wall, "lateness_us": self.late,
                "overruns": self.overruns, "missed_deadlines": self.missed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase (idle, loaded), s")
    ap.add_argument("--rate", type=float, default=200.0, help="GET /joints per second in the loaded phase")
    ap.add_argument("--concurrency", type=int, default=4, help="keep-alive connections of the load")
    ap.add_argument("--max-requests", type=int, default=20_000, help="upper bound of requests sent")
    ap.add_argument("--loop-rate", type=float, default=500.0, help="control rate, Hz")
    ap.add_argument("--rt-priority", default="default", metavar="N|none",
                    help="the loop thread's SCHED_FIFO priority (default: the service's, 50; none: normal)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--_worker", nargs=5, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._worker:
        url, rate, secs, maxr, conc = a._worker
        _worker(url, float(rate), float(secs), int(maxr), int(conc))
        return 0
    if a.seconds > 120 or a.max_requests > 200_000 or a.rate > 5000:
        ap.error("bounded: --seconds <= 120, --max-requests <= 200000, --rate <= 5000")

    import httpx
    import uvicorn

    from api.app import create_app
    from mrr_hil.service import Service
    from mrr_hil.settings import ServiceSettings

    load0 = os.getloadavg()[0]
    data = tempfile.mkdtemp(prefix="mrr-hil-bench-")
    settings = ServiceSettings(sim="realtime", data_dir=data, channel=f"bench-{os.getpid()}", api_token=TOKEN,
                               rate_hz=a.loop_rate, host="127.0.0.1",
                               **({} if a.rt_priority == "default" else
                                  {"realtime_priority": None if a.rt_priority == "none" else int(a.rt_priority)}))
    service = Service(settings)
    server = uvicorn.Server(uvicorn.Config(create_app(service), host="127.0.0.1", port=0, log_level="warning",
                                           lifespan="on", access_log=False))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        if not th.is_alive():
            print("the service did not start", file=sys.stderr)
            return 1
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    loop = service.system.loop
    fifo = bool(loop._thread is not None and loop._thread.realtime_set)
    try:
        time.sleep(1.0)                                   # let the loop and the robot settle
        with _Phase(loop) as idle:
            time.sleep(a.seconds)
        worker = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--_worker", url, str(a.rate),
                                   str(a.seconds), str(a.max_requests), str(a.concurrency)],
                                  stdout=subprocess.PIPE, text=True)
        time.sleep(0.5)                                  # the worker's imports and connections
        estop_s = None
        with _Phase(loop) as loaded:
            time.sleep(a.seconds * 0.9)
            loaded.stop()                                 # the loop figures end before the e-stop
            with httpx.Client(base_url=url, timeout=5.0) as c:
                s = time.perf_counter()
                r = c.post("/estop", json={"reason": "bench"})
                estop_s = time.perf_counter() - s
                assert r.status_code == 200, r.text
                out, _ = worker.communicate(timeout=a.seconds + 30)
                c.post("/estop/reset", headers={"Authorization": f"Bearer {TOKEN}"})
        w = json.loads(out)
    finally:
        server.should_exit = True
        th.join(30)

    api_lat = _summary_us(w["latencies_s"])
    result = {
        "loop_rate_hz": a.loop_rate, "request_rate": a.rate, "concurrency": a.concurrency, "seconds": a.seconds,
        "idle": idle.row(), "loaded": loaded.row(),
        "api_get_joints_us": api_lat, "api_errors": w["errors"],
        "api_achieved_rate": len(w["latencies_s"]) / max(1e-9, w["wall_s"]),
        "estop_under_load_us": None if estop_s is None else estop_s * 1e6,
        "cpus": os.cpu_count(), "loadavg_1min_at_start": load0, "loadavg_1min_at_end": os.getloadavg()[0],
        "loop_sched_fifo": fifo,
        "realtime_priority": settings.realtime_priority,
    }
    if a.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"API benchmark: loop at {a.loop_rate:g} Hz (emulated robot, real time, virtual bus), "
          f"GET /joints at {a.rate:g} req/s from {a.concurrency} connections, {a.seconds:g} s per phase, "
          f"{os.cpu_count()} CPUs, loop SCHED_FIFO "
          f"{settings.realtime_priority if result['loop_sched_fifo'] else 'off'}, "
          f"load average {load0:.1f} -> {result['loadavg_1min_at_end']:.1f} "
          "(other work on the machine shows in every figure)\n")
    print("| phase  | loop cycles/s | lateness p50 us | p99 us | max us | overruns | missed |")
    print("|--------|--------------:|----------------:|-------:|-------:|---------:|-------:|")
    for name, ph in (("idle", result["idle"]), ("loaded", result["loaded"])):
        l = ph["lateness_us"]
        print(f"| {name:6} | {ph['rate_hz']:13.1f} | {l['p50']:15.0f} | {l['p99']:6.0f} | {l['max']:6.0f} "
              f"| {ph['overruns']:8d} | {ph['missed_deadlines']:6d} |")
    print()
    print("| API (loaded phase)  | p50 ms | p99 ms | max ms | requests | errors | achieved req/s |")
    print("|---------------------|-------:|-------:|-------:|---------:|-------:|---------------:|")
    print(f"| GET /joints         | {api_lat['p50'] / 1e3:6.2f} | {api_lat['p99'] / 1e3:6.2f} | "
          f"{api_lat['max'] / 1e3:6.2f} | {api_lat['n']:8d} | {w['errors']:6d} | {result['api_achieved_rate']:14.1f} |")
    if estop_s is not None:
        print(f"| POST /estop (1, under load) | {estop_s * 1e3:.2f} ms |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
