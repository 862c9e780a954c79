"""can.Message construction without the constructor's checks, for frames the codec built.

`can.Message(...)` validates and normalises its arguments (~2.7 us a frame);
a control cycle makes a dozen frames and every receiver copies each one. The
codec's frames are valid by construction, so their slots are set directly
(~1 us), as python-can's own constructor would set them.
"""
from __future__ import annotations

import can

_new = can.Message.__new__


def make_message(arbitration_id: int, data: bytes | bytearray, *, is_fd: bool = False,
                 bitrate_switch: bool = False, timestamp: float = 0.0, channel=None, is_rx: bool = True,
                 is_extended_id: bool = False, is_remote_frame: bool = False, is_error_frame: bool = False,
                 error_state_indicator: bool = False) -> can.Message:
    m = _new(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = is_remote_frame
    m.is_error_frame = is_error_frame
    m.channel = channel
    m.dlc = len(data)
    m.data = bytearray(data)
    m.is_fd = is_fd
    m.is_rx = is_rx
    m.bitrate_switch = bitrate_switch
    m.error_state_indicator = error_state_indicator
    return m


def received_copy(msg: can.Message, timestamp: float, channel=None) -> can.Message:
    """What a receiver gets of a sent frame: its own object, is_rx set, stamped."""
    m = make_message(msg.arbitration_id, msg.data, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                     timestamp=timestamp, channel=channel, is_extended_id=msg.is_extended_id,
                     is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                     error_state_indicator=msg.error_state_indicator)
    m.dlc = msg.dlc     # a remote frame's dlc is not its data's length
    return m
