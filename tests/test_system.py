"""How System assembles the host, the bus and (optionally) the emulated robot."""
from firmware_interface.bus import BusConfig
from mrr_hil.system import SimMode, System, SystemSettings


def _stale_limits(channel: str, sim: SimMode) -> tuple[int, int]:
    system = System(SystemSettings(sim=sim, bus=BusConfig(channel=channel), rate_hz=500.0, watchdog_s=0.05))
    try:
        lc = system.loop.cfg.loop
        return lc.stale_feedback_cycles, lc.stale_base_cycles
    finally:
        system.stop()


def test_an_embedded_realtime_robot_may_pause_up_to_its_watchdog(virtual_channel):
    # Sharing the interpreter, the emulated modules' thread can stall for a few cycles:
    # the host waits up to their 50 ms watchdog (25 cycles at 500 Hz) before calling them stale.
    assert _stale_limits(virtual_channel, SimMode.REALTIME) == (25, 25)


def test_a_real_robot_keeps_the_tight_staleness_limit(virtual_channel):
    assert _stale_limits(virtual_channel, SimMode.NONE) == (5, 25)


def test_realtime_priority_only_where_the_loop_keeps_the_wall_clock(virtual_channel):
    def prio(sim: SimMode):
        system = System(SystemSettings(sim=sim, bus=BusConfig(channel=virtual_channel), realtime_priority=50))
        try:
            return system.loop.cfg.loop.realtime_priority
        finally:
            system.stop()

    assert prio(SimMode.REALTIME) == 50
    assert prio(SimMode.NONE) == 50
    assert prio(SimMode.LOCKSTEP) is None       # free-running: it would take a core at SCHED_FIFO
