"""One folder format for every trained model, and one training checkpoint (after
diffusers' ConfigMixin/ModelMixin: a config that rebuilds the model, plus its tensors).

A model folder (``models/<garment>/<model>/``)::

    config.json        {"format": "clothreg-model", "format_version", "kind",
                        "fingerprint", "config": what rebuilds the model,
                        "training": what the training reported (never read back)}
    model.safetensors  the tensors (a network's state dict, PCA's arrays); its metadata
                       repeats the kind and the fingerprint, so a weights file and a
                       config.json of two different trainings are refused together

The fingerprint is a hash of what defines the model (settings, seed, training data).
A training checkpoint (``checkpoints/last.pt``, read with ``weights_only=True``) carries
the same fingerprint, and :func:`resume` returns it only for the same one: other
settings or data train from step 0. Folders and checkpoints of another format version
are refused with one line that says to train again.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clothreg.atomic import atomic_path, save_json
from clothreg.errors import InputError
from clothreg.io.read import describe, read_json, reading

MODEL_FORMAT = "clothreg-model"
FORMAT_VERSION = 2  # 1: the prior's own config.json (the other models had no version)
CHECKPOINT_VERSION = 2  # 1: the prior's and baselines' checkpoints (SyNoRiM: none)
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CHECKPOINT_FILE = "checkpoints/last.pt"
# kind -> (name in messages, the command that trains it)
KINDS = {"prior": ("prior", "train-prior"), "synorim": ("SyNoRiM", "train-synorim"),
         "vae": ("VAE", "train-baseline --method vae"),
         "3dcoded": ("3D-CODED", "train-baseline --method 3dcoded"),
         "pca": ("PCA model", "train-baseline --method pca")}


def fingerprint(**parts: Any) -> str:
    """A short hash of ``parts`` (JSON, keys sorted): what a model's training depends on."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ModelFolder:
    """A model folder as read by :func:`load_model_folder`."""

    path: Path
    kind: str
    fingerprint: str
    config: dict[str, Any]
    tensors: dict[str, Any]  # torch tensors, or numpy arrays for framework="numpy"
    training: dict[str, Any] = field(default_factory=dict)

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    def load_into(self, module: Any) -> Any:
        """``module`` (built from :attr:`config`) holding the tensors, in eval mode."""
        try:
            missing, unexpected = module.load_state_dict(self.tensors, strict=False)
        except RuntimeError as exc:  # a tensor of another shape
            raise InputError(f"{self.path / WEIGHTS_FILE}: weights do not match "
                             f"{CONFIG_FILE} ({describe(exc)})") from exc
        if missing or unexpected:
            raise InputError(f"{self.path / WEIGHTS_FILE}: weights do not match {CONFIG_FILE} "
                             f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        return module.eval()


def _tensors_to_save(tensors: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The safetensors writer for the tensors (numpy or torch) and contiguous copies."""
    if all(isinstance(value, np.ndarray) for value in tensors.values()):
        from safetensors.numpy import save_file

        return save_file, {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    from safetensors.torch import save_file

    return save_file, {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def save_model_folder(folder: str | os.PathLike[str], kind: str, config: dict[str, Any],
                      tensors: Mapping[str, Any], fingerprint: str,
                      training: dict[str, Any] | None = None) -> None:
    """Write ``config.json`` then ``model.safetensors`` (each atomically) into ``folder``.

    The weights come last because the workflow's later stages ask for them: a job killed
    before they are in place is rerun (see the train stages' write order)."""
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}")
    folder = Path(folder)
    save_file, contiguous = _tensors_to_save(tensors)
    metadata = {"clothreg": kind, "fingerprint": fingerprint,
                "format_version": str(FORMAT_VERSION)}
    save_json(folder / CONFIG_FILE, {"format": MODEL_FORMAT, "format_version": FORMAT_VERSION,
                                     "kind": kind, "fingerprint": fingerprint,
                                     "config": config, "training": training or {}})
    with atomic_path(folder / WEIGHTS_FILE) as tmp:
        save_file(contiguous, str(tmp), metadata=metadata)


def load_model_folder(folder: str | os.PathLike[str], kind: str,
                      framework: str = "pt") -> ModelFolder:
    """Read a folder of :func:`save_model_folder`; ``framework``: "pt" (torch) or "numpy"."""
    from safetensors import safe_open

    folder = Path(folder)
    name, command = KINDS[kind]
    config_path, weights_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for path in (config_path, weights_path):
        if not path.is_file():
            raise InputError(f"{folder}: missing {path.name} (not a trained {name} folder; "
                             f"run clothreg {command})")
    meta = read_json(config_path, f"{name} config")
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION \
            or meta.get("format") != MODEL_FORMAT:
        version = meta.get("format_version") if isinstance(meta, dict) else None
        raise InputError(f"{config_path}: not a {name} folder of this clothreg (format "
                         f"version {version}, this one reads {FORMAT_VERSION}); train it "
                         f"again (clothreg {command})")
    if meta.get("kind") != kind:
        raise InputError(f"{config_path}: a {meta.get('kind')!r} model, not a {name}")
    with reading(config_path, f"{name} config"):
        stamp, config = str(meta["fingerprint"]), dict(meta["config"])
        training = dict(meta.get("training") or {})
    with reading(weights_path, f"{name} weights"), \
            safe_open(str(weights_path), framework=framework) as weights:
        tensors = {key: weights.get_tensor(key) for key in weights.keys()}  # noqa: SIM118 (not iterable)
        written_for = (weights.metadata() or {}).get("fingerprint")
    if written_for != stamp:
        raise InputError(f"{weights_path}: not the weights {CONFIG_FILE} describes "
                         f"(fingerprint {written_for}, {CONFIG_FILE} {stamp}); train it "
                         f"again (clothreg {command})")
    return ModelFolder(folder, kind, stamp, config, tensors, training)


def save_checkpoint(path: str | os.PathLike[str], fingerprint: str, step: int,
                    **state: Any) -> None:
    """A training state (tensors and plain containers) under ``fingerprint``, atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save({"version": CHECKPOINT_VERSION, "fingerprint": fingerprint, "step": step,
                    **state}, tmp)


def resume(path: str | os.PathLike[str] | None, fingerprint: str, what: str,
           device: Any = "cpu") -> dict[str, Any] | None:
    """The state saved at ``path`` for ``fingerprint``; None (train from step 0) when there
    is none or it is of other settings or data. Unreadable or of another version: refused."""
    import torch

    if path is None or not Path(path).is_file():
        return None
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # any unreadable file is reported the same way
        raise InputError(f"{path}: unreadable {what} checkpoint ({describe(exc)})") from exc
    version = state.get("version") if isinstance(state, dict) else None
    if version != CHECKPOINT_VERSION:
        raise InputError(f"{path}: a {what} checkpoint of another clothreg (version "
                         f"{version}, this one reads {CHECKPOINT_VERSION}); delete it to "
                         "train again from step 0")
    if state.get("fingerprint") != fingerprint:
        print(f"{path}: settings or data changed; training from step 0", file=sys.stderr)
        return None
    print(f"resuming {what} from step {int(state['step'])} ({path})", file=sys.stderr)
    return state
