"""What a real-time process of this project asks of the machine: its CPUs kept out of slow idle states
(CpuWakeupLatency) and its memory locked (lock_memory).

Shared by the host's control loop (mrr_hil.control.pacing.LoopThread) and the emulated robot
(sim.robot_process, `mrr-hil sim --clock realtime`): neither imports the other, and a robot run on
its own against someone else's host needs them as much as the service does."""
from __future__ import annotations

import ctypes
import os
import struct


class CpuWakeupLatency:
    """A PM QoS request on /dev/cpu_dma_latency: while it is held, no CPU of the machine idles in a state
    that takes longer than `max_us` to leave (0: the idle loop polls instead of halting).

    Why: in a virtual machine an idle vCPU halts, and its host may then run something else on it; a
    thread sleeping until its next deadline is woken only when the host gives the vCPU back.  Measured
    on this project's 2-vCPU VM (cpuidle driver haltpoll, no polling before the halt), a SCHED_FIFO thread
    sleeping 0.5 ms in select woke 61 us late at the median, 416 us at p99 and more than 1 ms late 56
    times in 10 s; with the request held, 26 us, 89 us and 5 times.  The emulated robot alone, idle, sat
    out 16 stalls of 4-7 ms in 15 s without it and 4 with it.  The cost: idle CPUs spin, so the machine
    draws full power (cyclictest and tuned's latency-performance profile do the same).  The kernel keeps
    the request only while the file stays open: `release()`, or the process' exit, ends it."""

    PATH = "/dev/cpu_dma_latency"

    def __init__(self, max_us: int = 0, path: str | None = None):
        if max_us < 0:
            raise ValueError(f"max_us must be >= 0, got {max_us}")
        self.max_us = int(max_us)
        self.path = path or self.PATH
        self._fd: int | None = None
        self.error: str | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> bool:
        """Hold the request; False (with `error` saying why) where the file is missing or not writable."""
        if self._fd is not None:
            return True
        try:
            fd = os.open(self.path, os.O_WRONLY)
        except OSError as exc:
            self.error = f"{self.path}: {exc.strerror or exc}"
            return False
        try:
            os.write(fd, struct.pack("=i", self.max_us))     # the binary form: a native 32-bit integer
        except OSError as exc:
            os.close(fd)
            self.error = f"{self.path}: {exc.strerror or exc}"
            return False
        self._fd, self.error = fd, None
        return True

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self) -> "CpuWakeupLatency":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def status(self) -> dict:
        """What /health shows: asked for, held, and why not."""
        return {"requested_us": self.max_us, "held": self.held, "error": self.error}


def lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE) where permitted: a real-time process must not wait for the
    kernel to page its code (libmujoco, numpy) back in after reclaim."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.mlockall(1 | 2) == 0
    except (OSError, AttributeError):
        return False
