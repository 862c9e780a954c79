"""The mode table: every transition, legal and not; acknowledgement, timeout, faults."""
import itertools

import pytest

from firmware_interface.types import Fault, JointStatus, Mode, ModuleState
from mrr_hil.control.joint_modes import (TRANSITIONS, HostMode, JointModeManager, ModeTransitionError, observed_mode,
                                 transition_refusal)

LEGAL = {
    ("DISABLED", "BRAKED"), ("DISABLED", "POST_ACTIVE"),
    ("BRAKED", "DISABLED"), ("BRAKED", "POST_ACTIVE"),
    ("POST_ACTIVE", "DISABLED"), ("POST_ACTIVE", "BRAKED"), ("POST_ACTIVE", "ACTIVE"), ("POST_ACTIVE", "PASSIVE"),
    ("ACTIVE", "BRAKED"), ("ACTIVE", "POST_ACTIVE"), ("ACTIVE", "PASSIVE"),
    ("PASSIVE", "BRAKED"), ("PASSIVE", "POST_ACTIVE"), ("PASSIVE", "ACTIVE"),
}


@pytest.mark.parametrize("frm,to", list(itertools.product([m.name for m in HostMode], [m.name for m in Mode])))
def test_every_transition(frm, to):
    reason = transition_refusal(1, HostMode[frm], HostMode[to])
    if frm == to or (frm, to) in LEGAL:
        assert reason is None
    else:
        assert reason is not None and "J2" in reason and frm in reason and to in reason


def test_table_is_the_documented_one():
    assert {(a.name, b.name) for a, bs in TRANSITIONS.items() for b in bs} == LEGAL


def status(mode, state=ModuleState.READY, faults=Fault.NONE):
    return JointStatus(state, mode, faults)


def test_prepare_refuses_with_reason_and_accepts_legal():
    modes = [HostMode.POST_ACTIVE] * 5
    sw = JointModeManager.prepare({0: HostMode.PASSIVE, 1: HostMode.ACTIVE}, modes, goals={1: 0.5})
    assert sw.targets == {0: HostMode.PASSIVE, 1: HostMode.ACTIVE}
    with pytest.raises(ModeTransitionError, match="DISABLED -> ACTIVE is not allowed"):
        JointModeManager.prepare({2: HostMode.ACTIVE}, [HostMode.DISABLED] * 5)
    with pytest.raises(ModeTransitionError, match="out of range"):
        JointModeManager.prepare({7: HostMode.ACTIVE}, modes)
    with pytest.raises(ModeTransitionError, match="pending"):
        JointModeManager.prepare({0: HostMode.ACTIVE}, modes, pending={0: HostMode.PASSIVE})
    with pytest.raises(ModeTransitionError, match="goal needs"):
        JointModeManager.prepare({0: HostMode.PASSIVE}, modes, goals={0: 0.1})
    with pytest.raises(ModeTransitionError, match="clear it"):
        JointModeManager.prepare({0: HostMode.DISABLED}, [HostMode.FAULT] * 5)
    with pytest.raises(ModeTransitionError, match="FAULT is not a module mode"):
        JointModeManager.prepare({0: HostMode.FAULT}, modes)


def test_a_module_mode_is_taken_as_its_host_mode():
    """The one conversion: callers holding the wire's Mode (or its name) get the same switch."""
    modes = [HostMode.POST_ACTIVE] * 5
    for target in (Mode.PASSIVE, "PASSIVE", HostMode.PASSIVE):
        assert JointModeManager.prepare({0: target}, modes).targets == {0: HostMode.PASSIVE}
    with pytest.raises(ModeTransitionError, match="not a module mode"):
        JointModeManager.prepare({0: "SIDEWAYS"}, modes)


def test_host_view_is_the_acknowledged_mode():
    mm = JointModeManager(2, ack_timeout_cycles=5)
    mm.update([status(Mode.POST_ACTIVE)] * 2, 0)
    issue = mm.perform(JointModeManager.prepare({0: HostMode.ACTIVE}, mm.modes), cycle=1)
    assert issue == [(0, HostMode.ACTIVE)]
    # Not acknowledged yet: the host still sees POST_ACTIVE.
    assert mm.update([status(Mode.POST_ACTIVE)] * 2, 2) == []
    assert mm.modes[0] == HostMode.POST_ACTIVE and 0 in mm.pending
    ev = mm.update([status(Mode.ACTIVE), status(Mode.POST_ACTIVE)], 3)
    assert [(e.kind, e.joint, e.mode) for e in ev] == [("entered", 0, HostMode.ACTIVE)]
    assert mm.modes[0] == HostMode.ACTIVE and not mm.pending


def test_pending_request_times_out_with_reason():
    mm = JointModeManager(1, ack_timeout_cycles=3)
    mm.update([status(Mode.POST_ACTIVE)], 0)
    mm.perform(JointModeManager.prepare({0: HostMode.PASSIVE}, mm.modes), cycle=1)
    assert mm.update([status(Mode.POST_ACTIVE)], 2) == []
    ev = mm.update([status(Mode.POST_ACTIVE)], 4)
    assert ev[0].kind == "timeout" and "not acknowledged within 3 cycles" in ev[0].message
    assert "POST_ACTIVE" in ev[0].message and not mm.pending


def test_perform_revalidates():
    mm = JointModeManager(1, 3)
    mm.update([status(Mode.POST_ACTIVE)], 0)
    sw = JointModeManager.prepare({0: HostMode.ACTIVE}, mm.modes)
    mm.update([status(Mode.BRAKED)], 1)          # the module braked in between
    with pytest.raises(ModeTransitionError, match="BRAKED -> ACTIVE"):
        mm.perform(sw, 2)


def test_faults_and_unrequested_changes_are_observed():
    mm = JointModeManager(1, 3)
    mm.update([status(Mode.ACTIVE)], 0)
    ev = mm.update([status(Mode.ACTIVE, ModuleState.FAULT, Fault.OVER_TORQUE)], 1)
    assert ev[0].kind == "fault" and "OVER_TORQUE" in ev[0].message and mm.modes[0] == HostMode.FAULT
    mm2 = JointModeManager(1, 3)
    mm2.update([status(Mode.ACTIVE)], 0)
    ev = mm2.update([status(Mode.BRAKED)], 1)
    assert ev[0].kind == "entered" and "unrequested" in ev[0].message
    assert observed_mode(status(Mode.PASSIVE, ModuleState.ESTOP)) == HostMode.ESTOPPED
    assert observed_mode(None) == HostMode.DISABLED
