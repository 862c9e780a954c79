"""can-utils interop with the emulated robot on vcan0.

- A frame typed by hand with `cansend` is obeyed by the emulated module exactly as the
  host's own frames are (the DBC is the one definition, not this code base's codec).
- `candump -L` of a short lockstep run (commands + SYNC, the robot's answers) decodes
  with plain cantools against the DBC alone, every line, and the values make sense.
"""
from __future__ import annotations

import os
import queue
import subprocess
import threading
import time
from pathlib import Path

import can
import cantools
import pytest

from firmware_interface.types import BaseCommand, JointCommand, Mode, ModeResult, ModuleState, ParamStatus

pytestmark = pytest.mark.vcan

SLOW = 10.0 if os.environ.get("MRR_HIL_VCAN_GUEST") == "1" else 1.0   # as in conftest
REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "firmware_interface" / "mrr_joint.dbc"
START_Q = (0.0, 1.2, -2.2, 1.0, 0.0)    # the plant's start configuration


def test_cansend_frames_are_obeyed(host, tools, vcan_channel):
    codec, j1, j2 = host.codec, host.joints[0], host.joints[1]
    # The hand-typed frames are the protocol's (checked against the codec, built from the DBC)
    set_mode = "024#0307"            # J1 (node 1) SET_MODE: mode 3 = POST_ACTIVE, token 7
    assert bytes(codec.set_mode(1, Mode.POST_ACTIVE, 7).data).hex().upper() == "0307"
    brake = "026#01"                 # J1 BRAKE engage
    write_kp = "04A#09D4300000"      # J2 (node 2) PARAM_WRITE: param 9 = kp, 12500 x 0.001 = 12.5 N m/rad
    assert bytes(codec.param_write(2, "kp", 12.5).data).hex().upper() == "09D4300000"
    read_kp = "049#09"               # J2 PARAM_READ kp
    sync = "001#05204E"              # SYNC counter 5, period 0x4E20 us = 20 ms
    assert bytes(codec.sync(5, 0.02).data).hex().upper() == "05204E"

    tools.cansend(vcan_channel, set_mode)
    host.expect(lambda: j1.last_ack is not None and j1.last_ack.token == 7, "J1 MODE_ACK for cansend's SET_MODE")
    ack = j1.last_ack
    assert (ack.requested, ack.actual, ack.result) == (Mode.POST_ACTIVE, Mode.POST_ACTIVE, ModeResult.OK)
    t0 = host.owner.clock()
    tools.cansend(vcan_channel, brake)
    host.expect(host.fresh_status(j1, t0), "J1 heartbeat after cansend's BRAKE")
    assert j1.status.mode is Mode.POST_ACTIVE and j1.status.brake_engaged and j1.status.state is ModuleState.READY

    j2.params.pop("kp", None)
    tools.cansend(vcan_channel, write_kp)
    host.expect(lambda: "kp" in j2.params, "J2 PARAM_VALUE for cansend's PARAM_WRITE")
    assert j2.params["kp"].status is ParamStatus.OK and j2.params["kp"].value == pytest.approx(12.5)
    j2.params.pop("kp")
    tools.cansend(vcan_channel, read_kp)
    host.expect(lambda: "kp" in j2.params, "J2 PARAM_VALUE for cansend's PARAM_READ")
    assert j2.params["kp"].value == pytest.approx(12.5)

    before = [j.feedback for j in host.joints]
    tools.cansend(vcan_channel, sync)
    host.expect(lambda: all(j.feedback is not b for j, b in zip(host.joints, before)),
                "FEEDBACK from every joint after cansend's SYNC")
    assert host.joints[1].feedback.position == pytest.approx(START_Q[1], abs=0.02)

    tools.cansend(vcan_channel, "04A#0900000000")     # kp back to 0
    assert host.param(j2, "kp").value == 0.0
    # (the host also receives cansend's five requests to J1/J2, another sender's frames of its
    # nodes: BusOwner counts those in unknown_ids; nothing was malformed)
    assert host.owner.counters.malformed == 0 and host.owner.counters.error_frames == 0


