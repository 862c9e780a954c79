"""The task's ASC log, written line for line as python-can's `can.ASCWriter` writes it, at a seventh of its cost.

The recorder's thread writes every frame of a task here while the control loop runs in the same
interpreter: at 1 kHz that is ~13,000 frames a second, and python-can's writer formats each one from
scratch (a regular expression on the channel, two dozen keyword fields into a format string: 6.4 us a
frame here, 0.9 us this way; `bench/can_log.py`).  During a real-time opening at 1 kHz the recorder held
the GIL 18 % of the time against the loop's 31 % (`py-spy --gil`), most of it in that writer, and the
loop's thread waited for it.  A bus carries few distinct frame kinds (identifier, direction, length,
flags), so the text around a frame's data is built once per kind, by python-can's own format strings,
and each frame costs its timestamp and its data's hex.  Frames this path does not know (error and
remote frames, and the first, which writes the header) go to `can.ASCWriter` itself.
tests/test_can_log.py checks the files are the same byte for byte.
"""
from __future__ import annotations

from typing import Any

import can
from can.util import channel2int, len2dlc

MAX_KINDS = 4096     # frame kinds remembered; beyond them (a fault injector's flood) each line is python-can's
_SPLIT = "\x00"      # stands in for the data while a kind's text is formatted (never in hex text)


class FastASCWriter(can.ASCWriter):
    """`can.ASCWriter` with a per-frame-kind cache of each line's fixed text (same file, same API)."""

    def __init__(self, file: Any, channel: int = 1, **kwargs: Any) -> None:
        super().__init__(file, channel=channel, **kwargs)
        self._parts: dict[tuple, tuple[str, str]] = {}

    def on_message_received(self, msg: can.Message) -> None:
        if not self.header_written or msg.is_error_frame or msg.is_remote_frame or msg.timestamp is None:
            super().on_message_received(msg)
            return
        data = msg.data
        key = (msg.channel, msg.arbitration_id, msg.is_extended_id, msg.is_rx, msg.is_fd, msg.dlc, len(data),
               msg.bitrate_switch, msg.error_state_indicator)
        parts = self._parts.get(key)
        if parts is None:
            if len(self._parts) >= MAX_KINDS:        # a flood of random identifiers: python-can's own way
                super().on_message_received(msg)
                return
            parts = self._parts[key] = self._line_parts(msg)
        # log_event's arithmetic: relative to the first frame's time
        t = msg.timestamp
        if t >= self.started:
            t -= self.started
        self.file.write(f"{t: 9.6f} {parts[0]}{data.hex(' ').upper()}{parts[1]}\n")

    def _line_parts(self, msg: can.Message) -> tuple[str, str]:
        """The text before and after a data frame's hex, as ASCWriter.on_message_received formats it."""
        channel = channel2int(msg.channel)
        channel = self.channel if channel is None else channel + 1
        arb_id = f"{msg.arbitration_id:X}" + ("x" if msg.is_extended_id else "")
        direction = "Rx" if msg.is_rx else "Tx"
        if msg.is_fd:
            flags = 1 << 12 | (1 << 13 if msg.bitrate_switch else 0) | (1 << 14 if msg.error_state_indicator else 0)
            text = self.FORMAT_MESSAGE_FD.format(
                channel=channel, id=arb_id, dir=direction, symbolic_name="",
                brs=1 if msg.bitrate_switch else 0, esi=1 if msg.error_state_indicator else 0,
                dlc=len2dlc(msg.dlc), data_length=len(msg.data), data=_SPLIT, message_duration=0,
                message_length=0, flags=flags, crc=0, bit_timing_conf_arb=0, bit_timing_conf_data=0,
                bit_timing_conf_ext_arb=0, bit_timing_conf_ext_data=0)
        else:
            text = self.FORMAT_MESSAGE.format(channel=channel, id=arb_id, dir=direction, dtype=f"d {msg.dlc:x}",
                                              data=_SPLIT)
        before, after = text.split(_SPLIT)
        return before, after
