"""A task's MCAP file (`<task dir>/recording.mcap`): the channels of `foxglove_channels`, written by the
Foxglove SDK's MCAP writer.

`McapSink` is a sink of `records.TaskRecorder`: it is fed on the recorder's own thread with the frames
the recorder drains from its CAN tap, its telemetry samples and the task's events, so the control
loop does nothing more than it did for the `.asc` log.  Open the file in Foxglove (or Lichtblick,
PlotJuggler); read it in Python with `mcap.reader.make_reader` (see tests/test_mcap_recording.py).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import foxglove
from foxglove.messages import LogLevel

from firmware_interface.codec import Codec
from mrr_hil.foxglove_channels import RobotChannels, grasp_wrench_sample
from mrr_hil.records import MCAP_NAME  # noqa: F401  (re-exported: the file's name in a task's directory)

_LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}


class McapSink:
    """One MCAP file on a Context of its own (no other sink, e.g. the live server, sees its channels)."""

    def __init__(self, path: Path | str, codec: Codec, joint_names: list[str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._context = foxglove.Context()
        # allow_overwrite: `open-door --mcap out.mcap` run twice replaces the file, as a plot would be
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._context)
        self.channels = RobotChannels(self._context, codec, joint_names)
        self.frame = self.channels.frame
        self.sample = self.channels.sample
        self.closed = False

    def event(self, kind: str, t: float, data: Any) -> None:
        """A task event queued by the recorder: ("progress", Progress-like dict), ("truth", wrench
        dict), ("log", (level, message))."""
        ch = self.channels
        if kind == "progress":
            ch.task_progress(t, data.get("phase"), data.get("progress"), data.get("door_angle_deg"),
                             data.get("estimate"), data.get("message") or "")
        elif kind == "truth":
            ch.grasp_wrench(t, data)
        elif kind == "log":
            level, message = data
            ch.log_line(t, message, _LEVELS.get(level, LogLevel.Info))
        else:
            raise ValueError(f"unknown recording event {kind!r}")

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.channels.counts)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.channels.close()
            self._writer.close()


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


def codec_and_names(owner: Any) -> tuple[Codec, list[str]]:
    """A codec of its own for the recorder's thread (the bus owner's belongs to the loop's) and the
    joints' names, from a bus owner."""
    c = owner.codec
    return Codec(c.protocol, c.joint_nodes, c.base_node, c.fd), [j.name for j in owner.joints]
