"""Loading and validating a workflow config outside Snakemake (CLI, tests), and the
helpers every settings class uses to check its values.

The Snakefile validates with the very same schema and calls :func:`check_config_values`
for the checks a schema cannot express, so both paths accept the same files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import os
import re
import types
import typing
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import yaml

from clothreg.errors import ConfigError

SCHEMA = Path(__file__).resolve().parents[2] / "workflow" / "schemas" / "config.schema.yaml"
# Torch devices a setting may name (the schema's `device` pattern says the same).
DEVICE_PATTERN = re.compile(r"auto|cpu|mps|cuda(:[0-9]+)?")
# Precisions of the prior's network at registration (the schema's `precision` enum).
PRECISIONS = ("fp32", "bf16")


def _schema_error(spec: dict, value: Any, prefix: str) -> None:
    import jsonschema

    error = jsonschema.exceptions.best_match(
        jsonschema.Draft202012Validator(spec).iter_errors(value))
    if error is not None:
        key = "/".join(str(p) for p in (prefix, *error.absolute_path) if p != "") \
            or "<top level>"
        raise ConfigError(f"{key}: {error.message}")


def validate_config(config: dict[str, Any], schema: str | os.PathLike[str] = SCHEMA) -> dict:
    """Validate in place (defaults filled in); raise :class:`ConfigError` naming the key."""
    from snakemake.utils import validate

    # Plain jsonschema first, for a message that names the key; then Snakemake's own
    # validation, which also fills in the defaults exactly as the workflow does.
    _schema_error(yaml.safe_load(Path(schema).read_text()), config, "")
    validate(config, str(schema))
    check_config_values(config)
    return config


# The typed settings of every config block (module:class), imported only when used so
# that loading this module stays cheap. `garments` and `user_scans` are per-garment maps
# that the schema checks; every other top-level mapping is a block here.
BLOCK_SETTINGS = {
    "mlflow": "clothreg.tracking:MlflowSettings",
    "simulation": "clothreg.sim.settings:SimulationSettings",
    "normalize": "clothreg.procrustes:NormalizeSettings",
    "splits": "clothreg.splits:SplitSettings",
    "scans": "clothreg.scans.settings:ScanSettings",
    "uv": "clothreg.uv.settings:UVSettings",
    "prior": "clothreg.prior.settings:PriorSettings",
    "registration": "clothreg.registration.settings:RegistrationBlock",
    "evaluation": "clothreg.evaluation:EvaluationSettings",
    "tune": "clothreg.registration.settings:TuneSettings",
    "synorim": "clothreg.coarse.settings:SynorimSettings",
    "baselines": "clothreg.baselines.settings:BaselinesSettings",
    "experiments": "clothreg.experiments:ExperimentSettings",
    "fit_rule": "clothreg.registration.residuals:FitThresholds",
}


def settings_class(block: str) -> type[Settings]:
    import importlib

    module, name = BLOCK_SETTINGS[block].split(":")
    return getattr(importlib.import_module(module), name)


def config_settings(config: Mapping[str, Any]) -> dict[str, Settings]:
    """Every block of a config as its typed settings (values checked, defaults filled)."""
    return {block: settings_class(block).from_dict(config.get(block) or {}, block)
            for block in BLOCK_SETTINGS}


def check_config_values(config: Mapping[str, Any]) -> None:
    """The value checks of every block's settings class, and the checks across blocks;
    the Snakefile runs them right after the schema, so ``snakemake -n`` refuses a bad
    config before any job starts."""
    blocks = config_settings(config)
    check_garment_names(config, blocks)
    noise = blocks["scans"].noise
    if blocks["experiments"].noise and not (noise.gaussian or noise.laplace):
        raise ConfigError("experiments/noise: names methods, but scans/noise has no "
                          "gaussian or laplace level to run them on")
    check_ingest_keys(config)
    check_subjects(config, blocks)
    check_split_clips(config, blocks)
    check_priors(config, blocks)


def check_garment_names(config: Mapping[str, Any], blocks: Mapping[str, Settings]) -> None:
    """The blocks keyed by garment name only name garments of this config."""
    garments = run_garments(config)
    named = {"user_scans": sorted(config.get("user_scans", {})),
             "experiments/garments": sorted(blocks["experiments"].garments),
             "scans/up_axis_by_garment": sorted(blocks["scans"].up_axis_by_garment)}
    for key, names in named.items():
        outside = [name for name in names if name not in garments]
        if outside:
            raise ConfigError(f"{key}: {outside[0]!r} is not a garment of this config "
                              f"(garments: {garments})")


# The keys of an ingested garment, with their defaults: a simulated garment's would be
# ignored, so one set there is a mistake (the wrong garment, or the wrong source).
INGEST_KEYS = {"frames": None, "table": None, "units": "mm", "files": None}


def check_ingest_keys(config: Mapping[str, Any]) -> None:
    for garment, settings in config.get("garments", {}).items():
        if settings.get("source") != "simulate":
            continue
        for key, default in INGEST_KEYS.items():
            if settings.get(key, default) != default:
                raise ConfigError(f"garments/{garment}/{key}: only for source ingest "
                                  f"({garment} is simulated)")


def check_priors(config: Mapping[str, Any], blocks: Mapping[str, Settings]) -> None:
    """Every prior fits the UV maps, and every variant (and tune candidate) samples a prior
    that exists, in no more steps than it was trained with."""
    registration, prior = blocks["registration"], blocks["prior"]
    floor = blocks["evaluation"].floor_method
    if floor not in registration.variants:
        raise ConfigError(f"evaluation/floor_method: {floor!r} is not a registration variant "
                          f"(has {sorted(registration.variants)})")
    check_tune_sweep(registration.variant(floor), blocks["tune"].registration,
                     prior.train_timesteps)
    priors = {"prior": prior, **prior_variant_settings(config)}
    resolution = blocks["uv"].resolution
    for name, settings in priors.items():
        settings.check_resolution(resolution, name if name == "prior" else
                                  f"prior_variants/{name}")
    blocks["baselines"].vae.check_resolution(resolution, "baselines/vae")
    for name in registration.variants:
        settings = registration.variant(name)
        where = f"registration/variants/{name}"
        if settings.prior not in priors:
            raise ConfigError(f"{where}: prior {settings.prior!r} is neither the prior nor a "
                              f"prior_variants entry (has {sorted(priors)})")
        steps = priors[settings.prior].train_timesteps
        if settings.sample_steps > steps:
            raise ConfigError(f"{where}: sample_steps={settings.sample_steps} exceeds "
                              f"the train_timesteps={steps} of {settings.prior}")


def check_tune_sweep(base: Settings, sweep: Mapping[str, list[Any]],
                     train_timesteps: int) -> None:
    """Every candidate of the ``tune`` sweep (its base, the floor method's variant, with
    one swept value) is a valid setting for the garment's prior, which the sweep samples:
    a bad value is refused now, not when its tune job starts, hours into the run."""
    for key, values in sweep.items():
        for value in values:
            candidate = type(base).from_dict({**base.to_dict(), key: value},
                                             where="tune/registration")
            if candidate.sample_steps > train_timesteps:
                raise ConfigError(f"tune/registration/{key}: sample_steps="
                                  f"{candidate.sample_steps} exceeds the prior's "
                                  f"train_timesteps={train_timesteps}")


def capture_garments(config: Mapping[str, Any]) -> dict[str, str]:
    """Garment -> the ``source: ingest`` garment whose frames are its test set
    (``garments/<name>/test_frames``), checked."""
    return linked_ingest_garments(config, "test_frames")


def training_capture_garments(config: Mapping[str, Any]) -> dict[str, str]:
    """Garment -> the ``source: ingest`` garment whose frames (registered real captures)
    join its training set (``garments/<name>/train_frames``), checked: a garment's frames
    are trained on or tested, never both."""
    trained = linked_ingest_garments(config, "train_frames")
    tested = capture_garments(config)
    for garment, frames in trained.items():
        where = f"garments/{garment}/train_frames"
        if frames in tested.values():
            raise ConfigError(f"{where}: {frames!r} is also test_frames of "
                              f"{sorted(g for g, c in tested.items() if c == frames)[0]!r}; "
                              "a frame is trained on or tested, not both")
        if frames in tested:
            raise ConfigError(f"{where}: {frames!r} has test_frames of its own")
        if garment in tested.values():
            raise ConfigError(f"{where}: {garment!r} is only another garment's test frames")
    return trained


def linked_ingest_garments(config: Mapping[str, Any], key: str) -> dict[str, str]:
    """Garment -> the other garment its ``key`` names, which must have source ingest and
    no ``key`` of its own."""
    garments = config.get("garments", {})
    linked = {name: spec[key] for name, spec in garments.items() if spec.get(key) is not None}
    for garment, other in linked.items():
        where = f"garments/{garment}/{key}"
        if other not in garments or other == garment:
            raise ConfigError(f"{where}: {other!r} must name another garment of this config "
                              f"(garments: {sorted(garments)})")
        if garments[other].get("source") != "ingest":
            raise ConfigError(f"{where}: {other!r} has source "
                              f"{garments[other].get('source')!r}; {key.replace('_', ' ')} "
                              "are a garment with source ingest")
        if other in linked:
            raise ConfigError(f"{where}: {other!r} has {key} of its own")
    return linked


def run_garments(config: Mapping[str, Any]) -> list[str]:
    """The garments a run trains and evaluates, sorted: all but those that are only another
    garment's test or training frames."""
    linked = {*capture_garments(config).values(), *training_capture_garments(config).values()}
    return sorted(set(config.get("garments", {})) - linked)


