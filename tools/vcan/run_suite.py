"""Run ``pytest -m vcan tests/vcan`` on a real SocketCAN stack.

Usage (from the repository root)::

    python -m tools.vcan.run_suite [extra pytest args...]

1. ``vcan0`` is up here (an AF_CAN raw socket binds to it): run pytest natively.
2. Otherwise, as root on Linux x86_64 with apt: install qemu-system-x86, busybox-static,
   kmod and can-utils if missing, fetch Debian's stock kernel (``apt-get download``),
   build a tiny initramfs (all cached in ``~/.cache/mrr-hil/vcan``) and run pytest inside
   a QEMU TCG guest that shares the host root READ-ONLY over 9p and has ``vcan0`` up.
   The result comes only from the exit-code file the guest writes into its own
   writable results share.
3. Otherwise print ``vcan suite did NOT run: <reason>`` and exit 0, or 1 when
   ``MRR_HIL_REQUIRE_VCAN=1``.

Environment: ``MRR_HIL_REQUIRE_VCAN=1`` (not running is an error),
``MRR_HIL_VCAN_TIMEOUT`` (seconds for boot + tests, default 2400),
``MRR_HIL_VCAN_CACHE`` (cache folder, default ``$XDG_CACHE_HOME/mrr-hil/vcan``, else ``~/.cache/mrr-hil/vcan``),
``MRR_HIL_VCAN_FORCE_GUEST=1`` (use the guest even if vcan0 is up natively),
``MRR_HIL_VCAN_KERNEL_ARGS`` (extra guest kernel command-line arguments).
``MRR_HIL_VCAN_NICE`` (the guest's niceness, default 0).
``MRR_HIL_VCAN_KERNEL_REFRESH=1`` (ask apt for the current kernel even when one is cached).
``MRR_HIL_VCAN_CPU_LATENCY_US`` (the PM QoS bound held while the suite runs, default 0; ``none``: not held).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import platform
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.vcan import guest_image

REPO = Path(__file__).resolve().parents[2]
TEST_DIR = "tests/vcan"
APT_PACKAGES = {  # package -> a file it provides that we use
    "qemu-system-x86": "/usr/bin/qemu-system-x86_64",
    "busybox-static": "/bin/busybox",
    "kmod": "/usr/bin/kmod",
    "can-utils": "/usr/bin/cansend",
}
STAGE2 = REPO / "tools" / "vcan" / "guest_stage2.sh"
IFF_UP = 0x1


def default_cache() -> Path:
    """The user's cache (XDG), not the checkout's: a fresh clone (CI's) reuses the kernel and initramfs an
    earlier run fetched and built (~75 s of `apt-get download` and unpacking), as pip reuses its wheels."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mrr-hil" / "vcan"


class NotRunnable(Exception):
    """The suite cannot run in this environment (reported, not a test failure)."""


def log(msg: str) -> None:
    print(f"[vcan] {msg}", flush=True)


@contextlib.contextmanager
def stage(name: str, timings: dict):
    t0 = time.monotonic()
    try:
        yield
    finally:
        dt = time.monotonic() - t0
        timings[name] = dt
        log(f"stage '{name}' took {dt:.1f} s")


def require_vcan() -> bool:
    return os.environ.get("MRR_HIL_REQUIRE_VCAN", "") == "1"


def pytest_cmd(python: str, extra: list[str]) -> list[str]:
    # Explicit test paths/node ids in the extra args replace the default tests/vcan.
    names_path = any(not a.startswith("-") and (REPO / a.split("::")[0]).exists() for a in extra)
    where = [] if names_path else [TEST_DIR]
    # No vcan test uses Hypothesis or anyio; their plugins cost the TCG guest ~20 s of imports at start-up
    unused = ["-p", "no:hypothesispytest", "-p", "no:anyio"]
    return [python, "-m", "pytest", "-m", "vcan", *where, "-p", "no:cacheprovider", *unused, "--durations=8", *extra]


# ----------------------------------------------------------------------- native path
def native_vcan(ifname: str = "vcan0") -> bool:
    sysdir = Path("/sys/class/net") / ifname
    if not sysdir.exists() or not hasattr(socket, "AF_CAN"):
        return False
    try:
        if not int((sysdir / "flags").read_text().strip(), 16) & IFF_UP:
            return False
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((ifname,))
    except (OSError, ValueError):
        return False
    return True


def run_native(extra: list[str]) -> int:
    cmd = pytest_cmd(sys.executable, extra)
    log("vcan0 is up natively; running: " + shlex.join(cmd))
    env = dict(os.environ, MRR_HIL_REQUIRE_VCAN="1")
    rc = subprocess.call(cmd, cwd=REPO, env=env)
    return report_rc(rc, "native")


def report_rc(rc: int, where: str) -> int:
    if rc == 0:
        log(f"vcan suite PASSED ({where})")
    elif rc == 5:
        log(f"vcan suite FAILED ({where}): pytest collected no tests (exit 5); the suite must have tests")
    else:
        log(f"vcan suite FAILED ({where}): pytest exit code {rc}")
    return rc


# ------------------------------------------------------------------------ guest path
def check_host() -> None:
    if sys.platform != "linux" or platform.machine() != "x86_64":
        raise NotRunnable(f"no vcan0 here and the QEMU guest needs Linux x86_64 (this is {sys.platform} {platform.machine()})")
    if os.geteuid() != 0:
        raise NotRunnable("no vcan0 here and the QEMU guest needs root (to install packages); run `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`, or run as root")
    for tool in ("apt-get", "apt-cache", "dpkg", "dpkg-query"):
        if not shutil.which(tool):
            raise NotRunnable(f"no vcan0 here and the QEMU guest needs apt/dpkg ({tool} not found)")
    if any(c.isspace() for c in str(REPO)):
        raise NotRunnable(f"repository path {str(REPO)!r} contains whitespace (kernel command line)")


def _installed(pkg: str) -> bool:
    res = subprocess.run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True, text=True)
    return res.returncode == 0 and res.stdout.strip() == "install ok installed"


