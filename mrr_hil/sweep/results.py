"""A sweep's results: one Parquet file, one row per seed, resumable.

A Parquet file cannot be appended to, and a sweep of thousands of doors must
not lose hours of work to a crash or a Ctrl-C: rows are written as they come
in, in small part files beside the output (`<out>.parts/`), and merged into
the one output file, sorted by seed, at the end (the file is replaced
atomically).  A later call with the same output reads both, the file and any
parts an interrupted call left, and runs only the seeds not in them.

The file's metadata holds the sweep's identity (its space without the seeds):
rows from another space in the same file would make a meaningless table, so
a call with a different space is refused instead of mixed in.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from mrr_hil.sweep.row import SCHEMA
from mrr_hil.sweep.space import SweepError, SweepSpace

META_KEY = b"mrr_hil.sweep"
FORMAT = 1
#: Rows are written to a part file at least this often (s) and every FLUSH_ROWS rows.
FLUSH_S = 30.0
FLUSH_ROWS = 50


def _schema_for(space: SweepSpace) -> pa.Schema:
    meta = json.dumps({"format": FORMAT, "space": space.identity()}, sort_keys=True)
    return SCHEMA.with_metadata({META_KEY: meta.encode()})


def _identity_of(schema: pa.Schema, where: Path) -> dict[str, Any]:
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise SweepError(f"{where}: not a sweep's results (no {META_KEY.decode()} metadata)")
    meta = json.loads(raw)
    if meta.get("format") != FORMAT:
        raise SweepError(f"{where}: sweep results of format {meta.get('format')}, this version writes {FORMAT}")
    return meta["space"]


class ResultStore:
    """The rows of one sweep's output file, with the ones still to be merged into it."""

    def __init__(self, path: Path, space: SweepSpace):
        self.path = Path(path)
        self.parts_dir = self.path.with_name(self.path.name + ".parts")
        self.schema = _schema_for(space)
        self._identity = space.identity()
        self._pending: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        self._tables = [self._read(p) for p in self._existing_files()]
        self.done: set[int] = {s for t in self._tables for s in t.column("seed").to_pylist()}

    def _existing_files(self) -> list[Path]:
        files = [self.path] if self.path.exists() else []
        if self.parts_dir.is_dir():
            files += sorted(self.parts_dir.glob("part-*.parquet"))
        return files

    def _read(self, path: Path) -> pa.Table:
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowInvalid) as exc:
            raise SweepError(f"{path}: cannot read as Parquet: {exc}") from None
        if _identity_of(table.schema, path) != self._identity:
            raise SweepError(f"{path} holds another sweep's rows (its space differs from this one's: door "
                             f"ranges, task or base scenario); write to another --out, or delete it")
        return table.cast(self.schema) if table.schema != self.schema else table

    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(row)
        self.done.add(int(row["seed"]))
        if len(self._pending) >= FLUSH_ROWS or time.monotonic() - self._last_flush >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Write the rows received so far to a part file: after this a crash loses none of them."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        table = pa.Table.from_pylist(self._pending, schema=self.schema)
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        name = f"part-{time.time_ns()}-{os.getpid()}.parquet"
        tmp = self.parts_dir / (name + ".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.parts_dir / name)
        self._tables.append(table)
        self._pending = []

    def close(self) -> pa.Table:
        """Merge everything into the one output file (sorted by seed, one row per seed); return its table."""
        self.flush()
        table = self.table()
        tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)
        if self.parts_dir.is_dir():
            for part in self.parts_dir.glob("part-*.parquet"):
                part.unlink()
            try:
                self.parts_dir.rmdir()
            except OSError:
                pass       # something else is in there: not ours to delete
        self._tables = [table]
        return table

    def table(self) -> pa.Table:
        tables = self._tables + ([pa.Table.from_pylist(self._pending, schema=self.schema)] if self._pending else [])
        if not tables:
            return self.schema.empty_table()
        table = pa.concat_tables(tables)
        # A seed is run once; were it ever in two parts (two calls racing on one output), keep the first.
        seeds = table.column("seed").to_pylist()
        first: dict[int, int] = {}
        for i, s in enumerate(seeds):
            first.setdefault(s, i)
        keep = sorted(first.values(), key=lambda i: seeds[i])
        return table.take(pa.array(keep, pa.int64()))


def read_results(path: str | Path) -> pa.Table:
    """A sweep's output file (for analysis: `read_results(p).to_pandas()` where pandas is installed)."""
    return pq.read_table(path)