def garment_subjects(config: Mapping[str, Any], garment: str) -> list[str]:
    """A simulated garment's mannequins: ``garments/<name>/subjects``, else
    ``simulation/subjects``."""
    default = config.get("simulation", {}).get("subjects", ["subject_00"])
    return list(config["garments"][garment].get("subjects", default))


def check_subjects(config: Mapping[str, Any], blocks: Mapping[str, Settings]) -> None:
    """Each simulated garment's subjects cover splits/subjects, and the cross-subject study
    has two or more on each of its garments (an ingested garment's are known once it is
    split)."""
    garments = config.get("garments", {})
    simulated = {g: set(garment_subjects(config, g)) for g in garments
                 if garments[g].get("source") == "simulate"}
    listed = sorted(g for g in garments if "subjects" in garments[g] and g not in simulated)
    if listed:  # an ingested garment's subjects are its frames' subject column
        raise ConfigError(f"garments/{listed[0]}/subjects: only for source simulate (an "
                          "ingested garment's subjects come from its frames table)")
    for garment, subjects in simulated.items():
        missing = sorted(set(blocks["splits"].subjects) - subjects)
        if missing:
            raise ConfigError(f"splits/subjects: {missing[0]!r} is not simulated for "
                              f"{garment} ({subject_key(garments, garment)}: "
                              f"{sorted(subjects)})")
    experiments = blocks["experiments"]
    if not experiments.cross_subject:
        return
    for garment in experiments.garments or list(garments):
        if garment in simulated and len(simulated[garment]) < 2:
            raise ConfigError(f"experiments/cross_subject: {garment} has "
                              f"{len(simulated[garment])} subject "
                              f"({subject_key(garments, garment)}); the cross-subject study "
                              "needs at least 2")


