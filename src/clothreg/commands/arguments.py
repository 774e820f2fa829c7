"""The command-line arguments that many subcommands share, defined once: the same flag
has the same type, default and help everywhere."""

from __future__ import annotations

import argparse
import contextlib
import inspect
import math
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from clothreg.config import Range
from clothreg.errors import InputError

# The arguments that name what a command writes, and those that name no file (names,
# choices, JSON); every other string argument is a path the command may read.
OUTPUT_ARGUMENTS = ("out", "out_dir", "out_md", "out_png", "renders", "meshes",
                    "error_plot", "cross_out", "csv", "plot")
NOT_PATHS = frozenset({"command", "garment", "garments", "method", "methods", "kind",
                       "units", "variant", "stage", "device", "settings", "sweep", "synorim",
                       "pattern", "tracking_uri", "tracking_uri_b", "fit_rule"})
# What the CLI sets for its own dispatch and checks (add_command, add_output_file, the
# subparser's dest), not arguments a user gave.
DISPATCH_KEYS = frozenset({"func", "command", "fills_folder", "output_files"})


def number(kind: type[int] | type[float], **bounds: float) -> Callable[[str], Any]:
    """An argparse ``type``: the option's value as ``kind``, refused unless within the
    :class:`~clothreg.config.Range` ``bounds`` (so ``--threads -3`` is a usage error, not
    a traceback from deep inside torch)."""
    allowed = Range(**bounds)
    noun = "an integer" if kind is int else "a number"

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        problem = allowed.problem(value)
        if problem:
            raise argparse.ArgumentTypeError(f"{text} {problem}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


POSITIVE_INT = number(int, minimum=1)
NONNEGATIVE_INT = number(int, minimum=0)
NONNEGATIVE = number(float, minimum=0)

SHARED: dict[str, dict[str, Any]] = {
    "normalized": {"required": True, "help": "normalised garment folder (normalized/<garment>/)"},
    "splits": {"required": True, "help": "split table (splits/<garment>.parquet)"},
    "prior": {"required": True, "help": "prior folder written by train-prior"},
    "seed": {"type": NONNEGATIVE_INT, "default": 0, "help": "seed (default 0)"},
    "threads": {"type": POSITIVE_INT, "help": "torch CPU threads (default: torch's)"},
    "garment": {"help": "garment name, for tracking"},
    "no-progress": {"action": "store_true", "help": "no progress bars"},
    "overwrite": {"action": "store_true",
                  "help": "replace an existing output that clothreg did not make (one it "
                  "made is replaced anyway)"},
    "device": {"help": "cpu, cuda, cuda:N, mps or auto"},
}


def add_command(sub: argparse._SubParsersAction, name: str,
                func: Callable[[argparse.Namespace], None], help: str,
                description: str | None = None,
                fills_folder: str | None = None) -> argparse.ArgumentParser:
    """A subcommand that runs ``func(args)``; its description is ``func``'s docstring.

    ``fills_folder``: the output argument (``"out"``) naming a folder the command writes
    file by file; the CLI claims it before any work (:func:`claimed_output_folder`), and
    the command gets ``--overwrite`` (:func:`add_overwrite`).
    """
    doc = inspect.cleandoc(func.__doc__) if func.__doc__ else None
    parser = sub.add_parser(name, help=help, description=description or doc or help)
    parser.set_defaults(func=func, fills_folder=fills_folder)
    return parser


def add_overwrite(parser: argparse.ArgumentParser) -> None:
    """``--overwrite`` for a command that declares its outputs (``fills_folder``,
    :func:`add_output_file`) and has none of its own; last, after its other options."""
    if parser.get_default("overwrite") is not None:
        return
    if parser.get_default("fills_folder"):
        parser.add_argument("--overwrite", action="store_true",
                            help="write into an existing folder that clothreg did not make "
                            "(its files of the same names are replaced)")
    elif parser.get_default("output_files"):
        parser.add_argument("--overwrite", action="store_true",
                            help="replace an existing output file")


def add_output_file(parser: argparse._ActionsContainer, flag: str, suffixes: tuple[str, ...],
                    help: str, required: bool = True) -> None:
    """An argument naming an output file of one of ``suffixes`` (any, when empty). The CLI
    checks it before any work (:func:`check_output_files`), and the command gets
    ``--overwrite`` (:func:`add_overwrite`)."""
    action = parser.add_argument(flag, required=required, help=help)
    earlier = parser.get_default("output_files") or ()
    parser.set_defaults(output_files=(*earlier, (action.dest, suffixes)))


def add_shared(parser: argparse.ArgumentParser, *names: str) -> None:
    """The shared arguments ``--<name>`` of :data:`SHARED`."""
    for name in names:
        parser.add_argument(f"--{name}", **SHARED[name])


def add_settings(parser: argparse.ArgumentParser, block: str, keys: str = "") -> None:
    """``--settings``: one config block as JSON (read by ``Settings.from_json``)."""
    listed = f" ({keys})" if keys else ""
    parser.add_argument("--settings", metavar="JSON",
                        help=f"the `{block}` config block as JSON{listed}; keys left out "
                        "keep their defaults")


def _input_paths(args: argparse.Namespace) -> dict[str, tuple[str, str]]:
    """The existing paths among the command's arguments that are not outputs: real path
    -> (argument name, the path as given)."""
    inputs: dict[str, tuple[str, str]] = {}
    for name, value in vars(args).items():
        if name in OUTPUT_ARGUMENTS or name in NOT_PATHS:
            continue
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str) and os.path.exists(item):
                inputs.setdefault(os.path.realpath(item), (name, item))
    return inputs


