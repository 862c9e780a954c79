"""Per-joint working modes: the host's view, the transition table, prepare/perform switches.

The host's view of a joint's mode is what the module ACKNOWLEDGED in its
heartbeat (JointStatus.mode, or FAULT/ESTOPPED from JointStatus.state), never
what was asked.  A switch is *prepared* outside the loop (validated against
the table and the latest acknowledged modes; an illegal one is refused with a
reason) and *performed* inside it (re-validated, request_mode issued, a
pending entry with a deadline recorded).  Pending requests are resolved by
the acknowledgement or time out with a reason.

Transition table (requests; FAULT/ESTOPPED are only ever observed):

    from \\ to     DISABLED  BRAKED  POST_ACTIVE  ACTIVE  PASSIVE
    DISABLED         =        yes       yes        -       -
    BRAKED          yes        =        yes        -       -
    POST_ACTIVE     yes       yes        =        yes     yes
    ACTIVE           -        yes       yes        =      yes
    PASSIVE          -        yes       yes       yes      =
    FAULT / ESTOPPED: nothing (clear the fault / e-stop on the bus first)

Rationale: a joint is only released (ACTIVE or PASSIVE) from a state in
which the host already holds it (POST_ACTIVE), so it never drops under
gravity; a moving joint (ACTIVE/PASSIVE) may always be braked (safe stop) or
held, but not just switched off.
"""
from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from firmware_interface.types import JointStatus, Mode, ModuleState


class HostMode(enum.Enum):
    DISABLED = "DISABLED"
    PASSIVE = "PASSIVE"
    ACTIVE = "ACTIVE"
    POST_ACTIVE = "POST_ACTIVE"
    BRAKED = "BRAKED"
    FAULT = "FAULT"
    ESTOPPED = "ESTOPPED"

    # Members are singletons: identity hashing is exact, and Enum's own __hash__ (hash of the name,
    # in Python) is the dearest part of a dict lookup by mode, done per joint every cycle.
    __hash__ = object.__hash__

    @classmethod
    def of(cls, mode: Mode) -> "HostMode":
        return cls[mode.name]

    @property
    def module_mode(self) -> Mode | None:
        return Mode[self.name] if self.name in Mode.__members__ else None


_M = HostMode
_OF_MODE = {m: HostMode[m.name] for m in Mode}
_OF_MODE.update({int(m): HostMode[m.name] for m in Mode})
TRANSITIONS: dict[HostMode, frozenset[HostMode]] = {
    _M.DISABLED: frozenset({_M.BRAKED, _M.POST_ACTIVE}),
    _M.BRAKED: frozenset({_M.DISABLED, _M.POST_ACTIVE}),
    _M.POST_ACTIVE: frozenset({_M.DISABLED, _M.BRAKED, _M.ACTIVE, _M.PASSIVE}),
    _M.ACTIVE: frozenset({_M.BRAKED, _M.POST_ACTIVE, _M.PASSIVE}),
    _M.PASSIVE: frozenset({_M.BRAKED, _M.POST_ACTIVE, _M.ACTIVE}),
    _M.FAULT: frozenset(),
    _M.ESTOPPED: frozenset(),
}


class ModeTransitionError(ValueError):
    """An illegal or failed mode switch; `reason` says why, `joint` which (0-based)."""

    def __init__(self, joint: int | None, reason: str):
        super().__init__(reason)
        self.joint = joint
        self.reason = reason


def transition_refusal(joint: int, current: HostMode, to: HostMode) -> str | None:
    """None if current -> to is legal (or a no-op), else the reason."""
    if to == current:
        return None
    if to not in TRANSITIONS[current]:
        allowed = ", ".join(sorted(m.name for m in TRANSITIONS[current])) or "nothing"
        extra = " (clear it on the bus first)" if current in (_M.FAULT, _M.ESTOPPED) else ""
        return f"J{joint + 1}: {current.name} -> {to.name} is not allowed{extra}; from {current.name}: {allowed}"
    return None


def switch_target(joint: int, mode: HostMode | Mode | str) -> HostMode:
    """A switch's target as the host's mode: a HostMode, or a module Mode (the wire's type, which some
    callers hold) or its name.  FAULT and ESTOPPED are states a module falls into, never targets."""
    try:
        if isinstance(mode, HostMode):
            to = mode
        elif isinstance(mode, str):
            to = HostMode[mode]
        else:
            to = HostMode.of(Mode(mode))
    except (KeyError, ValueError):
        raise ModeTransitionError(joint, f"J{joint + 1}: {mode!r} is not a module mode") from None
    if to.module_mode is None:
        raise ModeTransitionError(joint, f"J{joint + 1}: {to.name} is not a module mode")
    return to


def observed_mode(status: JointStatus | None) -> HostMode:
    """The host's view from a heartbeat."""
    if status is None:
        return HostMode.DISABLED
    if status.state == ModuleState.ESTOP:
        return HostMode.ESTOPPED
    if status.state == ModuleState.FAULT:
        return HostMode.FAULT
    if status.state == ModuleState.BOOT:
        return HostMode.DISABLED
    return _OF_MODE[status.mode]


_ids = itertools.count(1)


@dataclass(frozen=True, slots=True)
class PreparedSwitch:
    """A validated switch, ready to be performed by the loop."""

    targets: Mapping[int, HostMode]
    goals: Mapping[int, float] = field(default_factory=dict)   # for joints entering ACTIVE
    duration: float | None = None
    id: int = field(default_factory=lambda: next(_ids))