def check_split_clips(config: Mapping[str, Any], blocks: Mapping[str, Settings]) -> None:
    """The clips that splits/extrapolation_clips and validation_clips move out of the
    interpolation set are simulated for every simulated garment (the split job would stop
    on them after the simulation; an ingested garment's clips are its frames table's), and
    a simulated user template is of a kind that can be simulated."""
    from clothreg.sim.settings import DEFAULT_PATTERN, TEMPLATE_KINDS, kind_of

    garments, splits = config.get("garments", {}), blocks["splits"]
    for garment in run_garments(config):
        if garments[garment].get("source") != "simulate":
            continue
        kind = kind_of(garments[garment].get("pattern", DEFAULT_PATTERN))
        if garments[garment].get("template") and kind not in TEMPLATE_KINDS:
            raise ConfigError(f"garments/{garment}/pattern: only T-shirt templates can be "
                              "simulated (the pattern names the cloth: a T-shirt's)")
        simulated = blocks["simulation"].simulated_clips(kind)
        for key in ("extrapolation_clips", "validation_clips"):
            missing = sorted(set(getattr(splits, key)) - simulated)
            if missing:
                raise ConfigError(f"splits/{key}: {missing[0]!r} is not simulated for "
                                  f"{garment} (a {kind}: {sorted(simulated)})")