class _Lines:
    def __init__(self, proc: subprocess.Popen):
        self.q: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._pump, args=(proc,), daemon=True).start()

    def _pump(self, proc):
        for line in proc.stdout:
            line = line.rstrip("\n")
            self.all.append(line)
            self.q.put(line)

    def quiet(self, quiet: float) -> None:
        """Wait until candump has printed nothing new for `quiet` seconds."""
        n = -1
        while n != len(self.all):
            n = len(self.all)
            time.sleep(quiet)

    def wait_for(self, pred, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                if pred(self.q.get(timeout=left)):
                    return True
            except queue.Empty:
                return False
        return False


def test_candump_log_decodes_with_cantools(host, tools, vcan_channel, tmp_path):
    t_begin = time.monotonic()
    candump = tools.need_tool("candump")
    o, codec, j1, base = host.owner, host.codec, host.joints[0], host.base
    proc = subprocess.Popen([candump, "-L", vcan_channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        lines = _Lines(proc)
        # candump says nothing when ready: probe with a protocol frame until it shows one
        for _ in range(50):
            assert o.send(codec.param_read(1, "heartbeat_rate"))
            if lines.wait_for(lambda s: " 029#" in s, 0.2 * SLOW):
                break
            assert proc.poll() is None, proc.stderr.read()
        else:
            pytest.fail("candump never showed a probe frame")
        t_ready = time.monotonic()
        host.settle(0.1 * SLOW)
        lines.quiet(0.2 * SLOW)
        start = len(lines.all)
        out0, in0 = o.counters.frames_out, o.counters.frames_in

        # a short run: J1 POST_ACTIVE, the others DISABLED, the base enabled at rest, 30 cycles
        assert host.set_mode(0, Mode.POST_ACTIVE).result is ModeResult.OK

        def cycle(_k):
            frames = [j.command_frame(JointCommand(Mode.POST_ACTIVE if j is j1 else Mode.DISABLED, 0.0,
                                                   j.feedback.position if j.feedback else START_Q[i], 0.0))
                      for i, j in enumerate(host.joints)]
            return frames + [base.command_frame(BaseCommand(0.0, 0.0, True))]
        host.sync(15, cycle)
        assert host.param(host.joints[2], "gear_ratio").status is ParamStatus.OK
        host.sync(15, cycle)
        assert host.set_mode(0, Mode.DISABLED).result is ModeResult.OK
        host.settle(0.3 * SLOW)
        sent, received = o.counters.frames_out - out0, o.counters.frames_in - in0
        lines.quiet(0.2 * SLOW)
    finally:
        proc.terminate()
        proc.wait(timeout=10 * SLOW)
    time.sleep(0.1)
    log_lines = lines.all[start:]
    log = tmp_path / "candump.log"
    log.write_text("\n".join(log_lines) + "\n")
    # every frame on the bus in the window is in the log: the host's and the robot's
    assert len(log_lines) == sent + received, (len(log_lines), sent, received)
    assert received > 30 * 5

    t_run = time.monotonic()
    # plain cantools, the DBC alone
    db = cantools.database.load_file(str(DBC))
    t_load = time.monotonic()
    msgs = list(can.io.CanutilsLogReader(str(log)))
    assert len(msgs) == len(log_lines)
    decoded: dict[str, list[dict]] = {}
    for m in msgs:
        assert not m.is_extended_id and not m.is_error_frame and m.channel == vcan_channel
        name = db.get_message_by_frame_id(m.arbitration_id).name
        decoded.setdefault(name, []).append(db.decode_message(m.arbitration_id, m.data, decode_choices=False))
    kinds = set(decoded)
    for need in ("SYNC", "J1_SET_MODE", "J1_MODE_ACK", "J3_PARAM_READ", "J3_PARAM_VALUE", "BASE_COMMAND",
                 "BASE_ODOMETRY", "BASE_SPEEDS", *(f"J{i}_{k}" for i in range(1, 6) for k in ("COMMAND", "FEEDBACK",
                                                                                             "HEARTBEAT"))):
        assert need in kinds, (need, sorted(kinds))
    # the values make sense
    syncs = decoded["SYNC"]
    assert len(syncs) == 30
    assert all(s["period"] == pytest.approx(0.02) for s in syncs)
    assert all((b["counter"] - a["counter"]) % 256 == 1 for a, b in zip(syncs, syncs[1:]))
    for i in range(5):
        fbs = decoded[f"J{i + 1}_FEEDBACK"]
        assert len(fbs) == 30
        assert all((b["seq"] - a["seq"]) % 32 == 1 for a, b in zip(fbs, fbs[1:]))
        tol = 0.02 if i in (1, 2, 3) else 0.3      # J2..J4 braked under the arm's weight; J1, J5 vertical
        assert all(f["position"] == pytest.approx(START_Q[i], abs=tol) for f in fbs), (i, fbs[-1])
        assert all(abs(f["velocity"]) < 0.5 for f in fbs)
        # the host's own codec agrees with cantools on the last one
        assert host.joints[i].feedback.position == pytest.approx(fbs[-1]["position"], abs=1e-9)
        hbs = decoded[f"J{i + 1}_HEARTBEAT"]
        assert all(h["protocol_version"] == int(db.dbc.attributes["ProtocolVersion"].value) for h in hbs)
        assert all(h["state"] == int(ModuleState.READY) and h["faults"] == 0 for h in hbs)
    assert all(c["mode"] == int(Mode.POST_ACTIVE) for c in decoded["J1_COMMAND"])
    acks = decoded["J1_MODE_ACK"]
    assert [(a["requested"], a["actual"], a["result"]) for a in acks] == [(3, 3, 0), (0, 0, 0)]
    pv = decoded["J3_PARAM_VALUE"][-1]
    assert pv["param_id"] == 16 and pv["status"] == 0 and pv["gear_ratio"] == pytest.approx(
        host.joints[2].params["gear_ratio"].value)
    assert len(decoded["BASE_ODOMETRY"]) == 3 and len(decoded["BASE_SPEEDS"]) == 3
    assert all(abs(s["speed"]) < 0.01 and abs(s["yaw_rate"]) < 0.05 for s in decoded["BASE_SPEEDS"])
    assert all(abs(od["x"]) < 0.5 and abs(od["y"]) < 0.5 for od in decoded["BASE_ODOMETRY"])
    print(f"candump ready {t_ready - t_begin:.1f} s, run {t_run - t_ready:.1f} s, "
          f"load_file {t_load - t_run:.1f} s, decode {time.monotonic() - t_load:.1f} s, {len(msgs)} frames")
