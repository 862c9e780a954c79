"""A task's MCAP file (`<task dir>/recording.mcap`): the channels of `foxglove_channels`, written by the
Foxglove SDK's MCAP writer.

`McapSink` is a sink of `records.TaskRecorder`: it is fed on the recorder's own thread with the frames
the recorder drains from its CAN tap, its telemetry samples and the task's events, so the control
loop does nothing more than it did for the `.asc` log; the file is built once the task has ended.  Open the file in Foxglove (or Lichtblick,
PlotJuggler); read it in Python with `mcap.reader.make_reader` (see tests/test_mcap_recording.py).
"""
from __future__ import annotations

import logging
import mmap
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import LogLevel

from firmware_interface.codec import Codec
from firmware_interface.joint_driver import FrameReader
from mrr_hil.control.pacing import set_thread_background
from mrr_hil.recording.foxglove_channels import RobotChannels, grasp_wrench_sample
from mrr_hil.service.records import MCAP_NAME  # noqa: F401  (re-exported: the file's name in a task's directory)

log = logging.getLogger("mrr_hil.recording.mcap_recording")

BUILD_NICE = 10        # the builder is the least urgent work in the process: it gives way to everything else

_LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}


class McapSink:
    """One MCAP file, written once the task has ended.

    While the task runs it costs the recorder's thread next to nothing: each frame is packed into a
    spill file beside the recording (~1 us), samples and events are kept.  `close()` then builds the
    MCAP on a thread of its own, while the robot holds still: it decodes the frames into the channels
    (~11 us a frame here, about as much as the .asc writer costs during the task), writes
    `recording.mcap.part` and renames it `recording.mcap`, so a file of that name is always complete.
    Decoding the frames during the task instead doubled the loop's wake-up lateness p99 of a real-time
    opening on this 2-core machine (docs/api.md, "Records")."""

    def __init__(self, path: Path | str, codec: Codec, joint_names: list[str] | None = None,
                 readers: Sequence[tuple[int, FrameReader]] = (), yield_gil: bool = True):
        """yield_gil: the builder hands the GIL over every 64 frames, for a loop paced in real time (a
        free-running lockstep loop always wants it: the build would take ten times longer)."""
        self.path = Path(path)
        self._yield_every = 64 if yield_gil else 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.part = self.path.with_name(self.path.name + ".part")
        self.spill_path = self.path.with_name(self.path.name + ".frames")
        self._codec, self._names, self._readers = codec, joint_names, list(readers)
        self._spill = open(self.spill_path, "wb", buffering=1 << 20)
        self._pack = _FRAME_HEAD.pack
        self._samples: list[dict[str, Any]] = []
        self._events: list[tuple[str, float, Any]] = []
        self.counts: dict[str, int] = {}
        self.error: str | None = None
        self.closed = False
        self._builder: threading.Thread | None = None
        with _BUILDS_LOCK:          # from now until the file is written: is_building() says so
            _BUILDS.add(self)

    # During the task: the recorder's thread -----------------------------------------
    def frame(self, msg) -> None:
        data = bytes(msg.data)
        t = msg.timestamp if msg.timestamp > 1e9 else time.time()
        self._spill.write(self._pack(t, msg.arbitration_id, msg.is_rx, len(data)) + data)

    def sample(self, s: dict[str, Any]) -> None:
        self._samples.append(s)

    def event(self, kind: str, t: float, data: Any) -> None:
        """A task event queued by the recorder: ("progress", Progress-like dict), ("truth", wrench
        dict), ("log", (level, message))."""
        if kind not in ("progress", "truth", "log"):
            raise ValueError(f"unknown recording event {kind!r}")
        self._events.append((kind, t, data))

    def close(self) -> None:
        """The task's records are complete: build the file on a thread of its own (wait() joins it)."""
        if self.closed:
            return
        self.closed = True
        self._spill.close()
        self._builder = threading.Thread(target=self._build_safely, name="mrr-mcap-build", daemon=True)
        self._builder.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the file; True once it is written (or the build failed: see error)."""
        if self._builder is not None:
            self._builder.join(timeout)
            return not self._builder.is_alive()
        return self.closed

    # After it: the builder's thread ---------------------------------------------------
    def _build_safely(self) -> None:
        # Started by the recorder's thread, it would inherit the HTTP server's SCHED_FIFO: seconds of CPU
        # at a real-time priority, during the next task's first seconds when tasks follow each other.
        set_thread_background(BUILD_NICE)
        try:
            self.counts = self.build()
        except Exception as exc:
            self.error = f"MCAP build failed: {exc!r}"
            log.error("%s: %s", self.path, self.error)
        finally:
            with _BUILDS_LOCK:
                _BUILDS.discard(self)

    def build(self) -> dict[str, int]:
        context = foxglove.Context()        # a context of its own: no other sink (the live server) sees it
        # compression_threads=0: zstd compresses each chunk on this thread; its default starts one
        # compression thread per core, which on a 2-core robot computer compete with the control
        # loop and the emulated robot for the CPU.
        writer = foxglove.open_mcap(self.part, allow_overwrite=True, context=context,
                                    writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd,
                                                                    compression_threads=0))
        ch = RobotChannels(context, self._codec, self._names, self._readers)
        try:
            self._replay_frames(ch)
            for s in self._samples:
                ch.sample(s)
            for kind, t, data in self._events:
                if kind == "progress":
                    ch.task_progress(t, data.get("phase"), data.get("progress"), data.get("door_angle_deg"),
                                     data.get("estimate"), data.get("message") or "")
                elif kind == "truth":
                    ch.grasp_wrench(t, data)
                else:
                    level, message = data
                    ch.log_line(t, message, _LEVELS.get(level, LogLevel.Info))
        finally:
            ch.close()
            writer.close()
        os.replace(self.part, self.path)
        self.spill_path.unlink(missing_ok=True)
        return dict(ch.counts)

    def _replay_frames(self, ch: RobotChannels) -> None:
        size = self.spill_path.stat().st_size
        if size == 0:
            return
        head, feed = _FRAME_HEAD, ch.frame_fields
        n_head, every = head.size, self._yield_every
        with open(self.spill_path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            off, n = 0, 0
            while off < size:
                t, aid, rx, length = head.unpack_from(buf, off)
                off += n_head
                feed(t, aid, buf[off:off + length], rx)
                off += length
                n += 1
                if every and n % every == 0:
                    time.sleep(0)        # the GIL to the control loop's thread, which keeps running


_FRAME_HEAD = struct.Struct("<dI?B")         # wall time s, identifier, received, payload length; then payload
_BUILDS: set[McapSink] = set()
_BUILDS_LOCK = threading.Lock()


def is_building(path: Path | str) -> bool:
    """Whether the MCAP file at `path` is still to come: its task is being recorded, or has ended a moment
    ago and the file is being built."""
    path = Path(path)
    with _BUILDS_LOCK:
        return any(s.path == path for s in _BUILDS)


def wait_for_builds(timeout: float) -> list[Path]:
    """Wait (at most `timeout` s in all) for the MCAP files still being built; returns those that were not."""
    end = time.monotonic() + timeout
    with _BUILDS_LOCK:
        pending = [s for s in _BUILDS if s.closed]      # (one still recording has its task to stop first)
    for sink in pending:
        sink.wait(max(0.0, end - time.monotonic()))
    return [s.path for s in pending if s._builder is not None and s._builder.is_alive()]


class GraspWrenchProbe:
    """A ground-truth probe for an emulator in this process: every `every`-th SYNC, the grasp's force
    on the knob, handed to `recorder.ground_truth` (a queue put).  Probes run on the simulator's thread
    after a SYNC, where the plant is consistent; the other SYNCs cost one counter step."""

    def __init__(self, system: Any, recorder: Any, every: int):
        self.system, self.recorder, self.every = system, recorder, max(1, int(every))
        self._k = 0

    def __call__(self, plant) -> None:
        self._k += 1
        if self._k % self.every:
            return
        self.recorder.ground_truth(time.time(), grasp_wrench_sample(plant, self.system.phase))

    def attach(self) -> "GraspWrenchProbe":
        emu = self.system.emulator
        emu.probes = [*emu.probes, self]       # replaced, not mutated: the simulator may be iterating it
        return self

    def detach(self) -> None:
        emu = self.system.emulator
        emu.probes = [p for p in emu.probes if p is not self]


def frame_decoding(owner: Any) -> tuple[Codec, list[str], list[tuple[int, FrameReader]]]:
    """What the recorder's thread decodes the bus with, from a bus owner: a codec of its own for the
    project's modules (the owner's belongs to the loop), every joint's name in the robot's order, and a
    reader of each other protocol's module (MIT, ODrive, CiA 402: joint index, reader)."""
    c = owner.codec
    readers = [(i, j.frame_reader()) for i, j in enumerate(owner.joints) if j.protocol != "mrr"]
    return Codec(c.protocol, c.joint_nodes, c.base_node, c.fd), [j.name for j in owner.joints], readers