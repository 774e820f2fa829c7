"""The ``clothreg`` command: one subcommand per stage, the same functions the rules call.

The error boundary: an expected failure (a :class:`ClothregError`, raised where bad
input is found, or an ``OSError`` of the file system) ends in one line
``clothreg <command>: error: <file>: <problem>`` and exit status 1, as does a usage
error (an option out of its range: ``clothreg.commands.arguments.number``), whose one
line ends by pointing at ``--help``. Anything else is a
bug and keeps its traceback; ``--debug`` (or ``CLOTHREG_DEBUG=1``) shows the traceback
of an expected failure too. SIGTERM (what Snakemake, SLURM's ``scancel`` and its time
limit send) ends the command like Ctrl-C, through its ``finally`` blocks, so no temporary
file is left behind and the MLflow run is marked failed; exit status 143.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from typing import NoReturn, TextIO

from clothreg import __version__
from clothreg.atomic import made_by
from clothreg.commands.arguments import (
    add_overwrite,
    check_output_files,
    check_outputs_apart,
    claimed_output_folder,
)
from clothreg.errors import ClothregError, ClothregWarning

# Each module defines register(subparsers); a new stage adds its module here.
COMMAND_MODULES = (
    "clothreg.commands.data",
    "clothreg.commands.simulate",
    "clothreg.commands.compare",
    "clothreg.commands.prior",
    "clothreg.commands.scans",
    "clothreg.commands.registration",
    "clothreg.commands.evaluation",
    "clothreg.commands.tune",
    "clothreg.commands.uv",
    "clothreg.commands.coarse",
    "clothreg.commands.baselines",
    "clothreg.commands.bundle",
    "clothreg.commands.tracking",
)
DEBUG_HELP = "show the traceback of an error (also CLOTHREG_DEBUG=1)"


class Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors are one line and exit 1 like every other
    expected failure (argparse prints its usage block above and exits 2); its
    subcommands' parsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.exit(1, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="clothreg", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"clothreg {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for command in sub.choices.values():  # `clothreg CMD ... --debug` works as well
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help=DEBUG_HELP)
        add_overwrite(command)
    return parser


def describe_os_error(exc: OSError) -> str:
    """``<file>: <problem>`` for an error of the file system."""
    if exc.filename is not None and exc.strerror:
        target = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        return f"{exc.filename}{target}: {exc.strerror}"
    return str(exc)


@contextlib.contextmanager
def _warnings_as_lines(command: str) -> Iterator[None]:
    """Print each :class:`ClothregWarning` as one line, every time it is raised."""
    original = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if issubclass(category, ClothregWarning):
            print(f"clothreg {command}: warning: {message}", file=sys.stderr)
        else:
            original(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        warnings.simplefilter("always", ClothregWarning)
        warnings.showwarning = show
        yield


def check_tracking_environment() -> None:
    """Refuse a bad ``$MLFLOW_TRACKING_URI`` before any work: a stage logs its run at its
    end (``register-shard``), a spooled one only when the workflow ends."""
    from clothreg.tracking import environment_uri

    environment_uri()


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that its cleanup runs."""


@contextlib.contextmanager
def _terminate_as_exception() -> Iterator[None]:
    """Python's default SIGTERM ends the process at once, skipping every ``finally``."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def terminate(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends it at once
        raise Terminated

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("CLOTHREG_DEBUG", "") not in ("", "0")
    try:
        with _terminate_as_exception(), _warnings_as_lines(args.command), \
                made_by(args.command):
            check_tracking_environment()
            check_outputs_apart(args)
            check_output_files(args)
            with claimed_output_folder(args):
                args.func(args)
    except (ClothregError, OSError) as exc:
        if debug:
            raise
        message = describe_os_error(exc) if isinstance(exc, OSError) else str(exc)
        print(f"clothreg {args.command}: error: {message}", file=sys.stderr)
        return 1
    except Terminated:
        print(f"clothreg {args.command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"clothreg {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
