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


def codec_frame(arbitration_id: int, data: bytes, fd: bool) -> can.Message:
    """A frame the codec encoded: make_message with its defaults, positional (a frame per call,
    ~11 a control cycle: the keyword-argument call costs as much as setting the slots)."""
    m = _new(can.Message)
    m.timestamp = 0.0
    m.arbitration_id = arbitration_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.dlc = len(data)
    m.data = bytearray(data)
    m.is_fd = fd
    m.is_rx = True
    m.bitrate_switch = fd
    m.error_state_indicator = False
    return m


def received_copy(msg: can.Message, timestamp: float, channel=None) -> can.Message:
    """What a receiver gets of a sent frame: its own object, is_rx set, stamped.

    A copy, not the sent object, as on vcan: the receiver's frame differs from the sender's
    (is_rx, timestamp, channel), the sender may stamp its own after the send (BusOwner's taps
    do), several members may receive the same frame, and no receiver may change what the
    sender or another receiver sees (hence data copied too). Slots set directly: this runs
    for every frame delivered.
    """
    m = _new(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = msg.arbitration_id
    m.is_extended_id = msg.is_extended_id
    m.is_remote_frame = msg.is_remote_frame
    m.is_error_frame = msg.is_error_frame
    m.channel = channel
    m.dlc = msg.dlc     # a remote frame's dlc is not its data's length
    m.data = bytearray(msg.data)
    m.is_fd = msg.is_fd
    m.is_rx = True
    m.bitrate_switch = msg.bitrate_switch
    m.error_state_indicator = msg.error_state_indicator
    return m
