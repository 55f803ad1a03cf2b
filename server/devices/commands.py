"""Device commands: `exotune device sim|replay --lsl` publish a device, `device list` finds them."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from sim_device.tasks import SCENARIOS, TASKS

# The handlers import the publisher and pylsl themselves: registering these commands must not
# cost every other exotune command the load of liblsl and the compiled model.
if TYPE_CHECKING:
    from server.devices.publish import DeviceOutlet


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    dev = sub.add_parser("device", help="publish a simulated or replayed device over LSL, "
                                        "or list the devices LSL can see")
    cmds = dev.add_subparsers(dest="device_command", required=True, metavar="COMMAND")

    p = cmds.add_parser("sim", help="publish the simulated MyoPro 2 as a live LSL device")
    p.add_argument("--lsl", action="store_true", required=True,
                   help="publish over Lab Streaming Layer (the only transport)")
    p.add_argument("--serial", required=True, help="the device's serial (its stream is "
                                                   "exotune-device-SERIAL)")
    p.add_argument("--task", choices=sorted(TASKS), default="vertical")
    p.add_argument("--scenario", choices=list(SCENARIOS), default="normal",
                   help="threshold scenario (both thresholds; default normal)")
    p.add_argument("--seed", type=_seed, default=0, help="virtual patient seed (default 0)")
    p.add_argument("--duration", type=_positive, default=None, metavar="SECONDS",
                   help="stop after this long (default: until Ctrl-C or SIGTERM)")
    p.set_defaults(handler=cmd_sim)

    r = cmds.add_parser("replay", help="publish a recording CSV as a live LSL device")
    r.add_argument("recording", type=Path, metavar="RECORDING")
    r.add_argument("--lsl", action="store_true", required=True,
                   help="publish over Lab Streaming Layer (the only transport)")
    r.add_argument("--serial", default=None,
                   help="the device's serial (default replay-<file name>)")
    r.add_argument("--loop", action="store_true", help="start again at the end, for ever")
    r.add_argument("--duration", type=_positive, default=None, metavar="SECONDS",
                   help="stop after this long")
    r.set_defaults(handler=cmd_replay)

    ls = cmds.add_parser("list", help="list the exotune devices LSL can see")
    ls.add_argument("--timeout", type=_positive, default=1.0, metavar="SECONDS",
                    help="how long to listen for answers (default 1)")
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(handler=cmd_list)


def _stop_on_signals() -> threading.Event:
    """An event set by SIGTERM and SIGINT, so the publisher closes its streams and exits 0."""
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _announce(what: str) -> Callable[[DeviceOutlet], None]:
    def ready(out: DeviceOutlet) -> None:
        print(f"publishing {what} as LSL device {out.serial!r} ({len(out.channels)} channels "
              f"at {out.rate_hz:g} Hz); Ctrl-C stops", flush=True)

    return ready


def cmd_sim(args: argparse.Namespace) -> int:
    from server.devices.publish import publish_sim

    rows = publish_sim(args.serial, args.task, args.scenario, args.seed, args.duration,
                       _stop_on_signals(),
                       on_ready=_announce(f"the simulated {args.task} task "
                                          f"({args.scenario}, patient {args.seed})"))
    print(f"stopped after {rows} rows", flush=True)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from server.devices.publish import replay

    rows = replay(args.recording, args.serial, loop=args.loop, duration_s=args.duration,
                  stop_event=_stop_on_signals(),
                  on_ready=_announce(f"recording {args.recording}"))
    print(f"stopped after {rows} rows", flush=True)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from server.devices.lsl import discover

    devices = discover(args.timeout)
    if args.json:
        print(json.dumps([d.as_dict() for d in devices], indent=2))
        return 0
    if not devices:
        print(f"no exotune devices answered within {args.timeout:g} s")
        return 0
    print(f"{'SERIAL':<24} {'RATE':>8} {'CHANNELS':>8}  HOST")
    for d in devices:
        print(f"{d.serial:<24} {d.rate_hz:>6g}Hz {len(d.channels):>8}  {d.hostname}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m server.devices.commands device …``: these commands without the rest of
    the ``exotune`` CLI."""
    parser = argparse.ArgumentParser(prog="exotune")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except (ValueError, LookupError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