APT_LOCK = "/tmp/mrr-hil-apt.lock"   # shared with tools/ensure_chromium.sh: `make test` runs both at once


def _apt(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    with open(APT_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)     # one apt-get at a time, else dpkg's own lock refuses the second
        return subprocess.run(["apt-get", *args], capture_output=True, text=True, env=env)


def apt_update() -> None:
    log("apt-get update")
    res = _apt(["-q", "update"])
    if res.returncode != 0:
        raise NotRunnable(f"apt-get update failed: {res.stderr.strip()[-300:]}")


def ensure_packages() -> None:
    missing = [p for p, f in APT_PACKAGES.items() if not (_installed(p) and os.path.exists(f))]
    if not missing:
        log("packages present: " + " ".join(APT_PACKAGES))
        return
    cmd = ["-q", "-y", "--no-install-recommends", "install", *missing]
    log("apt-get " + " ".join(cmd))
    res = _apt(cmd)
    if res.returncode != 0:  # stale or absent package lists: refresh once
        apt_update()
        res = _apt(cmd)
    if res.returncode != 0:
        raise NotRunnable(f"apt-get install {' '.join(missing)} failed: {res.stderr.strip()[-300:]}")
    still = [p for p, f in APT_PACKAGES.items() if not os.path.exists(f)]
    if still:
        raise NotRunnable(f"after apt-get install, still missing: {' '.join(still)}")


def ensure_kernel(cache: Path) -> guest_image.Kernel:
    cached = guest_image.cached_kernels(cache)
    if cached and os.environ.get("MRR_HIL_VCAN_KERNEL_REFRESH") != "1":
        # Any stock kernel with vcan serves: asking apt which one is current took 10-25 s of every run
        log(f"cached kernel {cached[-1].root.name} (MRR_HIL_VCAN_KERNEL_REFRESH=1 asks apt for the current one)")
        return cached[-1]
    try:
        try:
            pkg, ver = guest_image.current_kernel_package()
        except guest_image.GuestImageError:
            apt_update()
            pkg, ver = guest_image.current_kernel_package()
        try:
            return guest_image.fetch_kernel(cache, pkg, ver, log)
        except guest_image.GuestImageError as e:
            if "apt-get download" not in str(e):
                raise
            apt_update()  # the lists may name a version the mirror dropped
            pkg, ver = guest_image.current_kernel_package()
            return guest_image.fetch_kernel(cache, pkg, ver, log)
    except (guest_image.GuestImageError, NotRunnable) as e:
        if cached:
            log(f"cannot get the current kernel ({e}); using cached {cached[-1].root.name}")
            return cached[-1]
        raise NotRunnable(f"could not fetch Debian's kernel: {e}") from e


@contextlib.contextmanager
def cache_lock(cache: Path):
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / "lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"another vcan run holds {cache / 'lock'}; waiting for it")
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def boot_and_test(kernel: guest_image.Kernel, initrd: Path, results_root: Path, extra: list[str]) -> int:
    results_root.mkdir(parents=True, exist_ok=True)
    results = Path(tempfile.mkdtemp(prefix="run-", dir=results_root))
    try:
        return _boot(kernel, initrd, results, extra)
    finally:
        shutil.rmtree(results, ignore_errors=True)


def _boot(kernel: guest_image.Kernel, initrd: Path, results: Path, extra: list[str]) -> int:
    cmd = pytest_cmd(guest_python(), extra)
    # The guest's tests leave its idle policy alone (tests/conftest.py would hold the request there too):
    # measured, a polling guest under TCG spends its emulated cycles spinning (its opening 88-92 s
    # against 84 s with the request held on this side only)
    env = {"PYTHONPATH": guest_pythonpath(), "MRR_HIL_TEST_CPU_LATENCY_US": "none",
           **{k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}}
    (results / "job.sh").write_text("".join(f"export {k}={shlex.quote(v)}\n" for k, v in env.items())
                                    + shlex.join(cmd) + "\n")
    timeout = int(os.environ.get("MRR_HIL_VCAN_TIMEOUT", "2400"))
    append = " ".join([
        "console=ttyS0", "panic=-1", "quiet", "loglevel=3",
        # Under TCG the guest kernel would pick the HPET (every clock read an emulated MMIO access,
        # and Python reads the clock in every lockstep wait) and turn on its CPU-bug mitigations
        # (costly at each kernel entry under emulation). Measured in the guest: clock reads 3.9 ->
        # 1.5 us, a CAN raw send+recv 146 -> 51 us, a pure-Python loop 2.8 -> 1.4 us per iteration,
        # importing numpy 7.7 -> 2.7 s. The guest runs only this checkout's tests, off any network.
        "clocksource=tsc", "tsc=reliable", "mitigations=off",
        f"mrr_stage2={STAGE2}", f"mrr_repo={REPO}", f"mrr_results={results}",
        *os.environ.get("MRR_HIL_VCAN_KERNEL_ARGS", "").split(),
    ])
    # `make test` runs the unit suite beside the guest, both at the same niceness: niced (10), the guest
    # took 1,118 s instead of ~420 (the wall-clock tests, which it could disturb, run after both suites).
    qemu = [
        "nice", "-n", os.environ.get("MRR_HIL_VCAN_NICE", "0"),
        "timeout", "-k", "10", str(timeout),
        "qemu-system-x86_64", "-accel", "tcg,thread=multi", "-cpu", "max",
        "-m", "2048", "-smp", "2",
        "-display", "none", "-monitor", "none", "-serial", "stdio",
        "-no-reboot", "-nic", "none",
        "-kernel", str(kernel.vmlinuz), "-initrd", str(initrd), "-append", append,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=passthrough,"
                   "id=hostroot,multidevs=remap,readonly=on",
        "-virtfs", f"local,path={results},mount_tag=results,security_model=passthrough,id=results",
    ]
    log(f"booting {kernel.package} {kernel.version} under QEMU TCG (timeout {timeout} s); guest runs: {shlex.join(cmd)}")
    console = results.parent / "last-console.log"
    t0 = time.monotonic()
    with open(console, "w") as logf:
        proc = subprocess.Popen(qemu, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        assert proc.stdout is not None
        try:
            for raw in proc.stdout:
                line = raw.decode("utf-8", "replace").replace("\r", "")
                sys.stdout.write(line)
                sys.stdout.flush()
                logf.write(line)
            qrc = proc.wait()
        except BaseException:  # Ctrl-C etc.: `timeout` runs QEMU in its own process group
            proc.terminate()  # timeout(1) forwards SIGTERM to QEMU
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    dt = time.monotonic() - t0
    rc_file = results / "rc"
    if not rc_file.exists():
        why = f"timed out after {timeout} s" if qrc in (124, 137) else f"QEMU exited with {qrc}"
        log(f"vcan suite FAILED (guest): no exit-code file from the guest ({why}, {dt:.0f} s); "
            f"the guest crashed, hung or never reached the tests; console log: {console}")
        return 1
    text = rc_file.read_text().strip()
    try:
        rc = int(text)
    except ValueError:
        log(f"vcan suite FAILED (guest): unreadable exit-code file content {text!r}")
        return 1
    return report_rc(rc, "QEMU guest")


FORWARDED_ENV = ("MRR_HIL_VCAN_NO_ZYGOTE",)   # passed on to the guest's tests when set here
BYTECODE_DIRS = ("mrr_hil", "sim", "firmware_interface", "api", "tools")


def guest_python() -> str:
    """The interpreter the guest runs: the checkout's venv (what `make` builds), else this one."""
    venv = REPO / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def guest_pythonpath() -> str:
    """The guest's PYTHONPATH: this checkout first (a venv whose editable install points at another
    checkout must not supply the code under test), then the caller's."""
    rest = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and Path(p).resolve() != REPO]
    return os.pathsep.join([str(REPO), *rest])


def write_bytecode(python: str, extra: list[str]) -> None:
    """Compile the checkout's modules, and let pytest write its rewritten test modules, here on the
    host: the guest's root is read-only, so it would compile them again in every process it starts
    at ~20x the host's cost. (The venv's packages have their bytecode from pip.) Best effort."""
    env = dict(os.environ, PYTHONPATH=guest_pythonpath())
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    dirs = [d for d in BYTECODE_DIRS if (REPO / d).is_dir()]
    res = subprocess.run([python, "-m", "compileall", "-q", "-j", "0", *dirs], cwd=REPO, env=env,
                         capture_output=True, text=True)
    if res.returncode != 0:
        log(f"compileall exit {res.returncode} (the guest compiles what is missing): {res.stdout.strip()[-300:]}")
    cmd = pytest_cmd(python, extra) + ["--collect-only", "-q"]
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if res.returncode not in (0, 5):
        log(f"pytest --collect-only exit {res.returncode} on the host (the guest will say more)")


def run_guest(extra: list[str]) -> int:
    check_host()
    cache = Path(os.environ.get("MRR_HIL_VCAN_CACHE") or default_cache()).resolve()
    timings: dict[str, float] = {}
    # One run at a time (2-core machines; the cache is also pruned during set-up).
    with cache_lock(cache):
        with stage("package install", timings):
            ensure_packages()
        with stage("kernel fetch", timings):
            kernel = ensure_kernel(cache)
        with stage("initramfs build", timings):
            try:
                initrd = guest_image.build_initramfs(cache, kernel)
            except guest_image.GuestImageError as e:
                raise NotRunnable(str(e)) from e
        with stage("bytecode", timings):
            write_bytecode(guest_python(), extra)
        with stage("boot+tests", timings):
            rc = boot_and_test(kernel, initrd, cache / "results", extra)
    log("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
        + f", total {sum(timings.values()):.1f} s")
    return rc


@contextlib.contextmanager
def cpu_wakeup_latency():
    """The host's CPUs kept out of idle halt while the suite runs (mrr_hil.realtime.CpuWakeupLatency).

    The suite's lockstep tests hand every SYNC between two processes (in the guest: two guest vCPUs,
    each a QEMU thread here); each hand-off that finds a CPU idle waits for it to wake, and on this
    VM a halted vCPU wakes when the VM's host gives it back. 18 Dec 2026, the guest's opening alone:
    118 s without the request, 84 s with it (docs/sim.md). ``MRR_HIL_VCAN_CPU_LATENCY_US=none``: not."""
    want = os.environ.get("MRR_HIL_VCAN_CPU_LATENCY_US", "0").strip().lower()
    if want == "none":
        yield
        return
    from mrr_hil.realtime import CpuWakeupLatency
    req = CpuWakeupLatency(int(want))
    if req.acquire():
        log(f"CPU wake-up latency held at <= {req.max_us} us while the suite runs")
    else:
        log(f"CPU wake-up latency not held ({req.error}): the machine's idle policy")
    try:
        yield
    finally:
        req.release()


def main(argv: list[str] | None = None) -> int:
    extra = list(sys.argv[1:] if argv is None else argv)
    os.chdir(REPO)
    with cpu_wakeup_latency():
        return _run(extra)


def _run(extra: list[str]) -> int:
    if native_vcan() and os.environ.get("MRR_HIL_VCAN_FORCE_GUEST") != "1":
        return run_native(extra)
    try:
        return run_guest(extra)
    except KeyboardInterrupt:
        log("interrupted; QEMU stopped")
        return 130
    except NotRunnable as e:
        print(f"vcan suite did NOT run: {e}", flush=True)
        return 1 if require_vcan() else 0


if __name__ == "__main__":
    sys.exit(main())
