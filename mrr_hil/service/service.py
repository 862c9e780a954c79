"""The long-running service: owns the System (bus, loop, emulated robot), the task manager and the
records; one motion task at a time; starts and stops cleanly.  The HTTP layer (api/) only calls this.

Threads: the control loop has its own thread; the service's methods run on the HTTP server's event
loop (uvicorn's), never block it for long (SQLite commits are milliseconds), and read the loop only
through its immutable snapshots.  The e-stop path touches nothing but the bus and the loop's queue.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import secrets
import stat
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

from firmware_interface.bus import BusConfig
from firmware_interface.bus_load import fd_padded_len, frame_time
from firmware_interface.types import Fault
from mrr_hil.control.joint_modes import HostMode, ModeTransitionError
from mrr_hil.service.records import RecordStore, TaskRecorder, _clean
from mrr_hil import __version__
from mrr_hil.service.settings import ServiceSettings
from mrr_hil.service.system import EstopStamp, NoSimulator, System
from mrr_hil.service.door_task import OpenDoorRecord, run_open_door
from mrr_hil.service import friction_task
from mrr_hil.service.friction_task import FrictionFile, IdentifyFrictionRecord, run_identify_friction
from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.tasks import Outcome, ProgressReport, TaskBusy, TaskError, TaskManager, TaskStatus
from mrr_hil.service.telemetry_frame import telemetry_frame

log = logging.getLogger("mrr_hil.service.service")



def frame_seconds(bus: BusConfig, lengths: int = 65) -> list[float]:
    """The bus time of one frame of each data length 0..lengths-1 (s; worst-case bit stuffing, as the
    bus-load model counts it): on CAN FD padded to the next FD length, its data phase at the data bit
    rate; a classic bus carries 8 bytes at most."""
    return [frame_time(fd_padded_len(n), bus.bitrate, True, bus.data_bitrate) if bus.fd else
            frame_time(min(n, 8), bus.bitrate) for n in range(lengths)]

class ServiceError(TaskError):
    """A refusal by the service (error, actionable detail): a request it cannot carry out as asked."""


class Conflict(ServiceError):
    """Not in the robot's or the service's present state (a real robot, the e-stop latched, ...)."""

    error = "conflict"


class NotFound(ServiceError):
    error = "not found"


class NotReady(ServiceError):
    """The service is starting, stopping or rebuilding the emulated robot."""

    error = "service not ready"


class TokenInfo:
    def __init__(self, value: str, source: str, generated: bool, path: Path | None = None):
        self.value, self.source, self.generated, self.path = value, source, generated, path


def resolve_token(settings: ServiceSettings) -> TokenInfo:
    """MRR_HIL_API_TOKEN, else api_token_file, else <data_dir>/api_token (generated, 0600, if missing)."""
    if settings.api_token is not None and settings.api_token.get_secret_value().strip():
        return TokenInfo(settings.api_token.get_secret_value().strip(), "MRR_HIL_API_TOKEN", False)
    if settings.api_token_file is not None:
        p = settings.api_token_file
        try:
            v = p.read_text().strip()
        except OSError as exc:
            raise RuntimeError(f"cannot read the API token file {p}: {exc}") from exc
        if not v:
            raise RuntimeError(f"the API token file {p} is empty")
        return TokenInfo(v, str(p), False, p)
    p = Path(settings.data_dir) / "api_token"
    if p.exists():
        mode = stat.S_IMODE(p.stat().st_mode)
        if mode & 0o077:
            log.warning("%s is readable by others (mode %o); chmod 600 it", p, mode)
        v = p.read_text().strip()
        if v:
            return TokenInfo(v, str(p), False, p)
    p.parent.mkdir(parents=True, exist_ok=True)
    v = secrets.token_urlsafe(32)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(v + "\n")
    os.chmod(p, 0o600)
    return TokenInfo(v, str(p), True, p)


ROBOT_AFTER_HOST_FILE = "robot-after-host.json"


def read_robot_report(path: Path) -> dict[str, Any] | None:
    """The emulated robot's report of its last host's death, or None if there is none (or it is unreadable:
    then a dict saying so, since an unreadable report is itself worth seeing)."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        return {"error": f"{path}: {exc}"}


