"""The ``exotune`` command: the composition root that gathers every package's commands."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from core_fuzzy import cli as fuzzy_cli
from server import commands as server_cli
from server.devices import commands as device_cli
from sim_device import cli as sim_cli


def _mount_dashboard(app: object, settings: object) -> None:
    # Lazy: viser loads only for `serve`, and the server package itself never imports it.
    from clinic_ui import mount

    mount(app, settings)  # type: ignore[arg-type]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exotune",
        description="Fuzzy gain tuning for myoelectric elbow orthoses (MyoPro 2).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fuzzy_cli.register(sub)
    sim_cli.register(sub)
    server_cli.register(sub, extend_app=_mount_dashboard)
    device_cli.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return fuzzy_cli.run(args)


if __name__ == "__main__":
    sys.exit(main())
