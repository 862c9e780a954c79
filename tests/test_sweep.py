"""`mrr-hil sweep`: the space, resumable Parquet results, the summary, and the same rows from either engine.

The openings here are short (10 deg asked for: the estimation's arc already opens the door further,
so each run is refused at its plan after ~10 s of simulated time) to keep the suite quick; they still
go through approach, grasp and estimation over the bus, and their rows (estimates, angles, times) are
what a seed's determinism is checked on.  tests/test_sequence.py runs whole openings.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mrr_hil.service.cli import main as mrr_hil
from mrr_hil.sweep.engines import RAY_INSTALL_HINT
from mrr_hil.sweep.results import ResultStore
from mrr_hil.sweep.row import COLUMNS, WALL_COLUMNS
from mrr_hil.sweep.space import SweepError, SweepSpace, space_from_dict
from mrr_hil.sweep.summary import summarize, write_figures
from sim.scenario import random_scenario

REPO = Path(__file__).resolve().parents[1]
SHORT = ["--target-angle", "10", "--no-progress", "--json", "--jobs", "2"]


def _sweep(capsys, *argv: str) -> tuple[int, dict | None, str]:
    rc = mrr_hil(["sweep", *argv])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if cap.out.strip().startswith("{") else None), cap.err


def _rows(path: Path, wall: bool = False) -> list[dict]:
    drop = () if wall else WALL_COLUMNS
    return [{k: v for k, v in r.items() if k not in drop} for r in pq.read_table(path).to_pylist()]


# -- the space: fast, no openings ----------------------------------------------------------------

def test_default_space_draws_the_robustness_scenarios_and_hinge_errors_have_their_own_stream():
    space = SweepSpace()
    drawn = space.scenario(5)
    # the default space's doors: random_scenario's, with the odometry's errors drawn on their own stream at
    # the robot description's stated accuracy (1 %, 2 %); everything else as random_scenario(5) draws it
    assert drawn.model_copy(update={"odometry": random_scenario(5).odometry}) == random_scenario(5)
    assert drawn == random_scenario(5, odometry=(0.01, 0.02, 0.002, 0.004))
    scales = [(sc.odometry.speed_scale_error, sc.odometry.yaw_rate_scale_error)
              for sc in map(space.scenario, range(200))]
    assert len(set(scales)) == 200
    assert np.std([v for v, _ in scales]) == pytest.approx(0.01, rel=0.2)
    assert np.std([w for _, w in scales]) == pytest.approx(0.02, rel=0.2)
    assert SweepSpace(odometry_scale_std=(0.0, 0.0), odometry_noise_std=(0.0, 0.0)).scenario(5) == random_scenario(5)
    with pytest.raises(ValueError, match="odometry_scale_std"):
        SweepSpace(odometry_scale_std=(0.2, 0.02))
    assert space.request(5).hinge_error_mm == 0.0 and space.request(5).calibrate_odometry
    h = SweepSpace(hinge_error_mm=(0.0, 50.0))
    errs = [h.hinge_error(s) for s in range(20)]
    assert all(0.0 <= e <= 50.0 for e in errs) and len(set(errs)) == 20 and errs == [h.hinge_error(s) for s in range(20)]
    # Drawing a hinge error does not move the door's draws: seed k is the same door in both spaces.
    assert h.scenario(5) == space.scenario(5)


@pytest.mark.parametrize("argv, words", [
    (["--radius", "0.9", "0.8"], "low end must not exceed"),
    (["--radius", "0.3", "0.8"], "radius_m = 0.3: must be >= 0.4"),
    (["--knob-height", "1.2", "1.4"], "outside J2/J3's range"),
    (["--friction-scale", "0.5", "6"], "friction_scale"),
    (["--hinge-error-mm", "0", "900"], "hinge_error_mm"),
    (["--hinge-error-mm", "1", "2", "3"], "one value or two"),
    (["--count", "0"], "count = 0"),
    (["--jobs", "0"], "--jobs 0"),
])
def test_bad_ranges_are_refused_before_any_work_with_exit_2(capsys, tmp_path, argv, words):
    rc, _, err = _sweep(capsys, *argv, "--out", str(tmp_path / "x.parquet"))
    assert rc == 2 and words in err
    assert not (tmp_path / "x.parquet").exists()


def test_a_bad_sweep_file_is_refused_with_exit_2(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("radius_m = [0.7,\n")
    rc, _, err = _sweep(capsys, str(bad), "--out", str(tmp_path / "x.parquet"))
    assert rc == 2 and "not valid TOML" in err
    bad.write_text("count = 3\ncolour = 'red'\n[base.door]\nradius_m = 3.0\n")
    rc, _, err = _sweep(capsys, str(bad), "--out", str(tmp_path / "x.parquet"))
    assert rc == 2 and "colour: unknown key" in err and "base.door.radius_m" in err
    rc, _, err = _sweep(capsys, str(tmp_path / "missing.toml"))
    assert rc == 2 and "cannot read" in err


def test_a_sweep_file_gives_the_space_and_options_override_it(tmp_path):
    import argparse

    from mrr_hil.sweep import command
    f = tmp_path / "s.toml"
    f.write_text('first_seed = 10\ncount = 3\nside = "right"\nradius_m = [0.75, 0.8]\n'
                 'hinge_error_mm = [0.0, 20.0]\n[base.door]\nhinge_friction = 2.5\n')
    p = argparse.ArgumentParser()
    command.add_arguments(p)
    space = space_from_dict(command.space_data(p.parse_args([str(f), "--count", "5", "--start-error-yaw-deg", "2"])))
    assert (space.first_seed, space.count, space.side, space.radius_m) == (10, 5, "right", (0.75, 0.8))
    assert space.start_error_yaw_rad == pytest.approx(math.radians(2.0))
    sc = space.scenario(11)
    assert sc.door.side == "right" and 0.75 <= sc.door.radius_m <= 0.8 and sc.door.hinge_friction == 2.5


def test_engine_ray_without_ray_installed_says_how_to_install_it(capsys, tmp_path, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "ray", None)       # `import ray` raises ImportError, as uninstalled
    rc, _, err = _sweep(capsys, "--engine", "ray", "--count", "1", "--out", str(tmp_path / "x.parquet"))
    assert rc == 2 and RAY_INSTALL_HINT in err and "pip install 'mrr-hil[ray]'" in err


def test_every_column_is_explained_in_docs_sweeps_md():
    doc = (REPO / "docs" / "sweeps.md").read_text()
    missing = [c.name for c in COLUMNS if f"`{c.name}`" not in doc]
    assert not missing, f"docs/sweeps.md does not explain {missing}"


# -- openings: one local sweep, resumed, then the same seeds on Ray -------------------------------

@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """Seeds 0-1, then 0-3 into the same file: the second call must run only 2 and 3."""
    out = tmp_path_factory.mktemp("sweep") / "local.parquet"
    results = []        # (capsys is per test: this module-wide fixture reads stdout by hand)
    for count in (2, 4, 4):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = mrr_hil(["sweep", "--count", str(count), "--out", str(out), "--no-figures", *SHORT])
        results.append((rc, json.loads(buf.getvalue())))
    return out, results


@pytest.mark.slow
def test_a_second_call_with_the_same_output_skips_the_seeds_already_done(local_sweep):
    out, ((rc1, first), (rc2, second), (rc3, third)) = local_sweep
    assert (rc1, rc2, rc3) == (0, 0, 0)
    assert (first["ran"], first["skipped"]) == (2, 0)
    assert (second["ran"], second["skipped"]) == (2, 2)
    assert (third["ran"], third["skipped"]) == (0, 4) and third["n"] == 4
    rows = _rows(out, wall=True)
    assert [r["seed"] for r in rows] == [0, 1, 2, 3]
    assert not out.with_name(out.name + ".parts").exists()
    for r in rows:
        # Refused at the plan (the door is already past 10 deg), and said so, with the estimate kept.
        assert r["failed_phase"] == "plan" and not r["success"] and "already at" in r["failure_reason"]
        assert r["true_door_angle_deg"] > 10.0 and r["est_radius_m"] == pytest.approx(r["radius_m"], abs=0.02)
        assert r["est_radius_std_m"] > 0 and r["sim_time_s"] > 5.0 and r["pull_radial_peak_n"] is None
    # Four different doors.
    assert len({r["radius_m"] for r in rows}) == 4
    # The estimate knows its error on each (issue 12: within 2 sigma in 90 % of doors, 3 in 98 %), and the
    # grasp's twist is measured and taken out where the calibration's legs turned the gripper enough.
    assert all(r["radius_error_sigmas"] <= 3.0 for r in rows), [r["radius_error_sigmas"] for r in rows]
    twisted = [r for r in rows if r["grasp_stiffness_nm_per_rad"] is not None]
    assert len(twisted) >= 3 and all(r["grasp_twist_applied"] for r in twisted)
    assert all(60.0 < r["grasp_stiffness_nm_per_rad"] < 160.0 and r["twist_per_tool_yaw"] < 0 for r in twisted)


@pytest.mark.slow
def test_an_interrupted_sweep_keeps_what_finished_and_refuses_another_space(local_sweep, tmp_path):
    out, _ = local_sweep
    rows = pq.read_table(out).to_pylist()
    space = SweepSpace(target_angle_deg=10.0)
    part = tmp_path / "cut.parquet"
    store = ResultStore(part, space)
    store.add(rows[0])
    store.add(rows[1])
    store.flush()                 # what a run leaves when it is killed between two flushes
    again = ResultStore(part, space)
    assert again.done == {0, 1} and again.table().to_pylist() == rows[:2]
    with pytest.raises(SweepError, match="another sweep's rows"):
        ResultStore(part, SweepSpace(target_angle_deg=20.0))
    with pytest.raises(SweepError, match="another sweep's rows"):
        ResultStore(out, SweepSpace(target_angle_deg=10.0, side="right"))


@pytest.mark.slow
def test_summary_and_figures_from_the_rows(local_sweep, tmp_path):
    out, _ = local_sweep
    s = summarize(pq.read_table(out))
    assert (s.n, s.succeeded) == (4, 0) and s.exceptions == 0
    [(cause, seeds)] = s.failures.items()          # one cause, numbers taken out so the four group
    assert cause.startswith("plan: the door is already at # deg after the estimation") and seeds == [0, 1, 2, 3]
    radius = next(e for e in s.errors if e.label == "radius")
    assert radius.n == 4 and 0 < radius.percentiles[50] <= radius.max < 20.0
    assert "**0/4 opened" in s.markdown() and "| plan: the door is already at" in s.markdown()
    # no friction was identified; each task calibrated its odometry (within a per cent of the truth)
    assert [i.label for i in s.identification] == ["odometry's distance scale off the truth",
                                                   "odometry's yaw scale off the truth"]
    assert all(i.n == 4 and i.max < 1.0 for i in s.identification) and "friction fit" not in s.markdown()
    figs = write_figures(pq.read_table(out), tmp_path / "figs")
    assert [f.name for f in figs] == ["success_map.png", "forces.png", "estimate_errors.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000 for f in figs)


def _ray():
    try:
        import ray
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail(f"Ray is not installed, and CI must test its engine: {RAY_INSTALL_HINT}")
        pytest.skip(f"Ray not installed ({RAY_INSTALL_HINT}; make test installs it)")
    return ray


@pytest.mark.slow
def test_ray_gives_the_same_rows_as_the_local_engine(local_sweep, tmp_path):
    from mrr_hil.sweep.driver import run_sweep
    from mrr_hil.sweep.engines import RayEngine
    ray = _ray()
    out, _ = local_sweep
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        engine = RayEngine()                     # uses the Ray this test started, and leaves it running
        assert engine.workers() == 2
        run = run_sweep(SweepSpace(count=4, target_angle_deg=10.0), tmp_path / "ray.parquet", engine,
                        progress=False)
        assert ray.is_initialized()
    finally:
        ray.shutdown()
    assert (run.ran, run.engine) == (4, "ray")
    local, remote = _rows(out), _rows(tmp_path / "ray.parquet")
    assert [r["seed"] for r in remote] == [0, 1, 2, 3]
    # Row for row, to the last digit, every column but the wall clock's.
    for a, b in zip(local, remote):
        assert a == b, {k: (a[k], b[k]) for k in a if a[k] != b[k]}



@pytest.mark.slow
def test_identify_friction_makes_each_task_identify_its_robots_friction_first(tmp_path, local_sweep):
    """The seeds' robots have their friction drawn 0.7-1.3x the model's: with identify_friction each task
    sweeps J1, J4, J5 first, and its row says how well that fit the plant's truth."""
    import argparse

    from mrr_hil.sweep import command
    from mrr_hil.sweep.row import run_seed
    p = argparse.ArgumentParser()
    command.add_arguments(p)
    assert space_from_dict(command.space_data(p.parse_args([]))).identify_friction is False
    f = tmp_path / "s.toml"
    f.write_text("identify_friction = true\n")
    space = space_from_dict(command.space_data(p.parse_args([str(f), "--target-angle", "10"])))
    assert space.identify_friction and space.request(0).identify_friction
    assert space.identity() != SweepSpace(target_angle_deg=10.0).identity()   # one file, one kind of task
    row = run_seed(space, 70)          # seed 70: J1's f_s and J5's f_c 0.70-0.71x the model's
    assert row["identify_friction"] is True and row["failed_phase"] != "identify-friction", row["message"]
    # every phase that held the knob has its columns: the whole grasp's peak is one of theirs
    from mrr_hil.sweep.row import FORCE_PHASES
    by_phase = [row[f"{p}_radial_peak_n"] for p, phase in FORCE_PHASES.items() if phase is not None]
    assert row["closing_radial_peak_n"] is not None
    assert row["grasp_radial_peak_n"] == max(x for x in by_phase if x is not None)
    assert 0.0 < row["friction_fit_rms_nm"] < 0.01
    assert 0.0 < row["friction_param_error"] < 0.25
    import pyarrow as pa

    from mrr_hil.sweep.row import SCHEMA
    summary = summarize(pa.Table.from_pylist([row], schema=SCHEMA))
    assert [s.label for s in summary.identification] == ["friction fit RMS residual, worst joint",
                                                        "identified B, f_c, f_s off the plant's, worst",
                                                        "odometry's distance scale off the truth",
                                                        "odometry's yaw scale off the truth"]
    assert summary.identification[1].max == pytest.approx(100 * row["friction_param_error"])
    assert "| identified B, f_c, f_s off the plant's, worst (%) | 1 |" in summary.markdown()
    peak_phase = next(ph for p, ph in FORCE_PHASES.items() if ph and row[f"{p}_radial_peak_n"] == row["grasp_radial_peak_n"])
    assert summary.peak_phases == {peak_phase: 1} and f"Whole-grasp radial peak in: {peak_phase} 1 runs." in summary.markdown()
    plain = _rows(local_sweep[0])[0]           # the model's friction: no identification, nothing to report
    assert plain["identify_friction"] is False and plain["friction_fit_rms_nm"] is None
    assert plain["friction_param_error"] is None


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="Linux /proc")
def test_a_killed_sweep_takes_its_workers_with_it(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, "-m", "mrr_hil", "sweep", "--count", "6", "--out",
                             str(tmp_path / "k.parquet"), "--no-figures", *SHORT], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(workers := [k for k in _children(proc.pid)
                              if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]) < 2:
            assert time.monotonic() < deadline and proc.poll() is None, "the sweep's workers never started"
            time.sleep(0.1)
        time.sleep(1.0)                        # inside their first openings
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while alive := [w for w in workers if Path(f"/proc/{w}").exists() and
                        Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]:
            assert time.monotonic() < deadline, f"workers {alive} outlived their sweep"
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sigterm_ends_a_sweep_as_ctrl_c_does_and_the_handler_before_is_put_back():
    import signal
    import time

    from mrr_hil.sweep.command import _terminate_as_interrupt
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with _terminate_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)      # the handler runs at the next bytecode
            time.sleep(1.0)
    assert signal.getsignal(signal.SIGTERM) is before