class Service:
    def __init__(self, settings: ServiceSettings | None = None, system: System | None = None):
        self.settings = s = settings or ServiceSettings()
        self.data_dir = Path(s.data_dir)
        self.store = RecordStore(self.data_dir, kinds=(OpenDoorRecord, IdentifyFrictionRecord))
        # The identified friction in force, kept across restarts (mrr_hil/service/friction_task.py)
        self.friction_file = FrictionFile(self.data_dir)
        self.friction_note: str | None = None      # why a stored identification is not in force, if it is not
        self._friction_saved: Any = None           # the loop's friction account last written to the file
        self.token = resolve_token(s)
        self.tasks = TaskManager(self.store, self._make_recorder, timeout_s=s.task_timeout_s)
        self.system: System | None = system
        self.interrupted_at_start: list[str] = []
        # What the emulated robot did after the previous service on this data directory died (sim.robot_process)
        self.robot_after_last_host: dict[str, Any] | None = None
        self.started_at: float | None = None
        self._sampler: asyncio.Task | None = None
        self._joints_cache: tuple[Any, bytes] | None = None
        self._http_sched: tuple[int, int] | None = None    # (policy, priority) before start raised it
        self.http_realtime = False                          # the HTTP thread runs SCHED_FIFO
        self._manual_ops = 0
        self._rates: dict[str, float] = {"frames_in_per_s": 0.0, "frames_out_per_s": 0.0, "load": 0.0}
        self.estop_count = 0
        self.estop_latency = Histogram(ESTOP_LATENCY_BUCKETS_S)
        # Its own registry, not prometheus_client's global one: a process may hold several services (the tests do).
        self.metrics_registry = CollectorRegistry()
        self.metrics_registry.register(ServiceCollector(self))
        self.last_task: dict[str, Any] | None = None    # the last motion task's loop timing (and sim truth)
        self.live = None                                # the live Foxglove server (--foxglove-port), if on
        self._idle_paced = False                        # a lockstep loop, at real time between tasks
        self._flat_out_tasks = 0

    # Life cycle ---------------------------------------------------------------------
    def build(self) -> "Service":
        """Open the bus and build the robot (raises with a plain message if the bus cannot be opened)."""
        if self.system is None:
            self.system = System(self.settings.system_settings())
        if self.system.robot_process is not None:
            self.system.robot_process.report_path = self.data_dir / ROBOT_AFTER_HOST_FILE
        return self

    def _started(self) -> None:
        """What a freshly started System needs from the service: a lockstep loop at real time while no
        task runs (Service._flat_out)."""
        self._idle_paced = self.system.loop.pace_idle(True)

    async def start(self) -> "Service":
        self.interrupted_at_start = self.tasks.recover()
        self.robot_after_last_host = read_robot_report(self.data_dir / ROBOT_AFTER_HOST_FILE)
        # The task's modules (scipy.optimize among them) before the loop runs: importing an extension
        # module holds the GIL for its whole load, and the first opening's import of them kept the
        # loop's thread from its cycles for 130 ms (every module's watchdog tripped).
        import mrr_hil.door.sequence  # noqa: F401
        self.build()
        self.system.start()
        self._started()
        await self._restore_friction()
        self._http_sched = _raise_http_thread(self.settings.http_realtime_priority, self.system)
        self.http_realtime = self._http_sched is not None
        _say_cpu_latency(self.system)
        self.started_at = time.time()
        self._sampler = asyncio.get_running_loop().create_task(self._sample_rates(), name="bus-rates")
        if self.settings.foxglove_port is not None:
            from mrr_hil.recording.live_foxglove import LiveFoxglove
            self.live = LiveFoxglove(self, self.settings.foxglove_host, self.settings.foxglove_port).start()
            log.info("Foxglove live server on ws://%s:%d", self.settings.foxglove_host, self.live.port)
        return self

    async def stop(self) -> None:
        await self.tasks.shutdown(timeout=10.0)
        if self.live is not None:
            await asyncio.to_thread(self.live.stop)
            self.live = None
        self.started_at = None
        if self._sampler is not None:
            self._sampler.cancel()
            self._sampler = None
        if self.system is not None:
            await asyncio.to_thread(self.system.stop)
        if self.settings.record_mcap:
            from mrr_hil.recording.mcap_recording import wait_for_builds
            unfinished = await asyncio.to_thread(wait_for_builds, 30.0)
            if unfinished:
                log.warning("MCAP recordings not finished at shutdown: %s", ", ".join(map(str, unfinished)))
        if self._http_sched is not None:
            _restore_thread_sched(self._http_sched)
            self._http_sched = None
            self.http_realtime = False
        self.store.close()

    async def reset_sim(self) -> dict[str, Any]:
        """The emulated robot's world back to its scenario's start: a fresh System (bus, loop, robot) in
        place of the old one.  Refused with a real robot, while a task runs, and while the e-stop is latched."""
        sys_ = self._sys()
        if sys_.settings.sim.value == "none":
            raise Conflict("there is no emulated robot to reset (sim none)", error="no simulator")
        if self.tasks.active is not None:
            await self.tasks.wait_idle(5.0)     # a task that just ended may still be making the robot safe
        if self.tasks.active is not None:
            raise TaskBusy(f"task {self.tasks.active.id} is running; cancel it or wait for it first")
        if sys_.estop_latched:
            raise Conflict(f"the e-stop is latched ({sys_.estop_reason}); POST /estop/reset first",
                           error="e-stop latched")
        self.started_at = None                      # NotReady to everyone while the systems swap
        if self._sampler is not None:
            self._sampler.cancel()
            self._sampler = None
        try:
            await asyncio.to_thread(sys_.stop)
            self.system = System(self.settings.system_settings())
            self.build()        # as at start: the real-time robot's after-host report path too
            await asyncio.to_thread(self.system.start)
            self._started()
            await self._restore_friction()
        finally:
            self.started_at = time.time()
            self._sampler = asyncio.get_running_loop().create_task(self._sample_rates(), name="bus-rates")
        return {"reset": True, "sim": self.system.settings.sim.value,
                "bus": f"{self.system.settings.bus.interface}:{self.system.settings.bus.channel}"}

    # Faults in the emulated robot (sim/faults.py, docs/faults.md) ------------------------------
    async def add_fault(self, body: Any) -> dict[str, Any]:
        """Schedule a fault: 409 with a real robot, 400 with what is wrong in the spec."""
        sys_ = self._sys()
        try:
            return await asyncio.to_thread(sys_.add_fault, body)
        except NoSimulator as exc:
            raise Conflict(str(exc), error="no simulator") from None
        except ValueError as exc:       # sim.faults.FaultError: names the field and the problem
            raise ServiceError(str(exc), error="invalid fault") from None

    async def faults(self) -> dict[str, Any]:
        sys_ = self._sys()
        try:
            faults = await asyncio.to_thread(sys_.list_faults)
        except NoSimulator as exc:
            raise Conflict(str(exc), error="no simulator") from None
        return {"faults": faults,
                "active": [f["id"] for f in faults if f["state"] == "active"],
                "scheduled": [f["id"] for f in faults if f["state"] == "scheduled"]}

    async def remove_fault(self, fault_id: str) -> dict[str, Any]:
        sys_ = self._sys()
        try:
            removed = await asyncio.to_thread(sys_.remove_fault, fault_id)
        except NoSimulator as exc:
            raise Conflict(str(exc), error="no simulator") from None
        if not removed:
            raise NotFound(f"no fault {fault_id!r}; GET /sim/faults lists them", error="no such fault")
        return {"id": fault_id, "removed": True, "detail": "ends at the robot's next control cycle"}

    def _sys(self) -> System:
        if self.system is None or self.started_at is None:
            raise NotReady("the service is starting or stopping; retry in a moment")
        return self.system

    # Tasks ------------------------------------------------------------------------
    def submit_open_door(self, request: dict[str, Any], idempotency_key: str | None) -> tuple[dict[str, Any], bool]:
        """Start an opening; returns (the task's view, created)."""
        return self._submit_motion(OpenDoorRecord, request, self._open_door, idempotency_key)

    def submit_identify_friction(self, request: dict[str, Any],
                                 idempotency_key: str | None) -> tuple[dict[str, Any], bool]:
        """Start a friction identification; returns (the task's view, created)."""
        return self._submit_motion(IdentifyFrictionRecord, request, self._identify_friction, idempotency_key)

    def _submit_motion(self, record, request: dict[str, Any], runner, idempotency_key: str | None):
        sys_ = self._sys()
        # An idempotent retry is answered even while the robot is stopped or busy.
        if idempotency_key is not None and self.store.by_idempotency_key(idempotency_key) is not None:
            task, created = self.tasks.submit(record, request, runner, idempotency_key)
            return self.tasks.view(task), created
        if sys_.estop_latched:
            raise Conflict(f"the e-stop is latched ({sys_.estop_reason}); make the robot safe, then "
                           "POST /estop/reset", error="e-stop latched")
        snap = sys_.loop.snapshot()
        if snap.safe_stopped:
            raise Conflict(f"the control loop is safe-stopped: {snap.safe_stop_reason}; POST /estop/reset "
                           "clears it once the cause is gone", error="safe-stopped")
        if self._manual_ops:
            raise TaskBusy("a joint mode change is in progress; retry when it is done")
        task, created = self.tasks.submit(record, request, self._flat_out(runner), idempotency_key)
        return self.tasks.view(task), created

    def _flat_out(self, runner):
        """A lockstep loop runs flat out while a motion task waits on it, at real time otherwise
        (ControlLoop.pace_idle): between tasks the simulated robot only holds still, and a free-running
        loop took half the GIL from the ended task's MCAP build (8.7 s for a short opening, 2.0 s paced)."""
        async def run(task, report):
            loop = self._sys().loop
            self._flat_out_tasks += 1
            loop.pace_idle(False)
            try:
                return await runner(task, report)
            finally:
                self._flat_out_tasks -= 1
                if self._flat_out_tasks == 0 and self._idle_paced:
                    loop.pace_idle(True)
        return run

    async def _open_door(self, task: OpenDoorRecord, report: Callable[[ProgressReport], None]) -> Outcome:
        sys_ = self._sys()
        st = sys_.loop.stats
        c0, o0, m0, w0 = st.cycles, st.overruns, st.missed, time.monotonic()
        try:
            return await run_open_door(sys_, task, report)
        finally:
            # The loop's timing over this task's cycles alone, and the simulator's truth (GET /health).
            self.last_task = {"id": task.id, "loop": _loop_window(st, c0, o0, m0, time.monotonic() - w0),
                              "robot": await asyncio.to_thread(sys_.robot_status)}
            self._keep_friction(task.id)        # an opening may have identified the friction first

    async def _identify_friction(self, task: IdentifyFrictionRecord,
                                 report: Callable[[ProgressReport], None]) -> Outcome:
        sys_ = self._sys()
        try:
            return await run_identify_friction(sys_, task, report)
        finally:
            self._keep_friction(task.id)

    # Friction (mrr_hil/service/friction_task.py) ------------------------------------------------
    def _keep_friction(self, task_id: str) -> None:
        """Write the loop's identified friction to the data directory if it is new (after every task)."""
        sys_ = self.system
        if sys_ is None:
            return
        params, info = sys_.loop.friction_in_force()
        if info is self._friction_saved or info.get("source") != "identified":
            return
        stored = {**info, "task_id": info.get("task_id") or task_id,
                  "context": info.get("context") or friction_task.context(sys_)}
        try:
            self.friction_file.save(stored)
        except OSError as exc:      # in force all the same; said where the operator looks
            log.error("cannot store the identified friction: %s", exc)
            self.friction_note = f"identified and in force, but not stored (a restart loses it): {exc}"
            return
        self._friction_saved = info
        self.friction_note = None

    async def _restore_friction(self) -> None:
        """At start (and after a simulator reset): the stored identification back in force, if it is this robot's."""
        try:
            stored = self.friction_file.load()
        except ValueError as exc:
            self.friction_note = f"the stored friction could not be read: {exc}; the model's is in force"
            log.warning("%s", self.friction_note)
            return
        if stored is None:
            return
        params, why = friction_task.restore_check(stored, self.system)
        if params is None:
            self.friction_note = why
            log.warning("friction: %s", why)
            return
        info = friction_task.identified_info(params, stored)
        try:
            await asyncio.wait_for(asyncio.wrap_future(self.system.loop.set_friction(params, info)), 5.0)
        except (asyncio.TimeoutError, ValueError) as exc:
            self.friction_note = f"the stored friction could not be put in force: {exc!r}"
            log.warning("%s", self.friction_note)
            return
        self._friction_saved = self.system.loop.friction_in_force()[1]
        self.friction_note = None
        log.info("friction identified at %s (task %s) restored", stored.get("identified_at"), stored.get("task_id"))

    def friction(self) -> dict[str, Any]:
        """GET /robot/friction."""
        sys_ = self._sys()
        return _clean(friction_task.view(sys_, self.friction_note, self.friction_file.path))

    async def reset_friction(self) -> dict[str, Any]:
        """DELETE /robot/friction: the model's friction back in force, the stored identification deleted."""
        sys_ = self._sys()
        a = self.tasks.active
        if a is not None:
            raise TaskBusy(f"task {a.id} is {a.status.value}: the friction in force is its until it ends",
                           task_id=a.id)
        try:
            await asyncio.wait_for(asyncio.wrap_future(
                sys_.loop.set_friction(friction_task.model_params(sys_), {"source": "model"})), 5.0)
        except ValueError as exc:
            raise Conflict(str(exc), error="friction change refused")
        except asyncio.TimeoutError:
            raise Conflict("the control loop did not take the model's friction within 5 s", error="friction change "
                           "timed out")
        self.friction_file.delete()
        self._friction_saved = None
        self.friction_note = None
        return self.friction()

    def _make_recorder(self, task: TaskRecord) -> TaskRecorder:
        sys_ = self._sys()
        d = self.store.task_dir(task.id)
        sinks = []
        if self.settings.record_mcap:
            from mrr_hil.recording.mcap_recording import MCAP_NAME, McapSink, frame_decoding
            try:
                sinks.append(McapSink(d / MCAP_NAME, *frame_decoding(sys_.owner), yield_gil=not sys_.lockstep))
            except Exception as exc:     # the CAN log and the telemetry are still worth having
                log.warning("task %s: no MCAP recording: %s", task.id, exc)
                task.errors.append({"phase": None, "error": "recording failed", "detail": f"MCAP: {exc}",
                                    "at": time.time()})
        rp = sys_.robot_process if sinks else None

        def sample() -> dict[str, Any]:
            s = self.telemetry_frame(task)
            if rp is not None:
                # The simulator in its own process: its ground truth asked with each sample (on the recorder's
                # thread; the robot answers after its next SYNC).
                try:
                    rec.ground_truth(time.time(), {**rp.grasp_wrench(), "phase": sys_.phase})
                except Exception as exc:       # a simulator's probe: reported, never worth the telemetry
                    rec.error = f"ground truth: {exc}"
            return s

        try:
            rec = TaskRecorder(d, sample, fmt=self.settings.can_log_format,
                               telemetry_hz=self.settings.telemetry_record_hz, sinks=sinks,
                               yield_gil=not sys_.lockstep)
        except BaseException:
            for sink in sinks:               # finished (empty), not left waiting for a task that never ran
                sink.close()
            raise
        if sinks and sys_.emulator is not None:
            # The simulator is in this process: its ground truth, at the telemetry's rate.
            from mrr_hil.recording.mcap_recording import GraspWrenchProbe
            every = round(sys_.settings.rate_hz / self.settings.telemetry_record_hz)
            rec.on_stop.append(GraspWrenchProbe(sys_, rec, every).attach().detach)
        return rec.start(sys_.owner)

    # E-stop -------------------------------------------------------------------------
    def estop_now(self, reason_follows: bool = False) -> EstopStamp:
        """Step one of an e-stop: the ESTOP frame onto the bus and the host's latch (see estop).
        reason_follows: estop(reason, stamp) comes once the reason has arrived; should the running
        task fail on its own meanwhile (its modules are stopped), its record waits for that reason."""
        sys_ = self.system
        if sys_ is None:
            raise NotReady("the service has no robot yet")
        stamp = sys_.estop_now()
        if reason_follows:
            self.tasks.abort_pending()
        return stamp

    def estop(self, reason: str = "operator", stamp: EstopStamp | None = None,
              arrival: float | None = None, arrival_source: str | None = None) -> dict[str, Any]:
        """Latch the e-stop on the bus (every module) and in the host; fail the running task.
        `stamp`: what estop_now() returned if the frame is already out; `arrival`: time.monotonic()
        when the request reached the process, for the latency the answer reports."""
        sys_ = self.system
        if sys_ is None:
            raise NotReady("the service has no robot yet")
        stamp = sys_.estop(reason, stamp)
        self.estop_count += 1
        aborted = self.tasks.abort_active(f"e-stop: {reason}")
        out: dict[str, Any] = {"estop": True, "reason": reason, "aborted_task": aborted,
                               "frame_sent": stamp.sent_monotonic is not None, "sent_at": stamp.sent_wall,
                               "sent_monotonic": stamp.sent_monotonic, "arrival": arrival_source,
                               "bus_latency_ms": None}
        if arrival is not None and stamp.sent_monotonic is not None:
            lat = stamp.sent_monotonic - arrival
            self.estop_latency.observe(lat)
            out["bus_latency_ms"] = lat * 1e3
        return out

    async def estop_reset(self) -> dict[str, Any]:
        sys_ = self._sys()
        if self.tasks.active is not None:
            # the aborted task is still bringing the robot to rest; give it a moment
            await self.tasks.wait_idle(5.0)
            if self.tasks.active is not None:
                raise Conflict(f"task {self.tasks.active.id} is still stopping; retry in a moment")
        try:
            await asyncio.wait_for(asyncio.wrap_future(sys_.estop_reset()), 2.0)
        except RuntimeError as exc:
            raise Conflict(str(exc), error="control loop not running")
        except asyncio.TimeoutError:
            raise Conflict("the control loop did not send the e-stop reset within 2 s; check GET /health")
        fut = sys_.loop.clear_safe_stop()
        try:
            await asyncio.wait_for(asyncio.wrap_future(fut), 2.0)
        except asyncio.TimeoutError:
            raise Conflict("the control loop did not clear its safe stop within 2 s; check GET /health")
        except Exception as exc:
            raise Conflict(f"the safe stop cannot be cleared: {exc}", error="safe stop not cleared")
        return {"estop": False, "safe_stopped": sys_.loop.snapshot().safe_stopped}

    # Joints -------------------------------------------------------------------------
    def joint_ids(self) -> list[int]:
        return list(range(1, self._sys().robot.n + 1))

    def joints(self) -> list[dict[str, Any]]:
        sys_ = self._sys()
        snap = sys_.loop.snapshot()
        now = sys_.owner.clock()
        return [self._joint(j, snap, now) for j in sys_.owner.joints]

    def joints_json(self) -> bytes:
        """joints() as JSON, built once per loop snapshot (GET /joints is the hot read: every request
        within one control cycle gets the same bytes; ages are as of the cycle's first read)."""
        snap = self._sys().loop.snapshot()
        c = self._joints_cache
        if c is not None and c[0] is snap:
            return c[1]
        data = json.dumps(self.joints(), separators=(",", ":"), allow_nan=False).encode()
        self._joints_cache = (snap, data)
        return data

    def joint(self, joint_id: int) -> dict[str, Any]:
        sys_ = self._sys()
        return self._joint(sys_.owner.joints[joint_id - 1], sys_.loop.snapshot(), sys_.owner.clock())

    @staticmethod
    def _joint(jm, snap, now: float) -> dict[str, Any]:
        """One joint, cheaply (GET /joints is the hot read): the loop's snapshot + the module's last frames."""
        i = jm.index
        fb, st = jm.feedback, jm.status
        lv = jm.liveness(now)
        fin = _finite
        return {
            "id": i + 1, "name": jm.name, "node": jm.node, "protocol": jm.protocol,
            "mode": snap.modes[i].value,
            "module_state": None if st is None else st.state.name,
            "module_mode": None if st is None else st.mode.name,
            "position_rad": fin(snap.q[i]), "velocity_rad_s": fin(snap.qd[i]), "torque_nm": fin(snap.tau_measured[i]),
            "torque_command_nm": fin(snap.tau_command[i]), "position_reference_rad": fin(snap.q_reference[i]),
            "limit_switches": {"lower": None if fb is None else fb.limit_lower,
                               "upper": None if fb is None else fb.limit_upper,
                               "home": None if fb is None else fb.home_switch},
            "brake_engaged": None if st is None else st.brake_engaged, "homed": None if st is None else st.homed,
            "faults": [] if st is None or not st.faults else [f.name for f in _FAULTS if f in st.faults],
            "liveness": {"alive": lv.alive, "heartbeat_age_s": fin(lv.heartbeat_age),
                         "feedback_age_s": fin(lv.feedback_age), "feedback_age_cycles": snap.feedback_age[i],
                         "version_mismatch": jm.version_mismatch},
            "pending": next(({"target": t, "cycles_left": c} for j, t, c in snap.pending if j == i), None),
            # The protocol's own words where it is not the project's (an ODrive's axis error and disarm
            # reason, an MIT module's motor/rest mode): firmware_interface.joint_driver.
            "module": jm.module_snapshot() if hasattr(jm, "module_snapshot") else {},
        }

    async def set_joint_mode(self, joint_id: int, mode: HostMode, timeout_s: float = 2.0) -> dict[str, Any]:
        sys_ = self._sys()
        a = self.tasks.active
        if a is not None:
            raise TaskBusy(f"task {a.id} is {a.status.value}: joint modes belong to it until it ends; cancel it "
                           f"with POST /tasks/{a.id}/cancel first", task_id=a.id)
        if sys_.estop_latched:
            raise Conflict(f"the e-stop is latched ({sys_.estop_reason}); POST /estop/reset first",
                           error="e-stop latched")
        self._manual_ops += 1
        try:
            try:
                fut = sys_.loop.switch_modes({joint_id - 1: mode})
                await asyncio.wait_for(asyncio.wrap_future(fut), timeout_s)
            except ModeTransitionError as exc:
                raise Conflict(exc.reason, error="mode change refused")
            except asyncio.TimeoutError:
                raise Conflict(f"J{joint_id} did not acknowledge {mode.name} within {timeout_s:g} s; check its "
                               "liveness in GET /joints/{id}", error="mode change timed out")
        finally:
            self._manual_ops -= 1
        return self.joint(joint_id)

    # Bus, health, metrics ---------------------------------------------------------------
    async def _sample_rates(self, period: float = 1.0) -> None:
        sys_ = self._sys()
        owner = sys_.owner
        c = owner.counters
        seconds = frame_seconds(sys_.settings.bus, len(owner.frames_by_length))
        last = (time.monotonic(), c.frames_in, c.frames_out, list(owner.frames_by_length))
        while True:
            await asyncio.sleep(period)
            now = (time.monotonic(), c.frames_in, c.frames_out, list(owner.frames_by_length))
            dt = now[0] - last[0]
            fin, fout = (now[1] - last[1]) / dt, (now[2] - last[2]) / dt
            busy = sum((b - a) * t for a, b, t in zip(last[3], now[3], seconds) if b != a)
            self._rates = {"frames_in_per_s": fin, "frames_out_per_s": fout, "load": busy / dt}
            last = now

    def bus(self) -> dict[str, Any]:
        sys_ = self._sys()
        snap = sys_.owner.snapshot()
        bl = sys_.bus_load
        cfg = sys_.settings.bus
        return _clean({
            "interface": cfg.interface, "channel": cfg.channel, "fd": cfg.fd, "bitrate": cfg.bitrate,
            "load": {"measured": self._rates["load"], "frames_in_per_s": self._rates["frames_in_per_s"],
                     "frames_out_per_s": self._rates["frames_out_per_s"],
                     "worst_case_cycle": bl.load, "max_accepted": bl.max_load, "max_rate_hz": bl.max_rate_hz,
                     "note": "measured: the frames this host sent and received over the last second, each at its own "
                             "length with worst-case bit stuffing, as the bus-load model counts them"},
            "counters": snap["counters"], "last_error": snap["last_error"],
            "nodes": [{k: n[k] for k in ("node", "name", "alive", "heartbeat_age_s", "feedback_age_s",
                                         "version_mismatch", "counters")} for n in [*snap["joints"], snap["base"]]],
        })

    def health(self) -> dict[str, Any]:
        sys_ = self.system
        if sys_ is None or self.started_at is None:
            return {"status": "starting", "ok": False}
        snap = sys_.loop.snapshot()
        bus = sys_.owner.snapshot()
        nodes = [*bus["joints"], bus["base"]]
        dead = [n["name"] for n in nodes if not n["alive"]]
        th = getattr(sys_.loop, "_thread", None)
        alive = th is not None and th.alive
        if not alive:
            status = "loop stopped"
        elif sys_.estop_latched:
            status = "e-stopped"
        elif snap.safe_stopped:
            status = "safe-stopped"
        elif dead:
            status = "degraded"
        else:
            status = "ok"
        a = self.tasks.active
        return _clean({
            "status": status, "ok": status == "ok", "version": __version__,
            "uptime_s": time.time() - self.started_at, "sim": sys_.settings.sim.value,
            "bus": f"{sys_.settings.bus.interface}:{sys_.settings.bus.channel}",
            "loop": {"running": alive, "cycle": snap.cycle, "rate_hz": sys_.settings.rate_hz,
                     "safe_stopped": snap.safe_stopped, "safe_stop_reason": snap.safe_stop_reason,
                     "safe_stop_at_monotonic": snap.safe_stop_at, "errors": snap.errors,
                     "sched_fifo": None if th is None else th.realtime_set,
                     "cpu_latency": None if th is None or th.cpu_latency is None else th.cpu_latency.status()},
            "estop": {"latched": sys_.estop_latched, "reason": sys_.estop_reason},
            "nodes_dead": dead, "active_task": None if a is None else {"id": a.id, "url": f"/tasks/{a.id}",
                                                                        "status": a.status.value, "phase": a.phase},
            "interrupted_at_start": self.interrupted_at_start,
            "robot_after_last_host": self.robot_after_last_host,
            "robot_process": None if sys_.robot_process is None else sys_.robot_status(),
            "last_task": self.last_task,
        })

    def metrics(self) -> bytes:
        """The Prometheus text exposition of the figures below (503 while the service starts)."""
        self._sys()
        return generate_latest(self.metrics_registry)

    # Telemetry ------------------------------------------------------------------------
    def telemetry_frame(self, task: TaskRecord | None = None) -> dict[str, Any]:
        return telemetry_frame(self._sys(), task if task is not None else self.tasks.active)


