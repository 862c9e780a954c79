"""Sweeps of many seeded doors (`mrr-hil sweep`): the space, the per-seed run, engines, results, summary.

    space.py    the scenario space (options or a TOML file), one seed -> one door and task
    row.py      run_seed: one lockstep opening as `mrr-hil open-door` does it, flattened to a row
    engines.py  a local process pool, or Ray (optional extra) on a cluster or this machine
    results.py  one Parquet file per sweep, resumable
    summary.py  success rate, percentiles, failures by cause, PNG figures
    driver.py   the seeds not yet done, on an engine, with a progress bar
    command.py  the command line
"""
