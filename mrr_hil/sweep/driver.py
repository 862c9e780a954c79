"""Run a sweep: the seeds not yet in the output, on an engine, with a progress bar."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from mrr_hil.sweep.engines import Engine
from mrr_hil.sweep.results import ResultStore
from mrr_hil.sweep.space import SweepSpace


@dataclass
class SweepRun:
    """What one call did: the sweep's rows (its seeds only, sorted), how many it ran and how long it took."""

    table: pa.Table
    ran: int
    skipped: int
    wall_s: float
    engine: str
    workers: int


def run_sweep(space: SweepSpace, out: Path, engine: Engine, *, progress: bool = True) -> SweepRun:
    """Run `space`'s seeds that `out` does not hold yet on `engine`; rows go to `out` as they come."""
    from tqdm import tqdm

    store = ResultStore(out, space)      # refuses an output written by another space before any work
    todo = [s for s in space.seeds if s not in store.done]
    t0 = time.perf_counter()
    ok = 0
    bar = tqdm(total=len(todo), desc=f"sweep ({engine.name}, {engine.workers()} workers)", unit="door",
               disable=not progress or not todo, file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    rows = engine.map(space, todo)
    try:
        for row in rows:
            store.add(row)
            ok += bool(row["success"])
            bar.update(1)
            bar.set_postfix_str(f"{ok}/{bar.n} opened, last seed {row['seed']}", refresh=False)
    finally:
        rows.close()                   # the engine drops its queued seeds now, not at garbage collection
        bar.close()
        table = store.close()          # also on Ctrl-C: what finished is kept, a resume runs the rest
    wall = time.perf_counter() - t0
    wanted = pa.array(list(space.seeds), pa.int64())
    mine = table.filter(pc.is_in(table.column("seed"), value_set=wanted))
    return SweepRun(mine, ran=len(todo), skipped=space.count - len(todo), wall_s=wall, engine=engine.name,
                    workers=engine.workers())
