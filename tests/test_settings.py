"""Every config block has one typed settings class; its defaults and bounds are the
schema's, and the shipped configs build into them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from clothreg.coarse.settings import SynorimSettings
from clothreg.config import (
    BLOCK_SETTINGS,
    Range,
    Settings,
    config_settings,
    settings_class,
    validate_config,
)
from clothreg.errors import ConfigError
from clothreg.registration.settings import RegistrationBlock

REPO = Path(__file__).resolve().parents[1]
SCHEMA = yaml.safe_load((REPO / "workflow/schemas/config.schema.yaml").read_text())
# Top-level mappings that are not settings blocks: per-garment maps the schema checks, and
# the per-name prior overrides that check_config_values builds into PriorSettings.
NOT_BLOCKS = {"garments", "user_scans", "prior_variants"}
BOUNDS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum")
MINIMAL = {"run": "x", "garments": {"g": {"source": "simulate", "pattern": "skirt1"}}}


def _resolve(spec: dict) -> dict:
    return SCHEMA["$defs"][spec["$ref"].split("/")[-1]] if "$ref" in spec else spec


def test_every_block_of_the_schema_has_a_settings_class():
    blocks = {k for k, v in SCHEMA["properties"].items() if v.get("type") == "object"}
    assert set(BLOCK_SETTINGS) == blocks - NOT_BLOCKS
    for block in BLOCK_SETTINGS:
        assert issubclass(settings_class(block), Settings), block


@pytest.mark.parametrize("block", sorted(BLOCK_SETTINGS))
def test_schema_defaults_are_the_settings_defaults(block):
    """The schema's defaults, filled in as the workflow fills them, build the very
    settings that the class's own defaults do; and both name the same keys."""
    cls = settings_class(block)
    filled = validate_config(yaml.safe_load(yaml.safe_dump(MINIMAL)))
    assert cls.from_dict(filled.get(block, {}), block) == cls(), block
    assert set(cls().to_dict()) == set(SCHEMA["properties"][block].get("properties", {}))


def _flat_ranges(cls: type[Settings]) -> dict[str, Range]:
    """A class's bounds; a flat block (SyNoRiM's) gathers those of its parts."""
    ranges = dict(cls.RANGES)
    if cls is SynorimSettings:
        defaults = SynorimSettings()
        keys = set(defaults.to_dict())
        for part in (defaults.model, defaults.train, defaults.infer):
            ranges |= {k: r for k, r in type(part).RANGES.items() if k in keys}
    return ranges


def _sections(cls: type[Settings], spec: dict, where: str):
    """(where, settings class, schema section) of a block and of its nested blocks."""
    yield where, cls, spec
    if cls is SynorimSettings:
        return
    defaults = cls()
    for f in dataclasses.fields(cls):
        nested = getattr(defaults, f.name)
        if isinstance(nested, Settings) and f.name in spec.get("properties", {}):
            yield from _sections(type(nested), _resolve(spec["properties"][f.name]),
                                 f"{where}.{f.name}")


def _all_sections():
    for block in sorted(BLOCK_SETTINGS):
        yield from _sections(settings_class(block), SCHEMA["properties"][block], block)


@pytest.mark.parametrize("where,cls,spec", list(_all_sections()),
                         ids=[w for w, _, _ in _all_sections()])
def test_settings_classes_and_schema_bound_the_same_values(where, cls, spec):
    in_schema = {}
    for name, sub in spec.get("properties", {}).items():
        sub = sub.get("items", sub) if sub.get("type") == "array" else sub
        options = sub.get("anyOf", [sub])
        bounds = {k: o[k] for o in options for k in BOUNDS if k in o}
        if bounds:
            in_schema[name] = bounds
    in_class = {name: r.schema_keywords() for name, r in _flat_ranges(cls).items()}
    assert in_class == in_schema, where


@pytest.mark.parametrize("where,cls,spec", list(_all_sections()),
                         ids=[w for w, _, _ in _all_sections()])
def test_settings_classes_and_schema_allow_the_same_names(where, cls, spec):
    in_schema = {name: sub["enum"] for name, sub in spec.get("properties", {}).items()
                 if "enum" in sub}
    assert {name: list(names) for name, names in cls.CHOICES.items()} == in_schema, where


@pytest.mark.parametrize("name", sorted(p.stem for p in (REPO / "config").glob("*.yaml")))
def test_every_shipped_config_builds_its_settings(name):
    config = validate_config(yaml.safe_load((REPO / "config" / f"{name}.yaml").read_text()))
    blocks = config_settings(config)
    registration = blocks["registration"]
    assert isinstance(registration, RegistrationBlock)
    for variant in registration.variants:
        assert registration.variant(variant).sample_steps >= 1


def test_settings_refuse_unknown_keys_bad_types_and_bad_json():
    cls = settings_class("uv")
    with pytest.raises(ConfigError, match=r"uv: unknown keys \['resolutoin'\]"):
        cls.from_dict({"resolutoin": 64})
    with pytest.raises(ConfigError, match=r"uv\.resolution: expected an integer, got '64'"):
        cls.from_dict({"resolution": "64"})
    with pytest.raises(ConfigError, match=r"uv\.resolution: 4 must be >= 8"):
        cls.from_dict({"resolution": 4})
    with pytest.raises(ConfigError, match="--settings: not valid JSON"):
        cls.from_json("{resolution: 64}")
    with pytest.raises(ConfigError, match="--settings: must be a JSON object"):
        cls.from_json("[64]")
    assert cls.from_json(None) == cls()


def test_nested_blocks_are_built_and_named_in_messages():
    scans = settings_class("scans").from_dict({"rig": {"width": 64}, "noise": {"gaussian": [2]}})
    assert scans.rig.width == 64 and scans.noise.gaussian == (2,)
    with pytest.raises(ConfigError, match=r"scans\.rig\.fx: 0 must be > 0"):
        settings_class("scans").from_dict({"rig": {"fx": 0}})
    with pytest.raises(ConfigError, match=r"registration/variants/ours: tau=60"):
        RegistrationBlock.from_dict({"variants": {"ours": {"tau": 60}}})


def test_registration_defaults_may_leave_a_cross_check_to_the_variants():
    block = RegistrationBlock.from_dict({"defaults": {"sample_steps": 10},
                                         "variants": {"ours": {"tau": 5}}})
    assert block.variant("ours").sample_steps == 10 and block.variant("ours").tau == 5
    longer = RegistrationBlock.from_dict({"defaults": {"sample_steps": 100},
                                          "variants": {"ours": {"tau": 60}}})
    assert longer.variant("ours").tau == 60
    with pytest.raises(ConfigError, match=r"registration/variants/plain: tau=20"):
        RegistrationBlock.from_dict({"defaults": {"sample_steps": 10},
                                     "variants": {"plain": {}}})
    with pytest.raises(ConfigError, match=r"registration/defaults\.rho: 0 must be > 0"):
        RegistrationBlock.from_dict({"defaults": {"rho": 0}})


def test_settings_round_trip_and_fingerprint_ignores_bookkeeping():
    for block in BLOCK_SETTINGS:
        cls = settings_class(block)
        assert cls.from_dict(cls().to_dict()) == cls(), block
    prior = settings_class("prior")()
    assert prior.replace(threads=8).fingerprint() == prior.fingerprint()
    assert prior.replace(lr=0.5).fingerprint() != prior.fingerprint()


def test_every_command_reads_settings_through_the_one_parser():
    """No command parses --settings JSON by hand (one message for every command)."""
    for path in (REPO / "src/clothreg/commands").glob("*.py"):
        text = path.read_text()
        assert "json.loads" not in text, path.name
