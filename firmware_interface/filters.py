"""Receive filters by node: in the kernel where the interface has them.

python-can applies filters in software when the interface cannot, inside
recv(): a non-matching frame then makes recv(timeout=0) return None with
later frames still queued, which would end a non-blocking drain early. So
where the kernel cannot filter, we install none and the caller filters
after receiving (`accepts`).
"""
from __future__ import annotations

from typing import Iterable

import can

from firmware_interface.protocol import NODE_SHIFT

NODE_MASK = 0x7FF & ~((1 << NODE_SHIFT) - 1)


def install_node_filters(bus: can.BusABC, nodes: Iterable[int], exact_ids: Iterable[int] = ()) -> bool:
    """Filter to the given nodes' identifiers (and `exact_ids`: other protocols' identifiers, e.g. an MIT
    module's); True if the interface filters in the kernel."""
    filters = [{"can_id": n << NODE_SHIFT, "can_mask": NODE_MASK, "extended": False} for n in nodes]
    filters += [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in exact_ids]
    bus.set_filters(filters)
    # python-can's socketcan sets _is_filtered once the kernel took the filters.
    if getattr(bus, "_is_filtered", False):
        return True
    bus.set_filters(None)
    return False


def node_of(msg: can.Message) -> int:
    return msg.arbitration_id >> NODE_SHIFT