_FAULTS = [f for f in Fault if f]


def _say_cpu_latency(system: System) -> None:
    """Log whether the loop holds its CPU wake-up latency request (docs/sim.md); /health says it too."""
    req = getattr(getattr(system.loop, "_thread", None), "cpu_latency", None)
    if req is None:
        return
    if req.held:
        log.info("CPU wake-up latency held at <= %d us while the loop runs", req.max_us)
    else:
        log.warning("CPU wake-up latency request not held (%s): a real-time loop on a VM may then wake "
                    "milliseconds late; --cpu-latency-us none silences this", req.error)


def _raise_http_thread(priority: int | None, system: System) -> tuple[int, int] | None:
    """SCHED_FIFO `priority` for the calling thread (the HTTP server's event loop), where permitted and
    only while the loop itself runs real time at SCHED_FIFO, kept below the loop's and the embedded
    robot's priorities; returns what to restore, or None.

    Called after the loop's and the robot's threads exist (they set their own priorities); threads
    this one starts later inherit it (the task recorder's, asyncio.to_thread's workers, all light; the
    MCAP builder, seconds of CPU, leaves it: pacing.set_thread_background)."""
    th = getattr(system.loop, "_thread", None)
    loop_prio = system.settings.realtime_priority
    if priority is None or loop_prio is None or system.lockstep or th is None or not th.realtime_set:
        return None
    priority = min(priority, loop_prio - 11)      # below the robot's thread (loop_prio - 10)
    if priority < 1:
        return None
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, PermissionError, OSError):
        return None
    return old


