"""A garment bundle: everything ``clothreg register --model`` needs, without a results tree.

A folder ``<garment>.clothreg/`` (safetensors and JSON only, nothing pickled)::

    bundle.json           format, version, garment, fingerprint of the training data,
                          registration settings (the run's ``ours`` variant), SyNoRiM
                          inference settings, seed, and the SHA-256 of every file below
    prior/                the variant's prior folder, ``models/<garment>/<prior>/``
                          (model.safetensors, config.json, layout.safetensors: the UV
                          layout Φ/Ψ and the mean shape)
    synorim/              the SyNoRiM model folder (model.safetensors, config.json)
    template.safetensors  the normalised template: mean shape, faces and UV wedges

The model folders are copied as they are (:mod:`clothreg.io.model_folder`), so the loaders
of the prior and of SyNoRiM read them unchanged. Version 2: model folders of format 2.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clothreg.atomic import atomic_dir, atomic_path, save_json
from clothreg.coarse.settings import InferSettings
from clothreg.errors import ConfigError, InputError
from clothreg.io.read import read_json, reading
from clothreg.registration.settings import RegistrationSettings
from clothreg.template import Template

BUNDLE_FORMAT = "clothreg-bundle"
BUNDLE_VERSION = 2
BUNDLE_FILE = "bundle.json"
TEMPLATE_FILE = "template.safetensors"
PRIOR_FILES = ("config.json", "model.safetensors", "layout.safetensors")
SYNORIM_FILES = ("config.json", "model.safetensors")
TEMPLATE_ARRAYS = ("vertices", "faces", "uvs", "face_wedges", "wedge_vertex")


@dataclass(frozen=True, eq=False)
class Bundle:
    """A loaded garment bundle (see the module docstring)."""

    path: Path
    garment: str
    fingerprint: str
    prior: Any  # clothreg.prior.model.DiffusionPrior
    synorim: Any  # clothreg.coarse.synorim.Synorim
    template: Template  # normalised mean shape with the template's UV wedges
    settings: RegistrationSettings
    synorim_params: InferSettings
    seed: int
    meta: dict[str, Any]


def sha256(path: str | os.PathLike[str]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def run_inputs(run_dir: str | os.PathLike[str], garment: str,
               prior: str = "prior") -> dict[str, Path]:
    """Every file and folder of a run that :func:`export_bundle` reads (and so no output may
    be, hold or lie in): the garment's prior ``models/<garment>/<prior>/``, SyNoRiM, the
    normalised data, the UV layout and maps, the split table and the training scans."""
    run = Path(run_dir)
    return {"prior": run / "models" / garment / prior,
            "synorim": run / "models" / garment / "synorim",
            "normalized": run / "normalized" / garment,
            "layout": run / "uv" / garment / "layout.safetensors",
            "maps": run / "uv" / garment / "maps.npy",
            "splits": run / "splits" / f"{garment}.parquet",
            "scans": run / "scans" / garment / "train.npz"}


def training_fingerprint(run_dir: str | os.PathLike[str], garment: str) -> str:
    """A hash of the data the prior (maps) and SyNoRiM (scans, frames) were trained on."""
    from clothreg.coarse.data import load_training_data
    from clothreg.coarse.train import data_fingerprint as synorim_data
    from clothreg.io.read import load_maps
    from clothreg.prior.train import data_fingerprint as prior_data
    from clothreg.uv.layout import UVLayout

    read = run_inputs(run_dir, garment)
    layout = UVLayout.load(read["layout"])
    maps = load_maps(read["maps"], layout.resolution)
    data = load_training_data(read["normalized"], read["splits"], read["scans"])
    text = json.dumps({"prior": prior_data(maps), "synorim": synorim_data(data)},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_template(path: str | os.PathLike[str], template: Template) -> None:
    from safetensors.numpy import save_file

    arrays = {name: np.ascontiguousarray(getattr(template, name)) for name in TEMPLATE_ARRAYS}
    with atomic_path(path) as tmp:
        save_file(arrays, str(tmp), metadata={"clothreg": "bundle template"})


def load_template(path: str | os.PathLike[str]) -> Template:
    from safetensors.numpy import load_file

    with reading(path, "bundle template"):
        arrays = load_file(str(path))
        return Template(**{name: arrays[name] for name in TEMPLATE_ARRAYS})


def export_bundle(run_dir: str | os.PathLike[str], garment: str, out: str | os.PathLike[str],
                  settings: RegistrationSettings, synorim_params: InferSettings, seed: int,
                  overwrite: bool = False,
                  settings_where: str = "registration settings") -> dict[str, Any]:
    """Write the bundle of one garment of a finished run; returns its ``bundle.json``
    (``settings_where`` names where ``settings`` came from, in messages)."""
    from clothreg.coarse.train import load_model
    from clothreg.prior.model import load_prior

    check_bundle_inputs(settings, settings_where)
    run = Path(run_dir)
    read = run_inputs(run, garment, settings.prior)  # the variant's own prior
    if not read["prior"].is_dir():
        raise InputError(f"{read['prior']}: no such prior folder (the variant's prior "
                         f"{settings.prior!r}); train it, or give a variant of another prior")
    template = Template.from_obj(read["normalized"] / "template.obj")
    prior = load_prior(read["prior"])  # refuse a broken run before writing anything
    prior.check_sample_steps(settings.sample_steps, settings_where)  # a bundle that could run
    load_model(read["synorim"])
    if prior.layout.n_vertices != template.n_vertices:
        raise InputError(f"{read['prior']}: {prior.layout.n_vertices} vertices, the "
                         f"template has {template.n_vertices}")
    meta = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "garment": garment,
            "run": run.name, "fingerprint": training_fingerprint(run, garment),
            "registration": asdict(settings), "synorim": synorim_params.to_dict(), "seed": seed}
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for part, names in (("prior", PRIOR_FILES), ("synorim", SYNORIM_FILES)):
            (tmp / part).mkdir()
            for name in names:
                shutil.copyfile(read[part] / name, tmp / part / name)
        save_template(tmp / TEMPLATE_FILE, template)
        meta["sha256"] = {name: sha256(tmp / name) for name in bundle_files()}
        save_json(tmp / BUNDLE_FILE, meta)
    return meta


def check_bundle_inputs(settings: RegistrationSettings, where: str) -> None:
    """A bundle carries SyNoRiM, and ``register --model`` takes its early targets from
    ``--coarse`` or ``--keypoints FILE``: a variant of another coarse method would register
    with SyNoRiM's targets, and one of ground-truth keypoints, which scans lack, likewise."""
    if settings.coarse != "synorim":
        raise ConfigError(f"{where}: coarse method {settings.coarse!r}: a bundle carries "
                          "SyNoRiM, and register --model takes its coarse targets from "
                          "--coarse (synorim, none or a mesh), not from the variant")
    if settings.keypoints > 0:
        raise ConfigError(f"{where}: keypoints {settings.keypoints}: ground-truth keypoints "
                          "exist only for simulated frames; register --model takes a user's "
                          "keypoints from --keypoints FILE, not from the variant")