def subject_key(garments: Mapping[str, Any], garment: str) -> str:
    """Where a garment's subjects come from, for messages."""
    return (f"garments/{garment}/subjects" if "subjects" in garments[garment]
            else "simulation/subjects")


def prior_variant_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """Each ``prior_variants`` entry: the prior block with its keys overridden, checked."""
    from clothreg.prior.settings import PriorSettings

    return {name: PriorSettings.from_dict({**config.get("prior", {}), **overrides},
                                          where=f"prior_variants/{name}")
            for name, overrides in config.get("prior_variants", {}).items()}


# Where a job runs, not what it computes: a rule gives `threads` as --threads {threads}
# (which Snakemake lowers to --cores without a rerun), and a stage logs the count it ran
# with. In a job's settings a change of it would rerun the job and every job after it.
PLACEMENT_KEYS = ("threads",)


def job_block(block: Mapping[str, Any], leave_out: Collection[str] = (),
              only: Collection[str] | None = None) -> dict[str, Any]:
    """The part of a config block that one job reads: all of it but ``leave_out`` (or only
    the keys ``only``), never :data:`PLACEMENT_KEYS`. The workflow gives a job this as its
    ``--settings`` (common.smk) and the job logs the same keys to MLflow, so that neither
    a rerun nor a run's record follows a key the job does not read."""
    return {k: v for k, v in block.items() if k not in leave_out and k not in PLACEMENT_KEYS
            and (only is None or k in only)}


def parse_json_object(text: str, where: str) -> dict[str, Any]:
    """A JSON object given on the command line (``--settings``), or :class:`ConfigError`."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where}: not valid JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: must be a JSON object {{...}}, got a "
                          f"{type(value).__name__}")
    return value


def refuse_unknown_keys(values: Mapping[str, Any], settings_class: type, where: str) -> None:
    """Raise :class:`ConfigError` for keys that are not fields of the settings dataclass,
    so that a typo never runs silently with a default."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(settings_class)})
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}")


