"""`deci report`: not built yet."""

from __future__ import annotations

import argparse

from service.commands._common import add_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="(not built yet)", description="(not built yet)")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise SystemExit("deci report: not built yet")
