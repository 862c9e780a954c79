"""Soak: openings in a row through the HTTP API in lockstep, one service process, watched for leaks.

    .venv/bin/python bench/soak.py                         # 50 default openings (90 deg)
    .venv/bin/python bench/soak.py --n 5 --target-deg 20   # a short one
    .venv/bin/python bench/soak.py --json

One `python -m mrr_hil serve --sim lockstep` process (a temporary data dir, MRR_HIL_API_TOKEN
set, a free port; bench/realtime_openings.py's Service), then --n times: POST /sim/reset (not before
the first: a fresh System, bus, loop and robot in the same process), POST /tasks/open-door, GET
/tasks/{id} until it ends, its recording.mcap.  After each opening, from /proc/<pid>: the process'
resident memory (VmRSS), open files (/proc/<pid>/fd) and threads.  At the end every record is read
back: GET /tasks (all of them, each succeeded), each task's CAN log parsed to its last frame (with
`--parse-logs N`, only the last N; the others' ASC lines scanned and counted), its telemetry lines parsed, and `PRAGMA integrity_check` on the SQLite store (opened read-only beside
the running service, as WAL allows).

"Flat": after the first `--warmup` openings (caches, lazily imported modules, the allocator's arenas),
resident memory grows by less than --max-rss-growth-mb over the rest (its least-squares slope per
opening is printed too), and the open files and threads do not grow: the least count over the later
half is not above the least over the earlier half (a leak raises the floor; a file that happens to be
open at a sample does not).  Each sample waits until the ended task's files are closed (its MCAP file
is built after the task ends); one still open 15 s later is a failure of its own.
"""
from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime_openings import TOKEN, Service, _wait_healthy, one_opening  # noqa: E402  (bench/)

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def process_usage(pid: int) -> dict[str, float]:
    """Resident memory (MB), open file descriptors and threads of a process, from /proc."""
    status = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return {"rss_mb": round(int(status["VmRSS"].split()[0]) / 1024, 1),
            "open_files": len(list(Path(f"/proc/{pid}/fd").iterdir())),
            "threads": int(status["Threads"])}


def open_under(pid: int, folder: Path) -> list[str]:
    """The files under `folder` the process has open (from /proc/<pid>/fd)."""
    prefix, found = str(folder.resolve()) + "/", []
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink()
        except OSError:           # closed between listing and reading
            continue
        if str(target).startswith(prefix):
            found.append(str(target))
    return found


