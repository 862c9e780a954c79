"""API latency under load, the e-stop's latency, and what that load does to the control loop.

    .venv/bin/python bench/api.py                  # idle phase, then 200 req/s of GET /joints; 100 e-stops in each
    .venv/bin/python bench/api.py --seconds 5 --rate 100 --estops 20 --json

The service runs in this process as it does in production: uvicorn on 127.0.0.1 (a free port, the
service's arrival-stamping HTTP protocol), the control loop on its thread at its rate, the emulated
robot in real time in a process of its own (sim.robot_process, over vcan0 or the unixdgram bus).  Separate processes (so their Python work does not
compete for this process' GIL), loopback only, every loop bounded in count and time:

- the load: GET /joints at a steady --rate from --concurrency keep-alive connections, bounded by
  the phase's length and --max-requests;
- the e-stops: --estops POST /estop at --estop-rate per second, each followed by an authenticated
  POST /estop/reset so the next one is real, spread over the phase.

Two phases, side by side: idle (e-stops only) and loaded (e-stops while the load runs); each lasts
--seconds or as long as its e-stops take, whichever is longer.  Reported per phase: the e-stop's
server-side latency (the response's `bus_latency_ms`: the request read from the socket -> the
ESTOP frame's send returned), the client's send -> frame sent (the response's `sent_monotonic`
minus the client's monotonic clock before the request: the same CLOCK_MONOTONIC), the client's
round trip; the GET /joints latency; the loop's wake-up lateness (p50/p99/max), overruns and missed
deadlines.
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
# This file is bench/api.py: with bench/ on sys.path first, `import api` would find it, not the package.
sys.path[:] = [ROOT] + [p for p in sys.path if os.path.abspath(p or ".") not in (ROOT, os.path.dirname(__file__))]

import numpy as np  # noqa: E402

TOKEN = "bench-token"


# ------------------------------------------------------------------ the clients (separate processes)
class _RawClient:
    """HTTP/1.1 over one keep-alive socket, requests encoded before the clock is read: the client's
    `sent` stamp is taken just before the bytes go into the socket (no client library in between)."""

    def __init__(self, url: str):
        host, port = url.rsplit("//", 1)[1].split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    @staticmethod
    def encode(method: str, path: str, body: bytes = b"", headers: dict[str, str] | None = None) -> bytes:
        h = {"Host": "127.0.0.1", "Content-Type": "application/json", "Content-Length": str(len(body)),
             **(headers or {})}
        return (f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items()) + "\r\n").encode() + body

    def request(self, raw: bytes) -> tuple[int, bytes, float, float]:
        """(status, body, monotonic just before sendall, monotonic once the whole response is read)."""
        t0 = time.monotonic()
        self.sock.sendall(raw)
        while b"\r\n\r\n" not in self.buf:
            self._more()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        n = next(int(v) for k, v in (ln.split(":", 1) for ln in lines[1:]) if k.strip().lower() == "content-length")
        while len(self.buf) < n:
            self._more()
        body, self.buf = self.buf[:n], self.buf[n:]
        return status, body, t0, time.monotonic()

    def _more(self) -> None:
        d = self.sock.recv(65536)
        if not d:
            raise ConnectionError("the server closed the connection")
        self.buf += d

    def close(self) -> None:
        self.sock.close()


# ------------------------------------------------------------------ the load process
def _worker(url: str, rate: float, seconds: float, max_requests: int, concurrency: int) -> None:
    """GET /joints at `rate` from `concurrency` keep-alive connections (raw HTTP/1.1: the client's own
    cost stays small, so the rate asked for is the rate sent), bounded by `seconds` and max_requests."""
    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    t0 = time.perf_counter() + 0.2
    per = max(1, max_requests // concurrency)
    raw = _RawClient.encode("GET", "/joints")

    def run(k: int) -> None:
        c = _RawClient(url)
        try:
            c.request(_RawClient.encode("GET", "/health"))
            for i in range(per):
                due = t0 + (i * concurrency + k) / rate
                if due - t0 > seconds or time.perf_counter() - t0 > seconds + 5.0:   # bounded in count and time
                    break
                d = due - time.perf_counter()
                if d > 0:
                    time.sleep(d)
                try:
                    status, _, s, e = c.request(raw)
                    ok = status == 200
                except OSError:
                    ok, s, e = False, 0.0, 0.0
                with lock:
                    lat.append(e - s)
                    errors[0] += not ok
                if not ok:
                    c.close()
                    c = _RawClient(url)
        finally:
            c.close()

    ths = [threading.Thread(target=run, args=(k,)) for k in range(concurrency)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    wall = time.perf_counter() - t0
    print(json.dumps({"latencies_s": lat, "errors": errors[0], "wall_s": wall}))


# ------------------------------------------------------------------ the e-stop process
def _estop_worker(url: str, n: int, rate: float, token: str, seconds: float) -> None:
    """n e-stops at `rate` per second, each followed by a reset; bounded by n and by `seconds`.
    At SCHED_FIFO 20 where permitted (below the service's threads): the client's own scheduling on a
    busy machine should not show in its figures."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        fifo = True
    except (AttributeError, PermissionError, OSError):
        fifo = False
    rows: list[dict] = []
    reset_failures = 0
    reset = _RawClient.encode("POST", "/estop/reset", headers={"Authorization": f"Bearer {token}"})
    end = time.monotonic() + seconds
    c = _RawClient(url)
    try:
        c.request(_RawClient.encode("GET", "/health"))
        t0 = time.monotonic() + 0.1
        for i in range(n):
            raw = _RawClient.encode("POST", "/estop", json.dumps({"reason": f"bench {i}"}).encode())
            d = t0 + i / rate - time.monotonic()
            if d > 0:
                time.sleep(d)
            if time.monotonic() > end:
                break
            status, body, s, e = c.request(raw)
            b = json.loads(body) if status == 200 else {}
            rows.append({"status": status, "rtt_s": e - s, "client_to_bus_s":
                         None if b.get("sent_monotonic") is None else b["sent_monotonic"] - s,
                         "bus_latency_ms": b.get("bus_latency_ms"), "arrival": b.get("arrival"),
                         "sent_in": b.get("sent_in")})
            for _ in range(20):                            # the loop clears its safe stop within a few cycles
                if c.request(reset)[0] == 200:
                    break
                reset_failures += 1
                time.sleep(0.02)
    finally:
        c.close()
    print(json.dumps({"estops": rows, "reset_failures": reset_failures, "client_fifo": fifo}))


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), *args], stdout=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen, timeout: float) -> dict:
    """A worker's JSON; the worker is killed if it overruns (each bounds itself in count and time)."""
    try:
        return json.loads(p.communicate(timeout=timeout)[0])
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise RuntimeError(f"a bench worker overran {timeout:g} s and was killed") from None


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


