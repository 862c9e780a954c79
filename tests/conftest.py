import itertools
import os
import sys
from pathlib import Path

import can
import pytest

from mrr_hil.realtime import CpuWakeupLatency

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session", autouse=True)
def cpu_wakeup_latency():
    """The session with the machine's CPUs kept out of idle halt, where permitted (docs/sim.md).

    The tests hand work between threads and processes all the time (an HTTP client and its server,
    a host and its robot's process); on a VM each hand-off that finds a vCPU halted waits for the
    VM's host to give it back. 18 Dec 2026, the API, OpenAPI and robot-process tests: 34.5 s
    against 38.1 s wall (median of 3 pairs), 0.89x the CPU. MRR_HIL_TEST_CPU_LATENCY_US=none: not held
    (the vcan guest's tests run so)."""
    want = os.environ.get("MRR_HIL_TEST_CPU_LATENCY_US", "0").strip().lower()
    if want == "none":
        yield None
        return
    req = CpuWakeupLatency(int(want))
    req.acquire()
    yield req
    req.release()

_channels = itertools.count()


@pytest.fixture
def virtual_channel() -> str:
    """A fresh python-can virtual channel name per test, so tests never hear each other."""
    return f"mrr-test-{next(_channels)}"


@pytest.fixture
def virtual_bus_pair(virtual_channel):
    a = can.Bus(interface="virtual", channel=virtual_channel)
    b = can.Bus(interface="virtual", channel=virtual_channel)
    yield a, b
    a.shutdown()
    b.shutdown()