def settled_usage(pid: int, tasks_dir: Path, timeout: float = 15.0) -> dict[str, float]:
    """process_usage once the ended task's files are closed: its MCAP file is built on a thread of its
    own after the task's state turns terminal (mrr_hil/recording/mcap_recording.py), so a sample taken
    at once can count it.  A file still open after `timeout` is reported (`task_files_open`), a leak."""
    deadline = time.monotonic() + timeout
    while (still := open_under(pid, tasks_dir)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return {**process_usage(pid), "task_files_open": len(still)}


def scan_asc(path: str | Path) -> int:
    """The frames of an ASC log counted line by line, without python-can's parser (~0.4 us a line, against its
    ~5 us, 18 Dec 2026): every line read, the header and the closing `End TriggerBlock` required (a task whose writer
    was never stopped leaves none). ValueError where the file is not a whole log."""
    lines = Path(path).read_text().splitlines()
    begin = next((i for i, line in enumerate(lines[:8]) if line.startswith("Begin Triggerblock")), None)
    if not lines or not lines[0].startswith("date ") or begin is None:
        raise ValueError(f"{path}: no ASC header")
    if lines[-1].strip() != "End TriggerBlock":
        raise ValueError(f"{path}: no End TriggerBlock (the log was not closed)")
    body = lines[begin + 1:-1]
    return sum(1 for line in body if "Start of measurement" not in line)


def check_records(client, url: str, data_dir: Path, ids: list[str], parsed: int | None = None) -> dict:
    """Every task's record, CAN log and telemetry read back whole; the SQLite store's integrity.

    `parsed`: how many of the tasks' CAN logs (the last ones) python-can's LogReader parses to their last
    frame (None: all); the others are scanned line by line (scan_asc): python-can's ASC reader takes
    ~0.6 s for a short opening's 120,000 frames here (18 Dec 2026; ~20 s on an earlier python-can and a slow
    machine), the scan ~0.04 s."""
    import can
    listed = client.get(f"{url}/tasks", params={"limit": 1000}, headers=AUTH).json()["tasks"]
    by_id = {t["id"]: t for t in listed}
    problems: list[str] = []
    frames = lines = 0
    first_parsed = 0 if parsed is None else max(0, len(ids) - parsed)
    for k, tid in enumerate(ids):
        t = by_id.get(tid)
        if t is None:
            problems.append(f"{tid}: not in GET /tasks")
            continue
        if t["status"] != "succeeded":
            problems.append(f"{tid}: {t['status']}")
        try:
            scan = k < first_parsed and t["can_log"].endswith(".asc")
            n = scan_asc(t["can_log"]) if scan else sum(1 for _ in can.LogReader(t["can_log"]))
            frames += n
            if n == 0:
                problems.append(f"{tid}: empty CAN log")
            rows = Path(t["telemetry_file"]).read_text().splitlines()
            lines += sum(isinstance(json.loads(r), dict) for r in rows)
        except Exception as exc:
            problems.append(f"{tid}: {exc!r}")
    dbs = sorted(data_dir.glob("*.db")) + sorted(data_dir.glob("*.sqlite*"))
    integrity = []
    for db in dbs:
        if db.suffix in (".db", ".sqlite", ".sqlite3"):
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
                integrity.append(f"{db.name}: {con.execute('PRAGMA integrity_check').fetchone()[0]}")
    if not integrity:
        problems.append(f"no SQLite store found in {data_dir}")
    problems += [i for i in integrity if not i.endswith(": ok")]
    return {"tasks_listed": len(listed), "can_frames": frames, "telemetry_lines": lines, "sqlite": integrity,
            "parsed_by_python_can": len(ids) - first_parsed, "problems": problems}


def flatness(usage: list[dict[str, float]], warmup: int) -> dict:
    rest = usage[warmup:] if len(usage) > warmup else usage[-1:]
    rss = np.array([u["rss_mb"] for u in rest])
    slope = float(np.polyfit(np.arange(len(rss)), rss, 1)[0]) if len(rss) >= 2 else 0.0
    half = max(1, len(rest) // 2)

    def floor_growth(key: str) -> int:
        return min(u[key] for u in rest[half:] or rest) - min(u[key] for u in rest[:half])

    return {"after_opening": min(warmup, len(usage) - 1) + 1,
            "rss_growth_mb": round(float(rss[-1] - rss[0]), 1), "rss_slope_mb_per_opening": round(slope, 2),
            "open_files": sorted({u["open_files"] for u in rest}), "threads": sorted({u["threads"] for u in rest}),
            "open_files_growth": floor_growth("open_files"), "threads_growth": floor_growth("threads")}


def soak(n: int, body: dict, warmup: int, verbose: bool = True, parsed: int | None = None) -> dict:
    """`parsed`: how many CAN logs (the last ones) python-can parses whole (check_records); None: all."""
    import httpx
    tmp = tempfile.TemporaryDirectory(prefix="mrr-soak-")
    data = Path(tmp.name)
    svc = Service("500", data, ["--sim", "lockstep"])
    out: dict = {"n": n, "request": body, "openings": [], "usage": []}
    try:
        # Connection: close: a kept-alive connection is one more socket open in the service at one sample and
        # not the next, which reads as a file leak in a short soak
        with httpx.Client(timeout=60.0, headers={"Connection": "close"}) as c:
            svc.wait_ready(c)
            out["usage_at_start"] = process_usage(svc.proc.pid)
            t0 = time.monotonic()
            for i in range(n):
                if i > 0:
                    r = c.post(f"{svc.url}/sim/reset", headers=AUTH, timeout=120.0)
                    if r.status_code != 200:
                        out["error"] = f"reset before opening {i + 1}: {r.status_code} {r.text[:300]}"
                        break
                    _wait_healthy(c, svc.url)
                row = one_opening(c, svc.url, body=body)
                use = settled_usage(svc.proc.pid, data / "tasks")
                out["openings"].append(row)
                out["usage"].append(use)
                if verbose:
                    print(f"[soak] {i + 1}/{n} {row['outcome']:9s} {row['duration_s']:5.1f} s  door "
                          f"{row['door_host_deg'] if row['door_host_deg'] is None else round(row['door_host_deg'], 1)}"
                          f" deg  rss {use['rss_mb']} MB  files {use['open_files']}  threads {use['threads']}"
                          + (f"  | {row['message']}" if row["outcome"] != "succeeded" else ""),
                          file=sys.stderr, flush=True)
            out["wall_s"] = round(time.monotonic() - t0, 1)
            out["records"] = check_records(c, svc.url, data, [o["id"] for o in out["openings"] if o["id"]],
                                           parsed)
    except Exception as exc:
        out["error"] = f"{exc!r}; log: {svc.log_tail()}"
    finally:
        svc.stop()
        tmp.cleanup()
    out["succeeded"] = sum(o["outcome"] == "succeeded" for o in out["openings"])
    if out["usage"]:
        out["flat"] = flatness(out["usage"], warmup)
    return out


def verdict(r: dict, max_rss_growth_mb: float) -> list[str]:
    """What is wrong with a soak's result (empty: nothing)."""
    bad = []
    if r.get("error"):
        bad.append(r["error"])
    if r["succeeded"] != r["n"]:
        why = "; ".join(f"{i + 1}: {o['outcome']}: {o.get('message')}" for i, o in enumerate(r["openings"])
                        if o["outcome"] != "succeeded")
        bad.append(f"{r['n'] - r['succeeded']} of {r['n']} openings did not succeed ({why})")
    f = r.get("flat")
    if f:
        if f["open_files_growth"] > 0:
            bad.append(f"open files grew by {f['open_files_growth']} after opening {f['after_opening']}: "
                       f"{f['open_files']}")
        if f["threads_growth"] > 0:
            bad.append(f"threads grew by {f['threads_growth']} after opening {f['after_opening']}: {f['threads']}")
        if f["rss_growth_mb"] > max_rss_growth_mb:
            bad.append(f"resident memory grew {f['rss_growth_mb']} MB after opening {f['after_opening']}")
    stuck = [i + 1 for i, u in enumerate(r.get("usage", [])) if u.get("task_files_open")]
    if stuck:
        bad.append(f"a task's files were still open 15 s after it ended (after openings {stuck})")
    bad += (r.get("records") or {}).get("problems", [])
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50, help="openings in a row (default 50)")
    ap.add_argument("--target-deg", type=float, default=None, help="door angle to open to (default: the API's, 90)")
    ap.add_argument("--warmup", type=int, default=5, help="openings before memory, files and threads must be flat")
    ap.add_argument("--max-rss-growth-mb", type=float, default=20.0, help="allowed resident-memory growth after warm-up")
    ap.add_argument("--parse-logs", type=int, default=None, metavar="N",
                    help="parse only the last N tasks' CAN logs with python-can's reader (~0.6 s each for a short "
                         "opening), scan the others line by line (default: parse all)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    body = {} if a.target_deg is None else {"target_angle_deg": a.target_deg}
    r = soak(a.n, body, a.warmup, verbose=not a.json, parsed=a.parse_logs)
    bad = verdict(r, a.max_rss_growth_mb)
    r["verdict"] = bad or "ok"
    if a.json:
        print(json.dumps(r, indent=1))
    else:
        f, rec = r.get("flat") or {}, r.get("records") or {}
        print(f"soak: {r['succeeded']}/{r['n']} openings succeeded in one lockstep service, {r.get('wall_s')} s")
        print(f"  at start: {r.get('usage_at_start')}; after opening 1: {r['usage'][0] if r['usage'] else '-'}; "
              f"last: {r['usage'][-1] if r['usage'] else '-'}")
        print(f"  after opening {f.get('after_opening')}: rss +{f.get('rss_growth_mb')} MB "
              f"({f.get('rss_slope_mb_per_opening')} MB/opening), open files {f.get('open_files')} "
              f"(floor {f.get('open_files_growth'):+d}), threads {f.get('threads')} (floor {f.get('threads_growth'):+d})")
        print(f"  records: {rec.get('tasks_listed')} tasks listed, {rec.get('can_frames')} CAN frames and "
              f"{rec.get('telemetry_lines')} telemetry lines read back, {rec.get('sqlite')}")
        print("  verdict: " + ("ok" if not bad else "; ".join(bad)))
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