def _estop_summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] == 200]

    def ms(vals):
        a = np.asarray([v for v in vals if v is not None], float)
        if a.size == 0:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
                "n": int(a.size)}
    return {"n": len(rows), "errors": len(rows) - len(ok),
            "arrival": sorted({r["arrival"] for r in ok if r["arrival"]}),
            "sent_in": {k: sum(r["sent_in"] == k for r in ok) for k in sorted({r["sent_in"] for r in ok if r["sent_in"]})},
            "server_bus_latency_ms": ms(r["bus_latency_ms"] for r in ok),
            "client_send_to_bus_ms": ms(None if r["client_to_bus_s"] is None else r["client_to_bus_s"] * 1e3
                                        for r in ok),
            "client_round_trip_ms": ms(r["rtt_s"] * 1e3 for r in ok)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="least length of each phase (idle, loaded), s")
    ap.add_argument("--rate", type=float, default=200.0, help="GET /joints per second in the loaded phase")
    ap.add_argument("--concurrency", type=int, default=4, help="keep-alive connections of the load")
    ap.add_argument("--max-requests", type=int, default=20_000, help="upper bound of requests sent")
    ap.add_argument("--estops", type=int, default=100, help="POST /estop (each then reset) per phase")
    ap.add_argument("--estop-rate", type=float, default=5.0, help="e-stops per second")
    ap.add_argument("--loop-rate", type=float, default=500.0, help="control rate, Hz")
    ap.add_argument("--rt-priority", default="default", metavar="N|none",
                    help="the loop thread's SCHED_FIFO priority (default: the service's, 50; none: normal)")
    ap.add_argument("--http-rt-priority", default="default", metavar="N|none",
                    help="the HTTP thread's SCHED_FIFO priority (default: the service's, 30; none: normal)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--_worker", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument("--_estop_worker", nargs=5, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._worker:
        url, rate, secs, maxr, conc = a._worker
        _worker(url, float(rate), float(secs), int(maxr), int(conc))
        return 0
    if a._estop_worker:
        url, n, rate, token, secs = a._estop_worker
        _estop_worker(url, int(n), float(rate), token, float(secs))
        return 0
    if a.seconds > 120 or a.max_requests > 200_000 or a.rate > 5000 or a.estops > 1000 or not 0 < a.estop_rate <= 50:
        ap.error("bounded: --seconds <= 120, --max-requests <= 200000, --rate <= 5000, --estops <= 1000, "
                 "0 < --estop-rate <= 50")

    import uvicorn

    from api.app import create_app
    from api.server import server_config
    from mrr_hil.service.service import Service
    from mrr_hil.service.settings import ServiceSettings

    phase_s = max(a.seconds, a.estops / a.estop_rate + 0.5)
    load0 = os.getloadavg()[0]
    data = tempfile.mkdtemp(prefix="mrr-hil-bench-")
    settings = ServiceSettings(sim="realtime", data_dir=data, channel=f"bench-{os.getpid()}", api_token=TOKEN,
                               rate_hz=a.loop_rate, host="127.0.0.1",
                               **({} if a.rt_priority == "default" else
                                  {"realtime_priority": None if a.rt_priority == "none" else int(a.rt_priority)}),
                               **({} if a.http_rt_priority == "default" else
                                  {"http_realtime_priority": None if a.http_rt_priority == "none"
                                   else int(a.http_rt_priority)}))
    service = Service(settings)
    server = uvicorn.Server(server_config(create_app(service), host="127.0.0.1", port=0, log_level="warning",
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
    bus_name = f"{service.system.settings.bus.interface}:{service.system.settings.bus.channel}"
    fifo = bool(loop._thread is not None and loop._thread.realtime_set)
    http_fifo = service.http_realtime
    switch_interval = sys.getswitchinterval()
    estop_args = [str(a.estops), str(a.estop_rate), TOKEN, str(phase_s + 5)]
    timeout = phase_s + 60
    procs: list[subprocess.Popen] = []
    try:
        time.sleep(1.0)                                   # let the loop and the robot settle
        with _Phase(loop) as idle:
            ew = _spawn("--_estop_worker", url, *estop_args)
            procs.append(ew)
            time.sleep(phase_s)
            idle.stop()
            e_idle = _result(ew, timeout)
        worker = _spawn("--_worker", url, str(a.rate), str(phase_s + 0.5), str(a.max_requests), str(a.concurrency))
        procs.append(worker)
        time.sleep(0.5)                                  # the worker's imports and connections
        with _Phase(loop) as loaded:
            ew = _spawn("--_estop_worker", url, *estop_args)
            procs.append(ew)
            time.sleep(phase_s)
            loaded.stop()
            e_loaded = _result(ew, timeout)
            w = _result(worker, timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        server.should_exit = True
        th.join(30)

    api_lat = _summary_us(w["latencies_s"])
    result = {
        "loop_rate_hz": a.loop_rate, "request_rate": a.rate, "concurrency": a.concurrency, "phase_s": phase_s,
        "estops_per_phase": a.estops, "estop_rate": a.estop_rate,
        "idle": {**idle.row(), "estop": _estop_summary(e_idle["estops"]), "reset_retries": e_idle["reset_failures"]},
        "loaded": {**loaded.row(), "estop": _estop_summary(e_loaded["estops"]),
                   "reset_retries": e_loaded["reset_failures"]},
        "api_get_joints_us": api_lat, "api_errors": w["errors"],
        "api_achieved_rate": len(w["latencies_s"]) / max(1e-9, w["wall_s"]),
        "cpus": os.cpu_count(), "loadavg_1min_at_start": load0, "loadavg_1min_at_end": os.getloadavg()[0],
        "loop_sched_fifo": fifo, "realtime_priority": settings.realtime_priority,
        "switch_interval_s": switch_interval, "http_sched_fifo": http_fifo,
    }
    if a.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"API benchmark: loop at {a.loop_rate:g} Hz (emulated robot, real time, in its own process over "
          f"{bus_name}), "
          f"GET /joints at {a.rate:g} req/s from {a.concurrency} connections, {phase_s:g} s per phase, "
          f"{a.estops} e-stops per phase at {a.estop_rate:g}/s, {os.cpu_count()} CPUs, loop SCHED_FIFO "
          f"{settings.realtime_priority if result['loop_sched_fifo'] else 'off'}, "
          f"load average {load0:.1f} -> {result['loadavg_1min_at_end']:.1f} "
          "(other work on the machine shows in every figure)\n")
    print("| phase  | loop cycles/s | lateness p50 us | p99 us | max us | overruns | missed |")
    print("|--------|--------------:|----------------:|-------:|-------:|---------:|-------:|")
    for name in ("idle", "loaded"):
        ph = result[name]
        l = ph["lateness_us"]
        print(f"| {name:6} | {ph['rate_hz']:13.1f} | {l['p50']:15.0f} | {l['p99']:6.0f} | {l['max']:6.0f} "
              f"| {ph['overruns']:8d} | {ph['missed_deadlines']:6d} |")
    print()
    print("| POST /estop, ms                              | phase  | p50   | p99   | max   | n   | errors |")
    print("|----------------------------------------------|--------|------:|------:|------:|----:|-------:|")
    for key, label in (("server_bus_latency_ms", "server: arrival -> frame sent (bus_latency_ms)"),
                       ("client_send_to_bus_ms", "client send() -> frame sent (same clock)"),
                       ("client_round_trip_ms", "client round trip")):
        for name in ("idle", "loaded"):
            e = result[name]["estop"]
            v = e[key]
            print(f"| {label:44} | {name:6} | {v['p50']:5.2f} | {v['p99']:5.2f} | {v['max']:5.2f} | {v['n']:3d} "
                  f"| {e['errors']:6d} |")
    arr = sorted(set(result["idle"]["estop"]["arrival"]) | set(result["loaded"]["estop"]["arrival"]))
    print(f"(arrival: {', '.join(arr) or '?'}; sent in idle {result['idle']['estop']['sent_in']}, loaded "
          f"{result['loaded']['estop']['sent_in']}; reset retries idle/loaded: {result['idle']['reset_retries']}/"
          f"{result['loaded']['reset_retries']}; HTTP thread SCHED_FIFO: "
          f"{settings.http_realtime_priority if result['http_sched_fifo'] else 'off'}; "
          f"switch interval {1e6 * result['switch_interval_s']:g} us; e-stop client SCHED_FIFO 20: "
          f"{'yes' if e_idle.get('client_fifo') else 'no'})")
    print()
    print("| API (loaded phase)  | p50 ms | p99 ms | max ms | requests | errors | achieved req/s |")
    print("|---------------------|-------:|-------:|-------:|---------:|-------:|---------------:|")
    print(f"| GET /joints         | {api_lat['p50'] / 1e3:6.2f} | {api_lat['p99'] / 1e3:6.2f} | "
          f"{api_lat['max'] / 1e3:6.2f} | {api_lat['n']:8d} | {w['errors']:6d} | {result['api_achieved_rate']:14.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
