"""A zygote for the vcan tests' `mrr-hil sim` processes: imports once, forks one robot per request.

In the QEMU guest a fresh Python needs tens of seconds to import numpy, MuJoCo, python-can,
cantools and pydantic over 9p; the suite starts three robots. This process does those imports
once (in the background, while tests that need no robot run) and then, per request on its Unix
socket, forks a child that runs ``mrr_hil.service.cli.main(argv)``: the robot is still a process of its
own on vcan0, with its own stdin/stdout/stderr (passed over the socket), its own session, and
an exit status the client receives when it ends.

Protocol, one connection per robot: the client sends the argv as JSON with three file
descriptors (stdin, stdout, stderr) attached; the zygote answers ``<pid>\\n`` and, when the
child has ended, ``<exit code>\\n`` (negative: killed by that signal), then closes.
The zygote exits when its stdin reaches EOF (the test session ended or died).

Run as ``python tests/vcan/sim_zygote.py SOCKET_PATH`` with the checkout on PYTHONPATH.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import traceback


def _child(argv: list[str], fds: list[int]) -> None:
    code = 1
    try:
        os.setsid()
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
        for fd in fds:
            if fd > 2:
                os.close(fd)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        sys.stdin = open(0, "r", closefd=False)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        sys.argv = ["mrr-hil", *argv]
        from mrr_hil.service.cli import main
        code = int(main(argv) or 0)
    except SystemExit as e:   # argparse errors and the like
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _reap(conn: socket.socket, pid: int) -> None:
    _, status = os.waitpid(pid, 0)
    try:
        conn.sendall(f"{os.waitstatus_to_exitcode(status)}\n".encode())
    except OSError:
        pass
    conn.close()


def _watch_stdin() -> None:
    while sys.stdin.buffer.read(65536):
        pass
    os._exit(0)


def main(path: str) -> int:
    import mrr_hil.service.cli  # noqa: F401  (the imports a robot needs, made once)
    import sim.command  # noqa: F401  numpy, python-can, cantools, pydantic, the emulator
    import sim.plant  # noqa: F401    MuJoCo
    import sim.scenario  # noqa: F401

    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(4)
    threading.Thread(target=_watch_stdin, daemon=True).start()
    print("ready", flush=True)
    while True:
        conn, _ = srv.accept()
        msg, fds, _flags, _addr = socket.recv_fds(conn, 1 << 16, 3)
        if not msg or len(fds) != 3:
            for fd in fds:
                os.close(fd)
            conn.close()
            continue
        argv = json.loads(msg.decode())
        pid = os.fork()
        if pid == 0:
            srv.close()
            conn.close()
            _child(argv, fds)
        for fd in fds:
            os.close(fd)
        conn.sendall(f"{pid}\n".encode())
        threading.Thread(target=_reap, args=(conn, pid), daemon=True).start()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
