"""The `mrr-hil` command."""
from __future__ import annotations

import argparse
import sys


def _parser() -> argparse.ArgumentParser:
    from sim import command as sim_command

    p = argparse.ArgumentParser(prog="mrr-hil", description=(
        "Hardware-in-the-loop service for the MRR door-opening robot: CAN joint modules "
        "(SocketCAN, vcan, or an emulated robot on python-can's virtual bus)."))
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("sim", help="run the emulated robot (MuJoCo plant + module firmware) on a CAN bus",
                       description="Run the emulated robot: one CAN node per joint module and one for the base.")
    sim_command.add_arguments(s)
    s.set_defaults(func=sim_command.main)
    b = sub.add_parser("bus-load", help="worst-case bus load of the control cycle at a rate",
                       description="Print the worst-case load of the service's own traffic; refuse above the maximum.")
    b.add_argument("--rate", type=float, default=500.0, help="control rate, Hz")
    b.add_argument("--bitrate", type=int, default=1_000_000, help="nominal bitrate, bit/s")
    b.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switching")
    b.add_argument("--data-bitrate", type=int, default=5_000_000, help="FD data bitrate, bit/s")
    b.add_argument("--max-load", type=float, default=0.70, help="the highest load accepted (fraction)")
    b.set_defaults(func=_bus_load)
    return p


def _bus_load(args: argparse.Namespace) -> int:
    from firmware_interface.bus import BusConfig, robot_cycle_load
    from firmware_interface.bus_load import BusLoadError
    cfg = BusConfig(bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate, max_load=args.max_load)
    try:
        r = robot_cycle_load(cfg, args.rate)
    except BusLoadError as exc:
        print(f"refused: {exc}", file=sys.stderr)
        return 1
    print(f"{args.rate:g} Hz: {100 * r.load:.1f}% of the bus (max {100 * r.max_load:.0f}%); "
          f"highest rate that fits: {int(r.max_rate_hz)} Hz")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
