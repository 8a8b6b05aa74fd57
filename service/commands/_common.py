"""Options shared by subcommands."""

from __future__ import annotations

import argparse


def add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        metavar="PATH",
        default=None,
        help="TOML settings file (default: config/default.toml, or $DECI_CONFIG); "
        "DECI_<SECTION>__<KEY> environment variables override it",
    )


def load(args: argparse.Namespace):
    from service.settings import load_settings

    return load_settings(args.config)