def _restore_thread_sched(old: tuple[int, int]) -> None:
    try:
        os.sched_setscheduler(0, old[0], os.sched_param(old[1]))
    except (AttributeError, PermissionError, OSError):
        pass

ESTOP_LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)


class Histogram:
    """A Prometheus-style histogram (upper bounds, count, sum); observe() from one thread."""

    def __init__(self, bounds: tuple[float, ...]):
        self.bounds = tuple(sorted(bounds))
        self.counts = [0] * len(self.bounds)
        self.count = 0
        self.sum = 0.0

    def observe(self, v: float) -> None:
        self.count += 1
        self.sum += v
        for i, b in enumerate(self.bounds):
            if v <= b:
                self.counts[i] += 1
                break

    def cumulative(self) -> list[tuple[float, int]]:
        out, n = [], 0
        for b, c in zip(self.bounds, self.counts):
            n += c
            out.append((b, n))
        return out


class ServiceCollector(Collector):
    """The service's Prometheus metrics, read from the loop's and the bus' snapshots at each scrape
    (nothing is kept twice: the loop and the bus owner count, this only reports)."""

    def __init__(self, service: "Service"):
        self.service = service

    def collect(self) -> Iterator[Metric]:
        svc = self.service
        sys_ = svc._sys()
        t = sys_.loop.timing()
        snap = sys_.loop.snapshot()
        bus = sys_.owner.snapshot()

        def family(cls, name: str, help_: str, samples: list[tuple[dict[str, str], float | None]]) -> Metric:
            m = cls(name, help_, labels=list(samples[0][0]) if samples else [])
            for labels, v in samples:
                m.add_metric(list(labels.values()), math.nan if v is None else float(v))
            return m

        def gauge(name: str, help_: str, *samples: tuple[dict[str, str], float | None]) -> Metric:
            return family(GaugeMetricFamily, name, help_, list(samples))

        def counter(name: str, help_: str, *samples: tuple[dict[str, str], float | None]) -> Metric:
            # (named with its _total: prometheus_client strips it and writes it back on every line)
            return family(CounterMetricFamily, name, help_, list(samples))

        q = [("0.5", "p50"), ("0.99", "p99"), ("1", "max")]
        yield gauge("mrr_hil_loop_lateness_seconds", "control-loop wake-up lateness over the recent window",
                    *[({"quantile": k}, t.lateness_us.get(p, math.nan) * 1e-6) for k, p in q])
        yield gauge("mrr_hil_loop_compute_seconds", "control-loop compute time per cycle over the recent window",
                    *[({"quantile": k}, t.compute_us.get(p, math.nan) * 1e-6) for k, p in q])
        yield gauge("mrr_hil_loop_max_lateness_seconds", "largest lateness since start", ({}, t.max_lateness_us * 1e-6))
        yield counter("mrr_hil_loop_cycles_total", "control cycles run", ({}, t.cycles))
        yield counter("mrr_hil_loop_overruns_total", "cycles whose work overran the period", ({}, t.overruns))
        yield counter("mrr_hil_loop_missed_deadlines_total", "cycles that started after their deadline",
                      ({}, t.missed_deadlines))
        yield counter("mrr_hil_loop_errors_total", "exceptions inside control cycles", ({}, snap.errors))
        yield gauge("mrr_hil_loop_rate_hz", "configured control rate", ({}, sys_.settings.rate_hz))
        yield gauge("mrr_hil_safe_stopped", "1 while the loop is safe-stopped", ({}, int(snap.safe_stopped)))
        yield gauge("mrr_hil_estop_latched", "1 while the e-stop is latched", ({}, int(sys_.estop_latched)))
        yield gauge("mrr_hil_bus_load_ratio", "bus load: measured (frame rate x 8-byte frame time) and the control "
                    "cycle's worst case", ({"kind": "measured"}, svc._rates["load"]),
                    ({"kind": "worst_case_cycle"}, sys_.bus_load.load))
        c = bus["counters"]
        yield counter("mrr_hil_bus_frames_total", "CAN frames seen by the host",
                      ({"direction": "in"}, c["frames_in"]), ({"direction": "out"}, c["frames_out"]))
        yield counter("mrr_hil_bus_errors_total", "CAN errors by kind",
                      *[({"kind": k}, c[k]) for k in ("tx_errors", "error_frames", "unknown_ids", "malformed")])
        nodes = [*bus["joints"], bus["base"]]
        yield gauge("mrr_hil_node_alive", "1 if the node's heartbeat is fresh",
                    *[({"node": n["name"]}, int(n["alive"])) for n in nodes])
        yield counter("mrr_hil_node_dropped_frames_total", "feedback sequence gaps per node",
                      *[({"node": n["name"]}, n["counters"]["dropped"]) for n in nodes])
        counts = svc.store.count_by_status()
        yield gauge("mrr_hil_tasks", "task records by status",
                    *[({"status": s.value}, counts.get(s.value, 0)) for s in TaskStatus])
        yield counter("mrr_hil_estops_total", "e-stops since start", ({}, svc.estop_count))
        h = svc.estop_latency
        yield HistogramMetricFamily(
            "mrr_hil_estop_bus_latency_seconds",
            "POST /estop: from the request's arrival in the process to the ESTOP frame handed to the bus",
            buckets=[*((floatToGoString(le), n) for le, n in h.cumulative()), ("+Inf", h.count)], sum_value=h.sum)


def _loop_window(stats, c0: int, o0: int, m0: int, wall_s: float) -> dict[str, Any]:
    """Lateness percentiles (us) over cycles c0.. of the loop's ring buffer, and the overruns since."""
    import numpy as np
    c1 = stats.cycles
    n = min(c1 - c0, stats.window)
    idx = np.arange(c1 - n, c1) % stats.window
    late = stats._late[idx] * 1e6 if n > 0 else np.zeros(0)
    comp = stats._comp[idx] * 1e6 if n > 0 else np.zeros(0)
    q = (lambda a, p: float(np.percentile(a, p))) if n else (lambda a, p: math.nan)
    return _clean({"cycles": c1 - c0, "rate_hz": (c1 - c0) / wall_s if wall_s > 0 else None,
                   "lateness_us": {"p50": q(late, 50), "p99": q(late, 99), "max": float(late.max()) if n else None},
                   "compute_us": {"p50": q(comp, 50), "p99": q(comp, 99), "max": float(comp.max()) if n else None},
                   "overruns": stats.overruns - o0, "missed_deadlines": stats.missed - m0})


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None
