"""Task records: one SQLite database (WAL) plus, per task, a CAN log and a telemetry file.

    <data_dir>/records.sqlite3           every task's record (mrr_hil/service/task_model.py), a row each
    <data_dir>/tasks/<id>/can.asc        every frame sent or received during the task (python-can ASC or BLF;
                                         replay with `python -m can.player <file>`)
    <data_dir>/tasks/<id>/telemetry.jsonl  joint states and task progress, sampled at a modest rate
    <data_dir>/tasks/<id>/recording.mcap   all of it for Foxglove: joint states per cycle, base, phases,
                                         estimate, CAN frames (mrr_hil/recording/mcap_recording.py)

Durability: each write is its own transaction (a commit per phase change), in WAL mode with
synchronous=FULL, so whatever was committed survives kill -9 (and a power cut).  The CAN log and the
telemetry are written by a thread of their own and flushed every 0.5 s: a kill loses at most that.
Nothing here runs on the control loop's thread except the CAN tap, which only appends to a queue.
"""
from __future__ import annotations

import enum
import json
import math
import queue
import sqlite3
import threading
import time
import types
import typing
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

import can
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from mrr_hil.service.can_log import FastASCWriter
from mrr_hil.service.task_model import Column, TaskRecord
from mrr_hil.service.task_status import TaskStatus

_UNFINISHED = tuple(s.value for s in TaskStatus if not s.terminal)

MCAP_NAME = "recording.mcap"      # a task's MCAP file in its directory (written by mrr_hil/recording/mcap_recording.py)


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "value"):
        return o.value
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _clean(o: Any) -> Any:
    """JSON-safe: NaN/inf become None (json.dumps would write NaN, which JSON does not have)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if hasattr(o, "tolist"):
        return _clean(o.tolist())
    return o


def dumps(o: Any) -> str:
    return json.dumps(_clean(o), default=_json_default, separators=(",", ":"))


# The table's columns are the records' fields -------------------------------------------------
def _unoptional(annotation: Any) -> tuple[Any, bool]:
    """(the type, whether None is allowed) of `X | None`, `Optional[X]` or `X`."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(annotation)):
            return args[0], True
    return annotation, False


def _is_json(annotation: Any) -> bool:
    """Stored as JSON text: containers and models (a column holds a scalar)."""
    t, _ = _unoptional(annotation)
    t = typing.get_origin(t) or t
    return t in (dict, list) or (isinstance(t, type) and issubclass(t, BaseModel))


def _column_sql(name: str, info: FieldInfo) -> str:
    t, nullable = _unoptional(info.annotation)
    if _is_json(info.annotation) or t is str or (isinstance(t, type) and issubclass(t, (str, enum.Enum))):
        sql = "TEXT"
    elif t is float:
        sql = "REAL"
    elif t in (int, bool):
        sql = "INTEGER"
    else:
        raise TypeError(f"task record field {name}: no SQLite column for {info.annotation!r}")
    parts = [name, sql, *(m.constraint for m in info.metadata if isinstance(m, Column))]
    if not nullable:
        parts.append("NOT NULL")
    default = info.default
    if default is not PydanticUndefined and default is not None:
        value = dumps(default) if _is_json(info.annotation) else _scalar(default)
        parts.append("DEFAULT " + ("'%s'" % value.replace("'", "''") if isinstance(value, str) else str(value)))
    return " ".join(parts)


def _scalar(v: Any) -> Any:
    return v.value if isinstance(v, enum.Enum) else v


