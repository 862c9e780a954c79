"""The `mrr-hil` command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


COMMANDS = ("sim", "open-door", "identify-friction", "sweep", "bus-load", "dbc", "serve", "run")


def _command_of(argv: list[str]) -> str | None:
    """The sub-command named in argv (the first word that is one), or None."""
    return next((a for a in argv if a in COMMANDS), None)


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; given `command`, only that sub-command's arguments are built, so its heavy
    imports are the only ones made (`mrr-hil sim` does not import the open-door task and SciPy:
    seconds in the slow vcan guest, where the tests start it as a process)."""
    def wanted(name: str) -> bool:
        return command is None or command == name

    p = argparse.ArgumentParser(prog="mrr-hil", description=(
        "Hardware-in-the-loop service for the MRR door-opening robot: CAN joint modules "
        "(SocketCAN, vcan, or an emulated robot on python-can's virtual bus)."))
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("sim", help="run the emulated robot (MuJoCo plant + module firmware) on a CAN bus",
                       description="Run the emulated robot: one CAN node per joint module and one for the base.")
    if wanted("sim"):
        from sim import command as sim_command
        sim_command.add_arguments(s)
        s.set_defaults(func=sim_command.main)
    o = sub.add_parser("open-door", help="open the door in lockstep simulation through the bus",
                       description="Run the open-door task on the emulated robot (lockstep, through the CAN "
                                   "protocol on python-can's virtual bus) and report what the plant measured.")
    if wanted("open-door"):
        from mrr_hil.service import open_door_command
        open_door_command.add_arguments(o)
        o.set_defaults(func=open_door_command.main)
    f = sub.add_parser("identify-friction", help="identify J1, J4, J5's friction (eq. 2) in lockstep simulation",
                       description="Sweep J1, J4 and J5 one at a time at constant velocities through the control loop "
                                   "on the emulated robot (lockstep, through the CAN protocol on python-can's virtual "
                                   "bus), fit eq. 2 per joint, and print each parameter with its std, the fit's RMS "
                                   "residual and the plant's true value beside it.")
    if wanted("identify-friction"):
        from mrr_hil.service import identify_friction_command
        identify_friction_command.add_arguments(f)
        f.set_defaults(func=identify_friction_command.main)
    w = sub.add_parser("sweep", help="open many seeded random doors (local process pool or Ray), results in Parquet",
                       description="Open seeded random doors, each one lockstep opening through the bus as "
                                   "open-door does it, on a process pool (default) or a Ray cluster; one Parquet "
                                   "row per seed, resumable; a summary and figures at the end (docs/sweeps.md).")
    if wanted("sweep"):
        from mrr_hil.sweep import command as sweep_command
        sweep_command.add_arguments(w)
        w.set_defaults(func=sweep_command.main)
    b = sub.add_parser("bus-load", help="worst-case bus load of the control cycle at a rate",
                       description="Print the worst-case load of the service's own traffic; refuse above the maximum.")
    if wanted("bus-load"):
        _bus_load_arguments(b)
    d = sub.add_parser("dbc", help="write the DBCs that decode a robot's MIT, ODrive and CiA 402 frames",
                       description="Write mit_mode.dbc, odrive_cansimple.dbc and/or cia402_pdos.dbc for the modules "
                                   "of a robot description (their scales are the MIT models' ranges and the CiA 402 "
                                   "drives' rated torques and encoders, their ids the nodes'; a CiA 402 drive's "
                                   "full description is its EDS); "
                                   "the mrr frames decode with firmware_interface/mrr_joint.dbc.")
    d.add_argument("--robot", type=Path, required=True, metavar="FILE", help="robot description TOML")
    d.add_argument("--out", type=Path, default=Path("."), metavar="DIR", help="directory to write to (default .)")
    d.set_defaults(func=_dbc)
    for name, help_, desc in (
            ("serve", "run the HTTP service (API + control loop + emulated robot by default)",
             "Run the service: the HTTP API on HOST:PORT, the control loop, and (unless --sim none) the emulated "
             "robot (realtime: in a process of its own, over vcan0 where it is up, else the unixdgram bus; "
             "lockstep: in this process).  Every option can also come from the environment (MRR_HIL_BUS, "
             "MRR_HIL_PORT, ...) or a TOML config file (--config / MRR_HIL_CONFIG); the command line wins, then "
             "the environment, then the file.  The API token itself is not an option (a command line is readable "
             "by every user): MRR_HIL_API_TOKEN, or --api-token-file.  Default: python-can's virtual bus, the "
             "emulated robot in real time, 127.0.0.1:8000."),
            ("run", "serve with the defaults (what `make run` starts); takes the same options",
             "Alias of `serve`: the service on its embedded default (virtual bus, emulated robot in real time, "
             "127.0.0.1:8000); the same options as `serve`.")):
        sv = sub.add_parser(name, help=help_, description=desc)
        if wanted(name):
            from mrr_hil.service.settings import add_arguments
            add_arguments(sv)          # one option per ServiceSettings field
        sv.set_defaults(func=_serve)
    return p


