"""The ``clothreg`` command: one subcommand per stage, the same functions the rules call."""

from __future__ import annotations

import argparse
import importlib
import sys

from clothreg import __version__
from clothreg.errors import ClothregError

# Each module defines register(subparsers); a new stage adds its module here.
COMMAND_MODULES = (
    "clothreg.commands.data",
    "clothreg.commands.simulate",
    "clothreg.commands.compare",
    "clothreg.commands.prior",
    "clothreg.commands.scans",
    "clothreg.commands.registration",
    "clothreg.commands.uv",
    "clothreg.commands.coarse",
    "clothreg.commands.baselines",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clothreg", description=__doc__)
    parser.add_argument("--version", action="version", version=f"clothreg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ClothregError as exc:
        print(f"clothreg {args.command}: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
