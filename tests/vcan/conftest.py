"""Shared fixtures for tests that need a real SocketCAN interface (``vcan0``).

Run them with ``make test-vcan`` (``python -m tools.vcan.run_suite``), which runs
``pytest -m vcan tests/vcan`` natively when vcan0 is up, or inside a QEMU guest.
Where vcan0 is absent the tests skip, unless ``MRR_HIL_REQUIRE_VCAN=1`` is set
(run_suite sets it), in which case they fail: a broken setup must not pass as skipped.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

VCAN_CHANNEL = "vcan0"


def _vcan_problem(ifname: str) -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python/OS has no socket.AF_CAN"
    if not Path("/sys/class/net", ifname).exists():
        return f"no network interface {ifname} (needs `ip link add dev {ifname} type vcan`)"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((ifname,))
    except OSError as e:
        return f"cannot bind an AF_CAN raw socket to {ifname}: {e}"
    return None


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the SocketCAN interface to use ("vcan0"); skips if it is not usable."""
    problem = _vcan_problem(VCAN_CHANNEL)
    if problem:
        if os.environ.get("MRR_HIL_REQUIRE_VCAN") == "1":
            pytest.fail(f"MRR_HIL_REQUIRE_VCAN=1 but {problem}", pytrace=False)
        pytest.skip(f"vcan test needs SocketCAN: {problem}")
    return VCAN_CHANNEL


@pytest.fixture
def vcan_bus(vcan_channel):
    """Factory ``vcan_bus(**kwargs)`` -> python-can socketcan bus on vcan0, shut down after the test."""
    import can

    buses = []

    def make(**kwargs):
        bus = can.Bus(channel=vcan_channel, interface="socketcan", **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()
