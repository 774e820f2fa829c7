"""Loading and validating a workflow config outside Snakemake (CLI, tests).

The Snakefile validates with the very same schema, so both paths accept the same files.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from clothreg.errors import ConfigError

SCHEMA = Path(__file__).resolve().parents[2] / "workflow" / "schemas" / "config.schema.yaml"


def validate_config(config: dict[str, Any], schema: str | os.PathLike[str] = SCHEMA) -> dict:
    """Validate in place (defaults filled in); raise :class:`ConfigError` naming the key."""
    import jsonschema
    from snakemake.utils import validate

    # Plain jsonschema first, for a message that names the key; then Snakemake's own
    # validation, which also fills in the defaults exactly as the workflow does.
    spec = yaml.safe_load(Path(schema).read_text())
    error = jsonschema.exceptions.best_match(
        jsonschema.Draft202012Validator(spec).iter_errors(config))
    if error is not None:
        key = "/".join(str(p) for p in error.absolute_path) or "<top level>"
        raise ConfigError(f"invalid config at {key}: {error.message}")
    validate(config, str(schema))
    return config


def refuse_unknown_keys(values: Mapping[str, Any], settings_class: type, where: str) -> None:
    """Raise :class:`ConfigError` for keys that are not fields of the settings dataclass,
    so that a typo never runs silently with a default."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(settings_class)})
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}")


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    try:
        config = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read config ({exc})") from exc
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: config must be a mapping")
    return validate_config(config)