@dataclass(slots=True)
class Pending:
    joint: int
    target: HostMode
    issued_cycle: int
    deadline_cycle: int
    switch_id: int


@dataclass(frozen=True, slots=True)
class ModeEvent:
    cycle: int
    joint: int
    kind: str          # "entered" | "timeout" | "refused" | "unrequested" | "fault" | "issued"
    mode: HostMode
    message: str
    switch_id: int | None = None


class JointModeManager:
    """Host-side mode bookkeeping for n joints (used by the loop thread only)."""

    def __init__(self, n: int, ack_timeout_cycles: int):
        self.n = n
        self.ack_timeout_cycles = int(ack_timeout_cycles)
        self.modes: list[HostMode] = [HostMode.DISABLED] * n
        self.pending: dict[int, Pending] = {}
        self.seen: list[bool] = [False] * n
        # (status, observed_mode(status)) per joint: a status object is the module's word as heard, never
        # changed once read (a new heartbeat or ack is a new object), and most cycles bring none.
        self._observed: list[tuple[JointStatus | None, HostMode]] = [(None, HostMode.DISABLED)] * n

    # ----------------------------------------------------------- prepare
    @staticmethod
    def prepare(targets: Mapping[int, HostMode | Mode | str], modes: Sequence[HostMode],
                pending: Mapping[int, HostMode] | None = None, goals: Mapping[int, float] | None = None,
                duration: float | None = None) -> PreparedSwitch:
        """Validate a switch against acknowledged `modes` (and pending requests); raise if illegal."""
        pending = pending or {}
        n = len(modes)
        norm: dict[int, HostMode] = {}
        for j, m in targets.items():
            if not 0 <= int(j) < n:
                raise ModeTransitionError(j, f"joint index {j} out of range 0..{n - 1}")
            m = switch_target(j, m)
            if j in pending and pending[j] != m:
                raise ModeTransitionError(j, f"J{j + 1}: a switch to {pending[j].name} is still pending")
            reason = transition_refusal(j, modes[j], m)
            if reason:
                raise ModeTransitionError(j, reason)
            norm[int(j)] = m
        for j in (goals or {}):
            if norm.get(j, modes[j]) is not HostMode.ACTIVE:
                raise ModeTransitionError(j, f"J{j + 1}: a goal needs the joint to be or become ACTIVE")
        return PreparedSwitch(norm, dict(goals or {}), duration)

    # ----------------------------------------------------------- perform
    def perform(self, switch: PreparedSwitch, cycle: int, force: bool = False) -> list[tuple[int, HostMode]]:
        """Re-validate and register `switch`; returns the (joint, mode) requests to issue."""
        pend = {j: p.target for j, p in self.pending.items()}
        if not force:
            JointModeManager.prepare(switch.targets, self.modes, pend, switch.goals, switch.duration)
        issue = []
        for j, m in switch.targets.items():
            if m == self.modes[j] and j not in self.pending:
                continue
            self.pending[j] = Pending(j, m, cycle, cycle + self.ack_timeout_cycles, switch.id)
            issue.append((j, m))
        return issue

    # ------------------------------------------------------------ update
    def update(self, statuses: Sequence[JointStatus | None], cycle: int) -> list[ModeEvent]:
        """Fold this cycle's heartbeats in: acknowledgements, timeouts, faults, unrequested changes."""
        events: list[ModeEvent] = []
        for j, st in enumerate(statuses):
            if st is None and not self.seen[j]:
                continue
            if st is not None:
                self.seen[j] = True
                last, now = self._observed[j]
                if st is not last:
                    now = observed_mode(st)
                    self._observed[j] = (st, now)
            else:
                now = self.modes[j]
            before = self.modes[j]
            p = self.pending.get(j)
            if now != before:
                self.modes[j] = now
                if p is not None and p.target == now:
                    del self.pending[j]
                    events.append(ModeEvent(cycle, j, "entered", now,
                                            f"J{j + 1}: {before.name} -> {now.name} acknowledged after "
                                            f"{cycle - p.issued_cycle} cycles", p.switch_id))
                elif now in (HostMode.FAULT, HostMode.ESTOPPED):
                    if p is not None:
                        del self.pending[j]
                        events.append(ModeEvent(cycle, j, "refused", now,
                                                f"J{j + 1}: switch to {p.target.name} abandoned: module "
                                                f"went {now.name} (faults {st.faults!r})", p.switch_id))
                    events.append(ModeEvent(cycle, j, "fault", now,
                                            f"J{j + 1}: module reports {now.name} (faults "
                                            f"{st.faults!r}) while {before.name}"))
                else:
                    events.append(ModeEvent(cycle, j, "entered", now,
                                            f"J{j + 1}: unrequested change {before.name} -> {now.name} "
                                            f"reported by the module"))
            elif p is not None and p.target == now:
                del self.pending[j]   # requested the mode it was already in
                events.append(ModeEvent(cycle, j, "entered", now, f"J{j + 1}: already {now.name}", p.switch_id))
            p = self.pending.get(j)
            if p is not None and cycle >= p.deadline_cycle:
                del self.pending[j]
                events.append(ModeEvent(cycle, j, "timeout", self.modes[j],
                                        f"J{j + 1}: switch to {p.target.name} not acknowledged within "
                                        f"{p.deadline_cycle - p.issued_cycle} cycles; module reports "
                                        f"{self.modes[j].name}", p.switch_id))
        return events