def check_outputs_apart(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output argument that names one of the command's
    existing inputs (``infer-coarse --scans s.npz --out s.npz`` overwrote the scans)."""
    inputs = _input_paths(args)
    for name in OUTPUT_ARGUMENTS:
        output = vars(args).get(name)
        real = os.path.realpath(output) if isinstance(output, str) else None
        if real not in inputs:
            continue
        source = inputs[real][0]
        flag = source.upper() if source in ("a", "b") else f"--{source.replace('_', '-')}"
        raise InputError(f"{output}: the output --{name.replace('_', '-')} is the input "
                         f"{flag}; give another path")


@contextlib.contextmanager
def claimed_output_folder(args: argparse.Namespace) -> Iterator[None]:
    """The folder of a command that fills one file by file (``add_command``'s
    ``fills_folder``), claimed for the length of the command.

    Before any work: a non-empty folder clothreg did not make is refused (unless
    ``--overwrite``), as is one that holds an input; a new one is made with the marker
    (:func:`clothreg.atomic.open_output_dir`), so that a killed training resumes in it. It
    may lie inside an input folder (``prior-quality`` writes into the prior's folder).
    A folder this made (and its parents it made) is removed again if the command fails
    before writing into it.
    """
    from clothreg.atomic import OUTPUT_MARKER, open_output_dir

    name = getattr(args, "fills_folder", None)
    if name is None:
        yield
        return
    given = getattr(args, name)
    folder = Path(given).resolve()
    held = tuple(path for real, (_, path) in _input_paths(args).items()
                 if not folder.is_relative_to(real))
    outermost = folder  # of the folders this makes
    while not outermost.parent.exists():
        outermost = outermost.parent
    made = None if folder.exists() else outermost
    open_output_dir(given, held, overwrite=args.overwrite)
    try:
        yield
    finally:
        if made and folder.is_dir() and [e.name for e in folder.iterdir()] == [OUTPUT_MARKER]:
            shutil.rmtree(made)


def check_output_files(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output file (:func:`add_output_file`) of another type,
    or one that exists, unless ``--overwrite``: whether clothreg wrote it cannot be told."""
    from clothreg.atomic import check_output_file

    for name, suffixes in getattr(args, "output_files", None) or ():
        path = getattr(args, name)
        if path is not None:
            check_output_file(path, suffixes, overwrite=args.overwrite)


def vars_of(args: argparse.Namespace) -> dict[str, Any]:
    """A command's arguments as its MLflow params."""
    return {k: v for k, v in vars(args).items() if k not in DISPATCH_KEYS}