# bundle.json's entries and their JSON types: a hand-edited file is refused in one line.
META_TYPES = {"garment": str, "fingerprint": str, "registration": dict, "synorim": dict,
              "seed": int, "sha256": dict}
JSON_TYPES = {str: "a string", int: "an integer", dict: "an object"}


def bundle_files() -> list[str]:
    """The files of a bundle that ``bundle.json`` holds the SHA-256 of."""
    return [*(f"prior/{n}" for n in PRIOR_FILES), *(f"synorim/{n}" for n in SYNORIM_FILES),
            TEMPLATE_FILE]


def check_meta_structure(meta: dict[str, Any], path: Path) -> None:
    for key, kind in META_TYPES.items():
        value = meta.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise InputError(f"{path}: {key!r} must be {JSON_TYPES[kind]}, got {value!r}")
    digests = meta["sha256"]
    # Every file is hashed, so that removing an entry cannot skip the check of its file.
    if sorted(digests) != sorted(bundle_files()) or not all(
            isinstance(d, str) for d in digests.values()):
        raise InputError(f"{path}: 'sha256' must map {bundle_files()} to hex digests")


def read_bundle_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``bundle.json`` of a bundle folder, its format, version and file hashes checked."""
    path = Path(path)
    if not (path / BUNDLE_FILE).is_file():
        raise InputError(f"{path}: not a clothreg bundle (no {BUNDLE_FILE}; make one with "
                         "clothreg export-model)")
    meta = read_json(path / BUNDLE_FILE, "bundle description")
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        raise InputError(f"{path / BUNDLE_FILE}: not a clothreg bundle description")
    if meta.get("version") != BUNDLE_VERSION:
        raise InputError(f"{path / BUNDLE_FILE}: bundle version {meta.get('version')!r}; this "
                         f"clothreg reads version {BUNDLE_VERSION} (export the model again)")
    check_meta_structure(meta, path / BUNDLE_FILE)
    for name, digest in meta["sha256"].items():
        if not (path / name).is_file():
            raise InputError(f"{path / name}: missing from the bundle")
        if sha256(path / name) != digest:
            raise InputError(f"{path / name}: corrupt (its SHA-256 differs from "
                             f"{BUNDLE_FILE}'s)")
    return meta


def load_bundle(path: str | os.PathLike[str], overrides: Mapping[str, Any] | None = None,
                where: str = "--settings: variant") -> Bundle:
    """Load a bundle folder; ``overrides`` (named ``where`` in messages) replace keys of its
    registration settings, checked before the models are loaded onto their device."""
    from clothreg.coarse.train import load_model
    from clothreg.device import resolve_device
    from clothreg.prior.model import load_prior

    path = Path(path)
    meta = read_bundle_meta(path)
    settings = RegistrationSettings.from_dict(meta["registration"],
                                              where=f"{path / BUNDLE_FILE}: registration")
    synorim_params = InferSettings.from_dict(meta["synorim"],
                                             where=f"{path / BUNDLE_FILE}: synorim")
    if overrides:
        settings = RegistrationSettings.from_dict({**settings.to_dict(), **overrides}, where)
        check_bundle_inputs(settings, where)
    prior = load_prior(path / "prior", device=resolve_device(settings.device))
    prior.check_sample_steps(settings.sample_steps, where if overrides else
                             f"{path / BUNDLE_FILE}: registration")
    template = load_template(path / TEMPLATE_FILE)
    if template.n_vertices != prior.layout.n_vertices:
        raise InputError(f"{path / TEMPLATE_FILE}: {template.n_vertices} vertices, the "
                         f"prior's layout has {prior.layout.n_vertices}")
    return Bundle(path=path, garment=meta["garment"], fingerprint=meta["fingerprint"],
                  prior=prior.requires_grad_(False),
                  synorim=load_model(path / "synorim").to(prior.device),  # the prior's device
                  template=template, settings=settings, synorim_params=synorim_params,
                  seed=meta["seed"], meta=meta)
