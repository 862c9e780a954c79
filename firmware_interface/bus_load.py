"""Bit-accurate CAN frame lengths and the bus load of a control cycle.

The frame lengths follow Linux's include/linux/can/length.h
(can_frame_bits): classic and FD, 11- and 29-bit identifiers, with or
without the worst-case dynamic bit stuffing. For an FD frame with bit-rate
switching the arbitration phase runs at the nominal rate and the data phase
at the data rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

# Field sizes in bits, as named in length.h.
HEADER_SFF = 19            # SOF, 11-bit id, RTR, IDE, FDF(r0), DLC
HEADER_EFF = 39            # SOF, 11-bit id, SRR, IDE, 18-bit id, RTR, r1, r0, DLC
HEADER_FD_SFF = 22         # SOF, id, RRS, IDE, FDF, res, BRS, ESI, DLC
HEADER_FD_EFF = 41
CRC_CLASSIC = 15
CRC_DELIMITER = 1
CRC_FD17_FIELD = 28        # stuff count 4 + CRC17 + delimiter 1 + fixed stuff 6
CRC_FD21_FIELD = 33        # stuff count 4 + CRC21 + delimiter 1 + fixed stuff 7
FOOTER = 12                # ACK slot, ACK delimiter, EOF 7, intermission 3
# Bits of an FD frame sent at the nominal rate though BRS is set: from SOF to
# BRS, then CRC delimiter and footer.
FD_ARBITRATION_SFF = 17
FD_ARBITRATION_EFF = 36

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def bitstuffing_len(destuffed_bits: int) -> int:
    """Worst-case length after stuffing: one stuff bit per 4 bits after the first 5."""
    return destuffed_bits + (destuffed_bits - 1) // 4 if destuffed_bits > 0 else 0


def frame_bits(data_len: int, fd: bool = False, extended: bool = False, stuffing: bool = True) -> int:
    """Length of one frame on the wire, in bits (Linux can_frame_bits)."""
    if fd:
        if data_len not in FD_LENGTHS:
            raise ValueError(f"CAN FD frames carry one of {FD_LENGTHS} bytes, not {data_len}")
        header = HEADER_FD_EFF if extended else HEADER_FD_SFF
        crc = CRC_FD17_FIELD if data_len <= 16 else CRC_FD21_FIELD
        body = header + 8 * data_len
        return (bitstuffing_len(body) if stuffing else body) + crc + FOOTER
    if not 0 <= data_len <= 8:
        raise ValueError(f"classic CAN frames carry 0..8 bytes, not {data_len}")
    header = HEADER_EFF if extended else HEADER_SFF
    body = header + 8 * data_len + CRC_CLASSIC
    return (bitstuffing_len(body) if stuffing else body) + CRC_DELIMITER + FOOTER


def fd_padded_len(data_len: int) -> int:
    """The FD length a payload of `data_len` bytes is padded to."""
    return next(n for n in FD_LENGTHS if n >= data_len)


def frame_time(data_len: int, bitrate: float, fd: bool = False, data_bitrate: float | None = None,
               extended: bool = False, stuffing: bool = True) -> float:
    """Time one frame occupies the bus, in seconds."""
    bits = frame_bits(data_len, fd, extended, stuffing)
    if not fd or not data_bitrate or data_bitrate == bitrate:
        return bits / bitrate
    nominal = (FD_ARBITRATION_EFF if extended else FD_ARBITRATION_SFF) + CRC_DELIMITER + FOOTER
    return nominal / bitrate + (bits - nominal) / data_bitrate


@dataclass(frozen=True)
class FrameSpec:
    """A frame sent periodically: its payload length and how often."""

    name: str
    data_len: int
    rate_hz: float


@dataclass(frozen=True)
class LoadReport:
    load: float                   # fraction of the bus' time, 0..1+
    bits_per_second: float
    per_cycle_s: float            # bus time of the frames sent every cycle
    rate_hz: float
    max_rate_hz: float            # the highest cycle rate that stays within max_load
    max_load: float

    @property
    def fits(self) -> bool:
        return self.load <= self.max_load


class BusLoadError(ValueError):
    pass


def cycle_load(per_cycle: Iterable[int | tuple[int, float]], rate_hz: float, bitrate: float = 1_000_000,
               periodic: Iterable[FrameSpec] = (), fd: bool = False, data_bitrate: float | None = None,
               max_load: float = 0.70) -> LoadReport:
    """Worst-case bus load of `per_cycle` frames sent at `rate_hz`, plus `periodic`
    frames at their own rates. A per-cycle entry is a payload length, or
    (payload length, frames per cycle) for a frame sent every few cycles."""
    if rate_hz <= 0 or bitrate <= 0:
        raise ValueError("rate and bitrate must be positive")
    pad = fd_padded_len if fd else (lambda n: n)
    entries = [(e, 1.0) if isinstance(e, int) else e for e in per_cycle]
    t_cycle = sum(frame_time(pad(n), bitrate, fd, data_bitrate) * k for n, k in entries)
    t_periodic = sum(frame_time(pad(f.data_len), bitrate, fd, data_bitrate) * f.rate_hz for f in periodic)
    load = t_cycle * rate_hz + t_periodic
    spare = max_load - t_periodic
    max_rate = spare / t_cycle if t_cycle > 0 and spare > 0 else 0.0
    return LoadReport(load, load * bitrate, t_cycle, rate_hz, max_rate, max_load)


def require_fits(report: LoadReport, what: str = "control cycle") -> LoadReport:
    """Refuse a configuration above the maximum load, naming the highest rate that fits."""
    if not report.fits:
        raise BusLoadError(
            f"{what} at {report.rate_hz:g} Hz needs {100 * report.load:.1f}% of the bus "
            f"(worst-case bit stuffing), above the {100 * report.max_load:.0f}% maximum; "
            f"the highest rate that fits is {math.floor(report.max_rate_hz)} Hz")
    return report