class RecordStore:
    """The SQLite store of task records; thread-safe (one connection behind a lock).

    One table, one row per task; its columns are the fields of TaskRecord and of the `kinds` (their
    subclasses, mrr_hil/service/task_model.py): containers as JSON text.  A field the table lacks (a store
    written by an older version) is added as a column when the store opens; a row reads back as its
    kind's record (TaskRecord for a kind not given)."""

    def __init__(self, data_dir: Path | str, kinds: Iterable[type[TaskRecord]] = ()):
        self.kinds: dict[str, type[TaskRecord]] = {k.KIND: k for k in kinds}
        self.fields: dict[str, FieldInfo] = dict(TaskRecord.model_fields)
        for k in self.kinds.values():
            for name, info in k.model_fields.items():
                self.fields.setdefault(name, info)
        self._json = frozenset(n for n, f in self.fields.items() if _is_json(f.annotation))
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.tasks_dir = self.data_dir / "tasks"
        self.tasks_dir.mkdir(exist_ok=True)
        self.path = self.data_dir / "records.sqlite3"
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=5.0)
        self._db.row_factory = sqlite3.Row
        mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise RuntimeError(f"{self.path}: SQLite refused WAL mode (got {mode}); is the data dir on a "
                               "network file system?")
        self._db.execute("PRAGMA synchronous=FULL")
        self._create_table()

    def _create_table(self) -> None:
        columns = {n: _column_sql(n, f) for n, f in self.fields.items()}
        self._db.execute("CREATE TABLE IF NOT EXISTS tasks (%s)" % ", ".join(columns.values()))
        self._db.execute("CREATE INDEX IF NOT EXISTS tasks_created ON tasks(created_at)")
        have = {r["name"] for r in self._db.execute("PRAGMA table_info(tasks)")}
        for name in columns.keys() - have:
            try:
                self._db.execute(f"ALTER TABLE tasks ADD COLUMN {columns[name]}")
            except sqlite3.OperationalError as exc:
                raise RuntimeError(f"{self.path}: the task records have no column {name} and SQLite cannot add "
                                   f"it ({exc}); give the field a default or allow None") from exc

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def task_dir(self, task_id: str) -> Path:
        d = self.tasks_dir / task_id
        d.mkdir(parents=True, exist_ok=True)
        return d

    # Writing (each call one transaction) -----------------------------------------
    def insert(self, rec: TaskRecord) -> None:
        row = self._encode(rec.model_dump())
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        with self._lock:
            self._db.execute(f"INSERT INTO tasks ({cols}) VALUES ({marks})", tuple(row.values()))

    def update(self, task_id: str, **fields: Any) -> None:
        row = self._encode(fields)
        row["updated_at"] = time.time()
        sets = ", ".join(f"{k} = ?" for k in row)
        with self._lock:
            self._db.execute(f"UPDATE tasks SET {sets} WHERE id = ?", (*row.values(), task_id))

    def mark_interrupted(self, reason: str) -> list[str]:
        """Tasks left queued or running by a service that died: status `interrupted`, with the reason."""
        now = time.time()
        with self._lock:
            rows = self._db.execute(
                "SELECT id, phase, errors FROM tasks WHERE status IN (%s)" % ", ".join("?" * len(_UNFINISHED)),
                _UNFINISHED).fetchall()
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for r in rows:
                    errors = json.loads(r["errors"] or "[]")
                    errors.append({"phase": r["phase"], "error": "interrupted", "detail": reason, "at": now})
                    self._db.execute("UPDATE tasks SET status = 'interrupted', errors = ?, finished_at = ?, "
                                     "updated_at = ? WHERE id = ?", (dumps(errors), now, now, r["id"]))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return [r["id"] for r in rows]

    # Reading ---------------------------------------------------------------------
    def get(self, task_id: str) -> TaskRecord | None:
        with self._lock:
            r = self._db.execute("SELECT * FROM tasks WHERE id = ?", (task_id,)).fetchone()
        return self._decode(r) if r else None

    def by_idempotency_key(self, key: str) -> TaskRecord | None:
        with self._lock:
            r = self._db.execute("SELECT * FROM tasks WHERE idempotency_key = ?", (key,)).fetchone()
        return self._decode(r) if r else None

    def list(self, limit: int = 50, status: str | None = None) -> list[TaskRecord]:
        q = "SELECT * FROM tasks"
        args: tuple = ()
        if status:
            q += " WHERE status = ?"
            args = (status,)
        q += " ORDER BY created_at DESC, rowid DESC LIMIT ?"
        with self._lock:
            rows = self._db.execute(q, (*args, int(limit))).fetchall()
        return [self._decode(r) for r in rows]

    def count_by_status(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM tasks GROUP BY status").fetchall()
        return {r[0]: r[1] for r in rows}

    def _encode(self, rec: dict[str, Any]) -> dict[str, Any]:
        out = {}
        for k, v in rec.items():
            if k not in self.fields:
                raise KeyError(f"no such task record field {k!r}")
            out[k] = dumps(v) if k in self._json and v is not None else _scalar(v)
        return out

    def _decode(self, r: sqlite3.Row) -> TaskRecord:
        d = dict(r)
        for k in self._json:
            if d.get(k) is not None:
                d[k] = json.loads(d[k])
        return self.kinds.get(d["kind"], TaskRecord).model_validate(d)


YIELD_EVERY = 16       # frames the recorder's thread handles between two hand-overs of the GIL


class RecorderSink(Protocol):
    """What else the recorder's thread feeds (mcap_recording.McapSink): every frame, every telemetry
    sample, every task event, then close()."""

    def frame(self, msg: can.Message) -> None: ...
    def sample(self, s: dict[str, Any]) -> None: ...
    def event(self, kind: str, t: float, data: Any) -> None: ...
    def close(self) -> None: ...


class TaskRecorder:
    """A task's CAN log and telemetry file (and its sinks: the MCAP file), written by one thread of its own.

    `start(owner)` adds a tap to the bus owner's list (called on the loop thread with every frame:
    it only puts the frame on a queue); the thread drains the queue into a python-can writer and the
    sinks, samples `sample()` at `telemetry_hz` into JSONL and the sinks, hands them the task's events
    (`progress`, `ground_truth`, `note`: queued from any thread), and flushes every `flush_s`.
    `can_log=False` / `telemetry_log=False`: no .asc / .jsonl file (the sinks alone).
    `yield_gil`: hand the GIL over every YIELD_EVERY frames (for a loop paced in real time, which waits
    for it; a free-running lockstep loop always wants it, and would starve the recorder).
    """

    def __init__(self, directory: Path, sample: Callable[[], dict[str, Any]], fmt: str = "asc",
                 telemetry_hz: float = 20.0, flush_s: float = 0.5, sinks: Iterable[RecorderSink] = (),
                 can_log: bool = True, telemetry_log: bool = True, yield_gil: bool = True):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.can_path = self.dir / f"can.{fmt}" if can_log else None
        self.telemetry_path = self.dir / "telemetry.jsonl" if telemetry_log else None
        self._sample = sample
        self._period = 1.0 / telemetry_hz
        self._flush_s = flush_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self.sinks: list[RecorderSink] = list(sinks)
        self._yield_every = YIELD_EVERY if yield_gil else 0
        self._writer = None if self.can_path is None else (
            FastASCWriter(self.can_path) if fmt == "asc" else can.BLFWriter(self.can_path))
        self._tele = None if self.telemetry_path is None else open(self.telemetry_path, "a", buffering=1 << 16,
                                                                   encoding="utf-8")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mrr-task-recorder", daemon=True)
        self.frames = 0
        self.samples = 0
        self.error: str | None = None
        self._owner = None
        self.on_stop: list[Callable[[], None]] = []

    def tap(self, msg: can.Message) -> None:     # the loop's thread: never blocks
        self._q.put(msg)

    # Task events, from any thread (a queue put each) ---------------------------------
    def progress(self, fields: dict[str, Any]) -> None:
        """A progress report (phase, progress, message and the task kind's own fields: the door task's
        door_angle_deg and estimate)."""
        if self.sinks:
            self._events.put(("progress", time.time(), fields))

    def ground_truth(self, t: float, wrench: dict[str, Any]) -> None:
        if self.sinks:
            self._events.put(("truth", t, wrench))

    def note(self, message: str, level: str = "info") -> None:
        if self.sinks:
            self._events.put(("log", time.time(), (level, message)))

    def start(self, owner: Any | None = None) -> "TaskRecorder":
        if owner is not None:
            self._owner = owner
            owner.taps = [*owner.taps, self.tap]      # replaced, not mutated: the loop may be iterating it
        self._thread.start()
        return self

    def stop(self) -> None:
        for undo in self.on_stop:          # e.g. a ground-truth probe leaves the simulator
            undo()
        self.on_stop = []
        if self._owner is not None:
            self._owner.taps = [t for t in self._owner.taps if t != self.tap]
            self._owner = None
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _drain(self) -> None:
        get = self._q.get_nowait
        write = None if self._writer is None else self._writer.on_message_received
        feeds = [s.frame for s in self.sinks]
        n, every = 0, self._yield_every
        while True:
            try:
                msg = get()
            except queue.Empty:
                break
            n += 1
            if every and n % every == 0:
                # Let the control loop's thread have the GIL: a 20 ms drain is ~120 frames, a few ms of
                # Python that the loop would otherwise wait for (up to the 5 ms switch interval).
                time.sleep(0)
            if write is not None:
                write(msg)
            try:
                for feed in feeds:
                    feed(msg)
            except Exception as exc:
                self._drop_sinks(exc)
                feeds = []
            self.frames += 1
        if self.sinks:
            get = self._events.get_nowait
            while True:
                try:
                    kind, t, data = get()
                except queue.Empty:
                    return
                try:
                    for s in self.sinks:
                        s.event(kind, t, data)
                except Exception as exc:
                    self._drop_sinks(exc)

    def _drop_sinks(self, exc: Exception) -> None:
        """A sink that fails is closed and left out: the CAN log and the telemetry go on."""
        self.error = f"recording sink failed: {exc!r}"
        sinks, self.sinks = self.sinks, []
        for s in sinks:
            try:
                s.close()
            except Exception:
                pass

    def _record_sample(self) -> None:
        sample = self._sample()
        if self._tele is not None:
            self._tele.write(dumps(sample) + "\n")
        try:
            for s in self.sinks:
                s.sample(sample)
        except Exception as exc:
            self._drop_sinks(exc)
        self.samples += 1

    def _run(self) -> None:
        next_sample = time.monotonic()
        next_flush = next_sample + self._flush_s
        try:
            while True:
                stopping = self._stop.wait(0.02)
                self._drain()
                now = time.monotonic()
                if now >= next_sample or stopping:
                    try:
                        self._record_sample()
                    except Exception as exc:      # a bad sample must not end the CAN log
                        self.error = f"telemetry sample failed: {exc}"
                    next_sample = max(next_sample + self._period, now)
                if now >= next_flush or stopping:
                    self._flush()
                    next_flush = now + self._flush_s
                if stopping:
                    break
        except Exception as exc:
            self.error = f"recorder failed: {exc!r}"
        finally:
            try:
                self._drain()
            except Exception as exc:
                self.error = f"recorder failed: {exc!r}"
            for closing in [*(s.close for s in self.sinks), getattr(self._writer, "stop", None),
                            getattr(self._tele, "close", None)]:
                if closing is None:
                    continue
                try:
                    closing()
                except Exception as exc:      # each file is finished even if another one cannot be
                    self.error = f"closing the records failed: {exc!r}"

    def _flush(self) -> None:
        f = getattr(self._writer, "file", None)
        if f is not None and isinstance(self._writer, can.ASCWriter):
            f.flush()
        if self._tele is not None:
            self._tele.flush()
