"""A lockstep System on a robot description file, cycled by hand (the driver tests' harness)."""
from __future__ import annotations

import asyncio
from importlib import resources
from pathlib import Path

from firmware_interface.bus import BusConfig
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.service.system import SimMode, System, SystemSettings


def shipped_robot(name: str) -> Path:
    """One of the packaged robot descriptions (mrr_hil/data/robot-*.toml)."""
    return Path(str(resources.files("mrr_hil.data").joinpath(name)))


class Harness:
    def __init__(self, robot_file: str, channel: str):
        self.system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=channel),
                                            robot=shipped_robot(robot_file)))
        self.system._start_robot()
        self.loop = self.system.loop
        self.emulator = self.system.emulator

    def cycles(self, n: int) -> None:
        asyncio.run(self.loop.run(cycles=n, safe_on_exit=False))

    def switch(self, targets: dict[int, HostMode], max_cycles: int = 20) -> int:
        """Switch and cycle until acknowledged; the cycles it took."""
        fut = self.loop.switch_modes(targets)
        for k in range(1, max_cycles + 1):
            self.cycles(1)
            if fut.done():
                fut.result()
                return k
        raise AssertionError(f"switch {targets} not acknowledged in {max_cycles} cycles: {self.loop.snapshot().modes}")

    def hold_all(self) -> int:
        return self.switch({j: HostMode.POST_ACTIVE for j in range(5)})

    def close(self) -> None:
        self.system.stop()
