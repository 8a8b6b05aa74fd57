"""The ``deci`` command: one subcommand per job, each in ``service/commands/``."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from ingest.errors import DeciError
from service.commands import COMMANDS
from service.commands._common import add_verbosity, setup_logging


class DeciParser(argparse.ArgumentParser):
    """argparse with the project's one-line error (``deci SUB: error: ...``, exit status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = DeciParser(
        prog="deci",
        description=(
            "DECI: per-minute maritime congestion and risk (Differential Entropy-based "
            "Compactness Index) from AIS ship data."
        ),
    )
    add_verbosity(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(sub)
    for command in sub.choices.values():
        add_verbosity(command)
        command.set_defaults(subparser=command)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # said by the subcommand, whose --help lists its options
        args.subparser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.verbosity = args.verbose + args.top_verbose - args.quiet - args.top_quiet
    setup_logging(args.verbosity)
    try:
        return int(args.func(args) or 0)
    except DeciError as exc:
        print(f"deci {args.command}: error: {exc.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"deci {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (| head): what it wanted it got
        from service.commands.decode import silence_stdout

        silence_stdout()
        return 0
    except OSError as exc:  # a path given on the command line that cannot be used
        where = f": {exc.filename}" if exc.filename else ""
        print(f"deci {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
