"""How System assembles the host, the bus and (optionally) the emulated robot."""
import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.service.system import SimMode, System, SystemSettings


def _stale_limits(channel: str, sim: SimMode) -> tuple[int, int]:
    system = System(SystemSettings(sim=sim, bus=BusConfig(channel=channel), rate_hz=500.0, watchdog_s=0.05))
    try:
        lc = system.loop.cfg.loop
        return lc.stale_feedback_cycles, lc.stale_base_cycles
    finally:
        system.stop()


def test_a_realtime_robot_in_its_own_process_has_the_real_robots_staleness_limits(virtual_channel):
    # The emulated robot no longer shares the host's interpreter: no widened limits for it.
    assert _stale_limits(virtual_channel, SimMode.REALTIME) == (5, 25)


def test_the_realtime_robot_gets_a_bus_that_crosses_processes(virtual_channel):
    system = System(SystemSettings(sim=SimMode.REALTIME, bus=BusConfig(channel=virtual_channel),
                                   robot_transport="unix"))
    try:
        assert system.settings.bus.interface == "unixdgram"
        assert system.settings.bus.channel.startswith(virtual_channel)
        assert system.robot_process is not None and not system.robot_process.alive   # spawned by start()
        assert system.emulator is None
    finally:
        system.stop()


def test_the_lockstep_robot_stays_in_process(virtual_channel):
    system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=virtual_channel)))
    try:
        assert system.settings.bus.interface == "virtual" and system.robot_process is None
        assert system.emulator is not None
    finally:
        system.stop()


def test_a_real_robot_keeps_the_tight_staleness_limit(virtual_channel):
    assert _stale_limits(virtual_channel, SimMode.NONE) == (5, 25)


# SCHED_FIFO: free-running, the loop would take a core; the wake-up latency request: no deadline to wake for
@pytest.mark.parametrize("setting, value", [("realtime_priority", 50), ("cpu_latency_us", 0)])
def test_the_real_time_settings_only_where_the_loop_keeps_the_wall_clock(virtual_channel, setting, value):
    def applied(sim: SimMode):
        system = System(SystemSettings(sim=sim, bus=BusConfig(channel=virtual_channel), **{setting: value}))
        try:
            return getattr(system.loop.cfg.loop, setting)
        finally:
            system.stop()

    assert applied(SimMode.REALTIME) == value
    assert applied(SimMode.NONE) == value
    assert applied(SimMode.LOCKSTEP) is None
