"""One model-folder format (config.json + model.safetensors + fingerprint) and one
training checkpoint for every model: round trips, damaged folders, older layouts."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import grid_template

from clothreg.errors import InputError
from clothreg.io.model_folder import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    fingerprint,
    resume,
    save_checkpoint,
    save_model_folder,
)

TEMPLATE = grid_template(6)


def _prior():
    from clothreg.prior.model import build_unet
    from clothreg.prior.settings import PriorSettings

    settings = PriorSettings(block_out_channels=(8, 16), norm_num_groups=4)
    torch.manual_seed(0)
    return build_unet(settings, 16), settings


def _synorim():
    from clothreg.coarse.settings import SynorimConfig
    from clothreg.coarse.synorim import Synorim
    from clothreg.coarse.train import default_frame

    center, scale = default_frame(TEMPLATE.vertices)
    torch.manual_seed(0)
    return Synorim(SynorimConfig(n_basis=8, descriptor_dim=8, width=16, layers=2, k=8,
                                 center=center, scale=scale))


def _vae():
    from clothreg.baselines.settings import VAESettings
    from clothreg.baselines.vae import build_vae

    vae = VAESettings.from_dict({"channels": [8, 16], "latent_channels": [4], "groups": 4})
    torch.manual_seed(0)
    return build_vae(vae, 16), vae


def _coded():
    from clothreg.baselines.coded import build_coded
    from clothreg.baselines.settings import CodedSettings

    coded = CodedSettings.from_dict({"latent": 16, "encoder_width": 8, "decoder_width": 32})
    torch.manual_seed(0)
    return build_coded(coded, TEMPLATE.vertices), coded


def _pca():
    from clothreg.baselines.pca import fit_pca

    rng = np.random.default_rng(0)
    frames = TEMPLATE.vertices + rng.normal(scale=3.0, size=(6, *TEMPLATE.vertices.shape))
    return fit_pca(frames, TEMPLATE.vertices, 0.9)


def save_prior_folder(folder):
    from clothreg.prior.model import LAYOUT_FILE, save_prior
    from clothreg.uv.layout import UVLayout

    unet, settings = _prior()
    UVLayout.from_template(TEMPLATE, 16, refine="none").save(folder / LAYOUT_FILE)
    save_prior(folder, unet, settings, 16, "fp-prior", training={"steps": 0})
    return unet


def load_prior_folder(folder):
    from clothreg.prior.model import load_prior

    return load_prior(folder).unet


def save_synorim_folder(folder):
    from clothreg.coarse.train import save_model

    model = _synorim()
    save_model(model, folder, "fp-synorim")
    return model


def load_synorim_folder(folder):
    from clothreg.coarse.train import load_model

    return load_model(folder)


def save_vae_folder(folder):
    from clothreg.uv.layout import UVLayout

    model, vae = _vae()
    UVLayout.from_template(TEMPLATE, 16, refine="none").save(folder / "layout.safetensors")
    # as baselines.stage._train_vae writes it
    save_model_folder(folder, "vae", {"model": vae.model_dict(), "resolution": 16},
                      model.state_dict(), "fp-vae")
    return model


def load_vae_folder(folder):
    from clothreg.baselines.settings import VAESettings
    from clothreg.baselines.solve import load_vae

    return load_vae(folder, VAESettings())[0]


def save_coded_folder(folder):
    model, coded = _coded()
    # as baselines.stage._train_coded writes it
    save_model_folder(folder, "3dcoded", {"model": coded.model_dict(),
                                          "scale_mm": model.scale_mm},
                      model.state_dict(), "fp-coded")
    return model


def load_coded_folder(folder):
    from clothreg.baselines.settings import CodedSettings
    from clothreg.baselines.solve import load_coded

    return load_coded(folder, TEMPLATE.vertices, CodedSettings())[0]


def save_pca_folder(folder):
    prior = _pca()
    prior.save(folder, "fp-pca", training={"variance": 0.9})
    return prior


def load_pca_folder(folder):
    from clothreg.baselines.pca import PCAPrior

    return PCAPrior.load(folder)


KINDS = {"prior": (save_prior_folder, load_prior_folder),
         "synorim": (save_synorim_folder, load_synorim_folder),
         "vae": (save_vae_folder, load_vae_folder),
         "3dcoded": (save_coded_folder, load_coded_folder),
         "pca": (save_pca_folder, load_pca_folder)}


def _arrays(model) -> dict[str, np.ndarray]:
    if hasattr(model, "state_dict"):
        return {k: v.detach().numpy() for k, v in model.state_dict().items()}
    return {k: getattr(model, k) for k in ("mean_shape", "mean", "components",
                                           "explained_variance_ratio")}


@pytest.mark.parametrize("kind", KINDS)
def test_every_model_kind_round_trips(kind, tmp_path):
    save, load = KINDS[kind]
    saved = save(tmp_path)
    loaded = load(tmp_path)
    expected, got = _arrays(saved), _arrays(loaded)
    assert sorted(expected) == sorted(got)
    for name, value in expected.items():
        assert got[name].dtype == value.dtype, name
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    config = json.loads((tmp_path / CONFIG_FILE).read_text())
    assert (config["format"], config["format_version"], config["kind"]) == \
        ("clothreg-model", 2, kind)
    assert config["fingerprint"] == f"fp-{kind.replace('3d', '')}"
    if hasattr(loaded, "training"):
        assert not loaded.training  # eval mode


def test_pca_round_trip_decodes_the_same_shapes(tmp_path):
    prior = save_pca_folder(tmp_path)
    codes = np.random.default_rng(1).normal(size=(3, prior.n_components))
    np.testing.assert_array_equal(load_pca_folder(tmp_path).decode(codes), prior.decode(codes))


def _one_line_error(load, folder, *words: str) -> str:
    with pytest.raises(InputError) as info:
        load(folder)
    message = str(info.value)
    assert "\n" not in message
    for word in words:
        assert word in message, (word, message)
    return message


@pytest.mark.parametrize("kind", KINDS)
def test_missing_or_corrupt_config_is_one_line(kind, tmp_path):
    save, load = KINDS[kind]
    save(tmp_path)
    config = tmp_path / CONFIG_FILE
    text = config.read_text()
    config.write_text(text[: len(text) // 2])
    _one_line_error(load, tmp_path, str(config), "cannot read")
    config.write_text(json.dumps({**json.loads(text), "kind": "other"}))
    _one_line_error(load, tmp_path, str(config), "'other'")
    config.unlink()
    _one_line_error(load, tmp_path, str(tmp_path), "missing config.json", "clothreg train-")


@pytest.mark.parametrize("kind", KINDS)
def test_weights_of_another_training_are_refused(kind, tmp_path):
    save, load = KINDS[kind]
    save(tmp_path)
    config = tmp_path / CONFIG_FILE
    config.write_text(json.dumps({**json.loads(config.read_text()), "fingerprint": "other"}))
    _one_line_error(load, tmp_path, str(tmp_path / WEIGHTS_FILE), "not the weights",
                    "train it again")
    (tmp_path / WEIGHTS_FILE).unlink()
    _one_line_error(load, tmp_path, "missing model.safetensors")


def _old_tensors_file(folder, tensors, metadata=None):
    if all(isinstance(v, np.ndarray) for v in tensors.values()):
        from safetensors.numpy import save_file
    else:
        from safetensors.torch import save_file
    save_file({k: v.contiguous() if torch.is_tensor(v) else v for k, v in tensors.items()},
              str(folder / WEIGHTS_FILE), metadata=metadata)


def old_prior(folder):
    """A prior folder as the code before the common format wrote it."""
    from clothreg.prior.model import unet_kwargs

    save_prior_folder(folder)  # the layout
    unet, settings = _prior()
    _old_tensors_file(folder, unet.state_dict(), {"clothreg": "prior EMA weights"})
    (folder / CONFIG_FILE).write_text(json.dumps({
        "format_version": 1, "resolution": 16, "settings": settings.to_dict(),
        "unet": unet_kwargs(settings, 16), "model_file": WEIGHTS_FILE,
        "layout_file": "layout.safetensors", "training": {"steps": 3}}))


def old_synorim(folder):
    model = _synorim()
    _old_tensors_file(folder, model.state_dict())
    (folder / CONFIG_FILE).write_text(json.dumps({"model": model.config.to_dict(),
                                                  "train": {"seed": 0}, "seconds": 1.0}))


def old_vae(folder):
    save_vae_folder(folder)  # the layout
    model, vae = _vae()
    _old_tensors_file(folder, model.state_dict(), {"clothreg": "vae baseline weights"})
    (folder / CONFIG_FILE).write_text(json.dumps({"model": vae.model_dict(), "resolution": 16,
                                                  "training": {}}))


def old_coded(folder):
    model, coded = _coded()
    _old_tensors_file(folder, model.state_dict(), {"clothreg": "3dcoded baseline weights"})
    (folder / CONFIG_FILE).write_text(json.dumps({"model": coded.model_dict(),
                                                  "scale_mm": model.scale_mm, "training": {}}))


def old_pca(folder):
    prior = _pca()
    _old_tensors_file(folder, _arrays(prior))
    (folder / CONFIG_FILE).write_text(json.dumps({"variance": 0.9, "method": "pca",
                                                  "components": prior.n_components}))


OLD = {"prior": old_prior, "synorim": old_synorim, "vae": old_vae, "3dcoded": old_coded,
       "pca": old_pca}


@pytest.mark.parametrize("kind", OLD)
def test_a_folder_of_the_older_layout_is_refused_clearly(kind, tmp_path):
    OLD[kind](tmp_path)
    load = KINDS[kind][1]
    message = _one_line_error(load, tmp_path, str(tmp_path / CONFIG_FILE), "train it again",
                              "format version")
    assert ("version 1" if kind == "prior" else "version None") in message


def test_resume_returns_only_a_matching_checkpoint(tmp_path, capsys):
    path = tmp_path / "checkpoints" / "last.pt"
    assert resume(path, "a", "training") is None  # none yet
    save_checkpoint(path, "a", 7, model={"w": torch.arange(3.0)}, stage="basis")
    state = resume(path, "a", "training")
    assert state["step"] == 7 and state["stage"] == "basis"
    torch.testing.assert_close(state["model"]["w"], torch.arange(3.0))
    assert "resuming training from step 7" in capsys.readouterr().err
    assert resume(path, "b", "training") is None
    assert "settings or data changed" in capsys.readouterr().err
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="unreadable training checkpoint"):
        resume(path, "a", "training")


OLD_CHECKPOINTS = {
    # prior/train.py and baselines/train.py: version 1
    "prior": {"version": 1, "fingerprint": "a", "step": 3, "model": {}, "ema": {},
              "optimizer": {}, "scaler": {}, "generator": torch.zeros(3, dtype=torch.uint8),
              "torch_rng": torch.zeros(3, dtype=torch.uint8), "losses": torch.zeros(3)},
    "baselines": {"version": 1, "fingerprint": '{"seed": 0}', "step": 3, "model": {},
                  "optimizer": {}, "generator": torch.zeros(3, dtype=torch.uint8),
                  "torch_rng": torch.zeros(3, dtype=torch.uint8), "losses": torch.zeros(3)},
    # coarse/train.py: no version, a "signature"
    "synorim": {"model": {}, "optimizer": {}, "stage": "basis", "step": 3, "signature": "{}"},
}


@pytest.mark.parametrize("name", OLD_CHECKPOINTS)
def test_a_checkpoint_of_the_older_code_is_refused(name, tmp_path):
    path = tmp_path / "last.pt"
    torch.save(OLD_CHECKPOINTS[name], path)
    with pytest.raises(InputError) as info:
        resume(path, "a", "training")
    message = str(info.value)
    assert str(path) in message and "delete it to train again" in message
    assert "\n" not in message


def test_the_baselines_loop_refuses_an_older_checkpoint(tmp_path):
    from clothreg.baselines.train import train_loop

    path = tmp_path / "last.pt"
    torch.save(OLD_CHECKPOINTS["baselines"], path)
    model = torch.nn.Linear(2, 1)
    with pytest.raises(InputError, match="delete it"):
        train_loop(model, lambda g: model(torch.ones(1, 2)).sum(), 2, 1e-2, 0, "a",
                   checkpoint=path, progress=False)


def test_fingerprint_follows_every_part():
    base = fingerprint(settings={"lr": 1e-3}, seed=0, data=[[4, 3], 1.5])
    assert base == fingerprint(seed=0, data=[[4, 3], 1.5], settings={"lr": 1e-3})
    assert len(base) == 16
    assert base != fingerprint(settings={"lr": 1e-3}, seed=1, data=[[4, 3], 1.5])
    assert base != fingerprint(settings={"lr": 1e-3}, seed=0, data=[[4, 3], 1.6])


def test_save_refuses_an_unknown_kind(tmp_path):
    with pytest.raises(ValueError, match="unknown model kind"):
        save_model_folder(tmp_path, "gan", {}, {}, "x")
    assert not (tmp_path / CONFIG_FILE).exists()