def typed_values(values: Any, settings_class: type, where: str) -> dict[str, Any]:
    """``values`` checked against the fields of a settings dataclass: unknown keys and
    values of the wrong type (``"tau": "2"``, a NaN rate) raise :class:`ConfigError`.

    Lists become tuples for ``tuple[...]`` fields; nothing else is converted, so that a
    string is never silently read as a number.
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where}: must be a mapping of settings, got {values!r}")
    refuse_unknown_keys(values, settings_class, where)
    hints = typing.get_type_hints(settings_class)
    return {name: _typed(value, hints[name], f"{where}.{name}") for name, value in values.items()}


def _typed(value: Any, hint: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        return _typed(value, hint, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_typed(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    expected = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if hint not in expected:
        return value
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is str:
        ok = isinstance(value, str)
    else:
        kind = numbers.Integral if hint is int else numbers.Real
        ok = isinstance(value, kind) and not isinstance(value, bool)
        if ok and not math.isfinite(value):
            raise ConfigError(f"{where}: {value!r} is not a finite number")
    if not ok:
        raise ConfigError(f"{where}: expected {expected[hint]}, got {value!r} "
                          f"({type(value).__name__})")
    return value


@dataclasses.dataclass(frozen=True)
class Range:
    """Allowed values of a numeric setting, in the terms of the JSON schema (minimum,
    maximum, exclusiveMinimum, exclusiveMaximum), so that a test can compare the two."""

    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: float | None = None
    exclusive_maximum: float | None = None

    def problem(self, value: float) -> str | None:
        if self.minimum is not None and value < self.minimum:
            return f"must be >= {self.minimum}"
        if self.maximum is not None and value > self.maximum:
            return f"must be <= {self.maximum}"
        if self.exclusive_minimum is not None and value <= self.exclusive_minimum:
            return f"must be > {self.exclusive_minimum}"
        if self.exclusive_maximum is not None and value >= self.exclusive_maximum:
            return f"must be < {self.exclusive_maximum}"
        return None

    def schema_keywords(self) -> dict[str, float]:
        names = {"minimum": "minimum", "maximum": "maximum",
                 "exclusive_minimum": "exclusiveMinimum",
                 "exclusive_maximum": "exclusiveMaximum"}
        return {names[k]: v for k, v in dataclasses.asdict(self).items() if v is not None}


def check_ranges(settings: Any, ranges: Mapping[str, Range], where: str) -> None:
    """Raise :class:`ConfigError` for the first field outside its :class:`Range` (every
    entry of a tuple field is checked)."""
    for name, allowed in ranges.items():
        value = getattr(settings, name)
        for item in value if isinstance(value, tuple) else (value,):
            problem = allowed.problem(item)
            if problem:
                raise ConfigError(f"{where}.{name}: {value!r} {problem}")


SettingsT = TypeVar("SettingsT", bound="Settings")


class Settings:
    """Base of every config block's typed settings (subclasses are dataclasses).

    One way in for a block, from YAML, the CLI's ``--settings`` JSON or a saved model:
    :meth:`from_dict` refuses unknown keys and values of the wrong type or outside
    ``RANGES`` with a :class:`ConfigError` naming the key, and nested blocks whose field
    type is a ``Settings`` class are built the same way. ``BLOCK`` names the block in
    messages; ``CHOICES`` gives the allowed names of string fields; ``BOOKKEEPING`` lists
    the fields left out of :meth:`fingerprint` (cadence, threads, device: what a resumed
    job may change without changing its result).
    """

    BLOCK: ClassVar[str] = "settings"
    RANGES: ClassVar[Mapping[str, Range]] = {}
    CHOICES: ClassVar[Mapping[str, tuple[str, ...]]] = {}  # the schema's enums
    BOOKKEEPING: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def from_dict(cls: type[SettingsT], values: Mapping[str, Any] | None = None,
                  where: str | None = None) -> SettingsT:
        where = where or cls.BLOCK
        typed = typed_values(dict(values or {}), cls, where)
        hints = typing.get_type_hints(cls)
        for name, value in typed.items():
            nested = hints[name]
            if isinstance(nested, type) and issubclass(nested, Settings) \
                    and not isinstance(value, nested):
                typed[name] = nested.from_dict(value, f"{where}.{name}")
        settings = cls(**typed)
        settings.check(where)
        return settings

    @classmethod
    def from_json(cls: type[SettingsT], text: str | None,
                  where: str = "--settings") -> SettingsT:
        """The one parser of a command's ``--settings``: a JSON object of this block."""
        return cls.from_dict(parse_json_object(text, where) if text else {},
                             f"{where}: {cls.BLOCK}")

    def check(self, where: str | None = None) -> None:
        where = where or self.BLOCK
        check_ranges(self, self.RANGES, where)
        for name, allowed in self.CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{where}.{name}: {getattr(self, name)!r}; expected one of "
                                  f"{list(allowed)}")
        self.check_values(where)

    def check_values(self, where: str) -> None:
        """Checks across fields, beyond ``RANGES`` (a subclass's hook)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (tuples as lists, nested blocks as dicts)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def replace(self: SettingsT, **changes: Any) -> SettingsT:
        """A copy with some fields changed, checked like :meth:`from_dict`."""
        return type(self).from_dict({**self.to_dict(), **changes}, self.BLOCK)

    def fingerprint(self, *extra: Any) -> str:
        """A hash of the fields that change a result (all but ``BOOKKEEPING``), and of
        ``extra`` (e.g. the input data's own fingerprint)."""
        kept = {k: v for k, v in self.to_dict().items() if k not in self.BOOKKEEPING}
        text = json.dumps([kept, *extra], sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_device(name: str, where: str) -> None:
    if not DEVICE_PATTERN.fullmatch(name):
        raise ConfigError(f"{where}: device {name!r} is not one of auto, cpu, cuda, cuda:N, "
                          "mps")


def _yaml_problem(error: yaml.YAMLError) -> str:
    """Where and what, in one line (PyYAML's own message spans several, with a caret)."""
    mark, problem = getattr(error, "problem_mark", None), getattr(error, "problem", None)
    if mark is None or problem is None:
        return " ".join(str(error).split())
    return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    try:
        config = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({_yaml_problem(exc)})") from exc
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: config must be a mapping")
    try:
        return validate_config(config)
    except ConfigError as exc:
        raise ConfigError(f"{path}: invalid config: {exc}") from exc
