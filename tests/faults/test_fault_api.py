"""Faults live: POST/GET/DELETE /sim/faults over real HTTP (robot in lockstep, in-process), refused
without a simulator; and a fault reaching the robot in its own process (sim realtime) over the
control connection."""
from __future__ import annotations

import time

import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.service.system import NoSimulator, SimMode, System, SystemSettings
from test_api import AUTH, LiveServer


def test_faults_through_the_api(tmp_path):
    with LiveServer(tmp_path) as s:
        c = s.client
        spec = {"kind": "silent", "target": "J2", "frames": "feedback", "cycles": 20}
        assert c.post("/sim/faults", json=spec).status_code == 401                 # token needed
        bad = c.post("/sim/faults", json={**spec, "counts": 3}, headers=AUTH)
        assert bad.status_code == 400 and "counts is not a parameter of silent" in bad.json()["detail"]
        bad = c.post("/sim/faults", json={"kind": "silent", "target": "J9"}, headers=AUTH)
        assert bad.status_code == 400 and "J9" in bad.json()["detail"]
        later = c.post("/sim/faults", json={"kind": "bus_down", "target": "bus", "at_s": 1e5}, headers=AUTH)
        assert later.status_code == 201 and later.json()["state"] == "scheduled"
        r = c.post("/sim/faults", json=spec, headers=AUTH)
        assert r.status_code == 201, r.text
        fid = r.json()["id"]
        deadline = time.monotonic() + 10
        while (f := next(x for x in c.get("/sim/faults").json()["faults"] if x["id"] == fid))["state"] != "ended":
            assert time.monotonic() < deadline, f
            time.sleep(0.05)
        assert f["frames_dropped_out"] == 20                      # 20 feedback frames of J2, no more
        listing = c.get("/sim/faults").json()
        assert listing["scheduled"] == [later.json()["id"]] and listing["active"] == []
        # The loop saw 20 missing frames: a safe stop, with the reason.
        assert "J2 feedback stale" in s.service.system.loop.snapshot().safe_stop_reason
        # /health says when, on the machine's monotonic clock (an emulated robot's stalls are on it too)
        at = c.get("/health").json()["loop"]["safe_stop_at_monotonic"]
        assert time.monotonic() - 10 < at < time.monotonic(), at
        assert c.delete(f"/sim/faults/{later.json()['id']}", headers=AUTH).status_code == 200
        assert c.delete("/sim/faults/f99", headers=AUTH).status_code == 404
        deadline = time.monotonic() + 5
        while c.get("/sim/faults").json()["scheduled"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_no_faults_without_a_simulator(virtual_channel):
    system = System(SystemSettings(sim=SimMode.NONE, bus=BusConfig(channel=virtual_channel)))
    try:
        with pytest.raises(NoSimulator, match="the robot is real"):
            system.add_fault({"kind": "bus_down", "target": "bus"})
        with pytest.raises(NoSimulator):
            system.list_faults()
    finally:
        system.stop()


# A real-time robot process: run alone on the machine (beside the vcan guest its fault's 0.2 s saw no
# SYNC at all, in CI and here under load).
@pytest.mark.realtime
def test_a_fault_reaches_the_robot_in_its_own_process(virtual_channel):
    system = System(SystemSettings(sim=SimMode.REALTIME, bus=BusConfig(channel=virtual_channel),
                                   robot_transport="unix"))
    system.start()
    try:
        j4 = system.owner.joints[3]
        deadline = time.monotonic() + 10
        while j4.feedback is None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        # (Whether the real-time loop kept up on this shared machine is not the point here: the
        # fault must reach the robot's process and show on the bus as J4's missing frames.)
        gaps0 = j4.counters.dropped
        f = system.add_fault({"kind": "silent", "target": "J4", "frames": "feedback", "seconds": 0.2})
        assert f["spec"]["target"] == "J4" and f["state"] in ("scheduled", "active")
        deadline = time.monotonic() + 10
        while (g := next(x for x in system.list_faults() if x["id"] == f["id"]))["state"] != "ended":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.1)
        # >0, not the ~100 FEEDBACKs of 0.2 s at 500 Hz: on a loaded machine the real-time loop sends fewer SYNCs
        assert g["frames_dropped_out"] > 0
        assert j4.counters.dropped > gaps0          # the host saw the gap in J4's sequence numbers (mod 32)
        assert system.remove_fault("f42") is False
    finally:
        system.stop()