def _bus_load_arguments(p: argparse.ArgumentParser) -> None:
    """The same settings as the service's and the bus', with their defaults (declared there, not here)."""
    from firmware_interface.bus import BusConfig
    from mrr_hil.service.settings import ServiceSettings

    bus = BusConfig.model_fields
    p.add_argument("--rate", type=float, default=ServiceSettings.model_fields["rate_hz"].default,
                   help="control rate, Hz (default %(default)g)")
    p.add_argument("--bitrate", type=int, default=bus["bitrate"].default,
                   help="nominal bitrate, bit/s (default %(default)d)")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switching")
    p.add_argument("--data-bitrate", type=int, default=bus["data_bitrate"].default,
                   help="FD data bitrate, bit/s (default %(default)d)")
    p.add_argument("--max-load", type=float, default=bus["max_load"].default,
                   help="the highest load accepted, a fraction (default %(default)g)")
    p.add_argument("--robot", type=Path, metavar="FILE",
                   help="robot description TOML: each joint's protocol's cycle (default: every module mrr)")
    p.set_defaults(func=_bus_load)


def _serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn
    from pydantic import ValidationError

    from api.app import create_app
    from api.server import server_config
    from mrr_hil.service.service import Service
    from mrr_hil.service.settings import ServiceSettings

    try:
        settings = ServiceSettings.from_args(args)
    except (ValidationError, FileNotFoundError, ValueError) as exc:
        print(f"mrr-hil {args.command}: bad settings: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if settings.realtime_priority is not None:
        _raise_nice(SERVE_NICE)
    try:
        service = Service(settings)
    except Exception as exc:
        print(f"mrr-hil {args.command}: cannot start: {exc}", file=sys.stderr)
        return 1
    tok = service.token
    if tok.generated:
        print(f"Generated the API token (stored in {tok.path}, mode 0600; shown only this once):\n\n"
              f"    {tok.value}\n\n    export TOKEN={tok.value}\n", file=sys.stderr, flush=True)
    else:
        print(f"API token: from {tok.source}", file=sys.stderr, flush=True)
    print(f"mrr-hil: bus {settings.bus}:{settings.channel}, sim {settings.sim.value}, records in {settings.data_dir}; "
          f"operator page on http://{settings.host}:{settings.port}/ (API docs: /docs)"
          + (f"; Foxglove on ws://{settings.foxglove_host}:{settings.foxglove_port}"
             if settings.foxglove_port is not None else ""), file=sys.stderr, flush=True)
    try:
        service.build()            # the bus and the robot, before anything listens
    except Exception as exc:
        print(f"mrr-hil {args.command}: cannot start: {exc}", file=sys.stderr)
        return 1
    app = create_app(service)
    server = uvicorn.Server(server_config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                                          lifespan="on", timeout_graceful_shutdown=3))
    try:
        server.run()
    except Exception as exc:   # e.g. the bus cannot be opened: said once, plainly
        print(f"mrr-hil {args.command}: {exc}", file=sys.stderr)
        return 1
    return 0 if server.started else 1


SERVE_NICE = -10


def _raise_nice(nice: int) -> bool:
    """Run the service's ordinary threads (HTTP, task, the robot's process) at a higher CFS weight where
    permitted.  The control loop's thread is SCHED_FIFO, but it needs the GIL: when the thread holding it
    (the HTTP server's, the task's) is a nice-0 thread on a machine busy with other work, the loop waited
    for it 60-200 ms (module watchdogs tripped); at nice -10 such a thread gets the CPU back at once.
    Threads and processes started after this inherit it."""
    import os
    try:
        os.setpriority(os.PRIO_PROCESS, 0, max(nice, os.getpriority(os.PRIO_PROCESS, 0) + nice))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def _bus_load(args: argparse.Namespace) -> int:
    from firmware_interface.bus import BusConfig, robot_cycle_load
    from firmware_interface.bus_load import BusLoadError
    cfg = BusConfig(bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate, max_load=args.max_load)
    try:
        if args.robot is None:
            r = robot_cycle_load(cfg, args.rate)
        else:
            from mrr_hil.control.joint_drivers import robot_bus_load
            from mrr_hil.robot.robot_description import load_robot
            r = robot_bus_load(cfg, args.rate, load_robot(args.robot))
    except BusLoadError as exc:
        print(f"refused: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"mrr-hil bus-load: {exc}", file=sys.stderr)
        return 2
    print(f"{args.rate:g} Hz: {100 * r.load:.1f}% of the bus (max {100 * r.max_load:.0f}%); "
          f"highest rate that fits: {int(r.max_rate_hz)} Hz")
    return 0


def _dbc(args: argparse.Namespace) -> int:
    from mrr_hil.control.joint_drivers import robot_databases
    from mrr_hil.robot.robot_description import load_robot
    try:
        dbs = robot_databases(load_robot(args.robot))
    except ValueError as exc:
        print(f"mrr-hil dbc: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for name, db in dbs.items():
        (args.out / name).write_text(db.as_dbc_string().replace("\r\n", "\n"))
        print(f"wrote {args.out / name} ({len(db.messages)} messages)")
    if not dbs:
        print("every module speaks mrr: firmware_interface/mrr_joint.dbc decodes them")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser(_command_of(sys.argv[1:] if argv is None else argv)).parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
