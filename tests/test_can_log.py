"""The task's fast ASC writer writes the file python-can's ASCWriter writes, byte for byte, and reads back."""
from __future__ import annotations

import random

import can
import pytest

from mrr_hil.service.can_log import FastASCWriter

FD_LENGTHS = (0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64)


def _frames(n: int, seed: int = 3) -> list[can.Message]:
    rng = random.Random(seed)
    t = 1_765_000_000.0 + rng.random()
    out = []
    for k in range(n):
        t += rng.choice((0.0, 1e-6, 0.000437, 0.002, 1.5))
        fd = rng.random() < 0.4
        length = rng.choice(FD_LENGTHS) if fd else rng.randint(0, 8)
        kind = rng.random()
        out.append(can.Message(
            timestamp=t, arbitration_id=rng.choice((0x0, 0x7F, 0x123, 0x80, 0x7FF)) if rng.random() < 0.7
            else rng.randrange(1 << 29), is_extended_id=None, data=bytes(rng.randrange(256) for _ in range(length)),
            is_fd=fd, bitrate_switch=fd and rng.random() < 0.5, error_state_indicator=fd and rng.random() < 0.2,
            is_rx=rng.random() < 0.5, channel=rng.choice((None, "vcan0", "can1", 0, 2, "robot")),
            is_error_frame=kind < 0.03, is_remote_frame=(not fd) and 0.03 <= kind < 0.06,
            check=False))
        m = out[-1]
        m.is_extended_id = m.arbitration_id > 0x7FF
    return out


def _write(cls, path, frames) -> list[str]:
    with cls(path) as w:
        for m in frames:
            w.on_message_received(m)
    return path.read_text().splitlines()


def test_the_same_file_as_python_cans_writer(tmp_path):
    frames = _frames(3000)
    ours = _write(FastASCWriter, tmp_path / "fast.asc", frames)
    theirs = _write(can.ASCWriter, tmp_path / "stock.asc", frames)
    # line 0 is "date <now>": the two writers were opened a moment apart
    assert ours[1:] == theirs[1:]
    assert len(ours) > len(frames)


def test_reads_back_as_python_cans_own_file_does(tmp_path):
    frames = [m for m in _frames(500, seed=11) if not m.is_error_frame]
    _write(FastASCWriter, tmp_path / "fast.asc", frames)
    _write(can.ASCWriter, tmp_path / "stock.asc", frames)
    ours, theirs = list(can.ASCReader(tmp_path / "fast.asc")), list(can.ASCReader(tmp_path / "stock.asc"))
    assert len(ours) == len(frames)
    assert all(a.equals(b) for a, b in zip(ours, theirs))
    # and what was sent comes back (an FD frame without data reads back as remote: python-can's reader)
    for sent, read in zip(frames, ours):
        assert (read.arbitration_id, bytes(read.data), read.is_fd, read.is_rx) == \
            (sent.arbitration_id, bytes(sent.data), sent.is_fd, sent.is_rx)
        assert read.timestamp == pytest.approx(sent.timestamp - frames[0].timestamp, abs=2e-6)


def test_the_recorder_writes_it(tmp_path):
    from mrr_hil.service.records import TaskRecorder
    rec = TaskRecorder(tmp_path, lambda: {"t": 0.0})
    assert isinstance(rec._writer, FastASCWriter)


def test_a_flood_of_kinds_is_still_written_as_python_can_writes_it(tmp_path, monkeypatch):
    import mrr_hil.service.can_log as can_log
    monkeypatch.setattr(can_log, "MAX_KINDS", 16)
    frames = _frames(400, seed=5)
    ours = _write(FastASCWriter, tmp_path / "fast.asc", frames)
    theirs = _write(can.ASCWriter, tmp_path / "stock.asc", frames)
    assert ours[1:] == theirs[1:]
    w = FastASCWriter(tmp_path / "x.asc")
    for m in frames:
        w.on_message_received(m)
    assert len(w._parts) == 16
    w.stop()
