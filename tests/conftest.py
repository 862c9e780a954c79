import itertools
import sys
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).parent))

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
