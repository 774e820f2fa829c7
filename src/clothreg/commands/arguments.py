"""The command-line arguments that many subcommands share, defined once: the same flag
has the same type, default and help everywhere."""

from __future__ import annotations

import argparse
import inspect
import math
import os
from collections.abc import Callable
from typing import Any

from clothreg.config import Range
from clothreg.errors import InputError

# The arguments that name what a command writes, and those that name no file (names,
# choices, JSON); every other string argument is a path the command may read.
OUTPUT_ARGUMENTS = ("out", "out_dir", "out_md", "out_png", "renders", "meshes",
                    "error_plot", "cross_out", "csv", "plot")
NOT_PATHS = frozenset({"command", "garment", "garments", "method", "methods", "kind",
                       "units", "variant", "stage", "device", "settings", "sweep", "synorim",
                       "pattern", "tracking_uri", "tracking_uri_b"})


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
                description: str | None = None) -> argparse.ArgumentParser:
    """A subcommand that runs ``func(args)``; its description is ``func``'s docstring."""
    doc = inspect.cleandoc(func.__doc__) if func.__doc__ else None
    parser = sub.add_parser(name, help=help, description=description or doc or help)
    parser.set_defaults(func=func)
    return parser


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


def check_outputs_apart(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output argument that names one of the command's
    existing inputs (``infer-coarse --scans s.npz --out s.npz`` overwrote the scans)."""
    values = {k: v for k, v in vars(args).items() if k not in NOT_PATHS}
    inputs: dict[str, str] = {}
    for name, value in values.items():
        if name in OUTPUT_ARGUMENTS:
            continue
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str) and os.path.exists(item):
                inputs.setdefault(os.path.realpath(item), name)
    for name in OUTPUT_ARGUMENTS:
        output = values.get(name)
        source = inputs.get(os.path.realpath(output)) if isinstance(output, str) else None
        if source is not None:
            flag = source.upper() if source in ("a", "b") else f"--{source.replace('_', '-')}"
            raise InputError(f"{output}: the output --{name.replace('_', '-')} is the input "
                             f"{flag}; give another path")
