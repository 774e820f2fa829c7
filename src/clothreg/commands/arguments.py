"""The command-line arguments that many subcommands share, defined once: the same flag
has the same type, default and help everywhere."""

from __future__ import annotations

import argparse
import inspect
from collections.abc import Callable
from typing import Any

SHARED: dict[str, dict[str, Any]] = {
    "normalized": {"required": True, "help": "normalised garment folder (normalized/<garment>/)"},
    "splits": {"required": True, "help": "split table (splits/<garment>.parquet)"},
    "prior": {"required": True, "help": "prior folder written by train-prior"},
    "seed": {"type": int, "default": 0, "help": "seed (default 0)"},
    "threads": {"type": int, "help": "torch CPU threads (default: torch's)"},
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
