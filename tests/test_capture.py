"""Real frames beside a garment's simulated ones: its test_frames (real captures aligned
to its simulated mean shape, its test set) and its train_frames (registered real frames
in its Procrustes analysis, always training frames)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import deforming_sequence, grid_template
from scipy.spatial.transform import Rotation

from clothreg.cli import main
from clothreg.config import check_config_values, run_garments, validate_config
from clothreg.dataset import GarmentData, load_garment, write_garment
from clothreg.errors import ConfigError, InputError
from clothreg.procrustes import apply_rigid, load_transforms, normalize_garment
from clothreg.splits import (
    CAPTURE,
    SPLITS,
    TRAINING_CAPTURE,
    cross_subject_folds,
    frames_of,
    held_out_frames,
    make_splits,
    validation_frames,
)

TURN = Rotation.from_euler("xyz", [20.0, -40.0, 75.0], degrees=True).as_matrix()


def simulated_table(clips: dict[str, int], subjects: tuple[str, ...] = ("s0",)) -> pd.DataFrame:
    rows = [(clip, subject) for subject in subjects for clip, n in clips.items()
            for _ in range(n)]
    table = pd.DataFrame(rows, columns=["clip", "subject"])
    return table.assign(frame=np.arange(len(table)), source="sim",
                        extrapolation=table["clip"] == "rare",
                        validation=table["clip"] == "rare2")


def with_capture(table: pd.DataFrame, count: int) -> pd.DataFrame:
    start = len(table)
    capture = pd.DataFrame({"frame": np.arange(start, start + count), "clip": "default",
                            "subject": "default", "source": "real", CAPTURE: True})
    return pd.concat([table.assign(**{CAPTURE: False}), capture], ignore_index=True)


# ------------------------------------------------------------------------ splits


def test_capture_frames_are_exactly_the_test_frames():
    frames = with_capture(simulated_table({"walk": 100, "rare": 20, "rare2": 10}), 2)
    table = make_splits(frames, stride=20, extrapolation_stride=2)
    sets = {split: set(frames_of(table, split)) for split in SPLITS}
    assert set(held_out_frames(table)) == sets[CAPTURE] == {130, 131}
    assert not sets["interpolation"] and not sets["extrapolation"] and not sets["unused"]
    assert sets["validation_extrapolation"] == set(range(120, 130))
    assert len(sets["validation_interpolation"]) == 5  # every 20th walk frame, offset 10
    everything = [s for s in sets.values() if s]
    assert sum(map(len, everything)) == len(frames) == len(set.union(*everything))
    # the simulated test positions and the rare clip are training frames now
    assert {0, 20, *range(100, 120)} <= sets["train"]
    assert not set(validation_frames(table)) & sets[CAPTURE]


def test_without_capture_frames_the_splits_are_unchanged():
    frames = simulated_table({"walk": 100, "rare": 20, "rare2": 10})
    flagged = frames.assign(**{CAPTURE: False})
    pd.testing.assert_frame_equal(make_splits(flagged, extrapolation_stride=2),
                                  make_splits(frames, extrapolation_stride=2))
    assert "interpolation" in set(make_splits(frames)["split"])


def test_capture_frames_are_in_no_cross_subject_fold():
    frames = with_capture(simulated_table({"walk": 40}, subjects=("s0", "s1")), 2)
    folds = cross_subject_folds(frames, stride=4)
    assert set(folds["subject"]) == {"s0", "s1"}
    assert not set(folds["frame"]) & {80, 81}


def test_splits_subjects_leave_the_capture_frames_the_test_set():
    frames = with_capture(simulated_table({"walk": 40}, subjects=("s0", "s1")), 2)
    table = make_splits(frames, stride=4, subjects=["s0"])
    assert set(frames_of(table, CAPTURE)) == {80, 81}
    # the other subject's frames are in no set, not even training
    assert set(frames_of(table, "unused")) == set(range(40, 80))
    assert set(frames_of(table, "train")) <= set(range(40))


def test_a_capture_frame_marked_validation_is_refused():
    frames = with_capture(simulated_table({"walk": 40}), 2)
    frames.loc[frames.index[-1], "validation"] = True
    with pytest.raises(InputError, match="capture frames"):
        make_splits(frames)


def with_training(table: pd.DataFrame, count: int, clip: str = "default") -> pd.DataFrame:
    start = len(table)
    real = pd.DataFrame({"frame": np.arange(start, start + count), "clip": clip,
                         "subject": "default", "source": "registered", TRAINING_CAPTURE: True})
    return pd.concat([table.assign(**{TRAINING_CAPTURE: False}), real], ignore_index=True)


def test_training_capture_frames_are_training_frames_and_move_no_other_set():
    simulated = simulated_table({"walk": 100, "rare": 20, "rare2": 10})
    frames = with_training(simulated, 15)
    table = make_splits(frames, stride=20, extrapolation_stride=2)
    alone = make_splits(simulated, stride=20, extrapolation_stride=2)
    assert table["frame"].tolist() == list(range(145))
    split_of = table.set_index("frame")["split"]
    assert (split_of[list(range(130, 145))] == "train").all()
    # the simulated frames keep their sets: the real ones shift no every-20th position
    pd.testing.assert_frame_equal(table[table["frame"] < 130].reset_index(drop=True), alone)


def test_training_capture_frames_train_whatever_their_clip_or_subject():
    frames = with_training(simulated_table({"walk": 40, "rare": 10}, ("s0", "s1")), 4,
                           clip="rare")
    table = make_splits(frames, stride=4, subjects=["s0"], extrapolation_clips=["rare"])
    assert set(frames_of(table, "train")) >= {100, 101, 102, 103}
    assert set(frames_of(table, "unused")) >= set(range(50, 100))  # s1 still unused
    assert not set(cross_subject_folds(frames, stride=4)["frame"]) & {100, 101, 102, 103}


def test_a_training_capture_frame_marked_validation_or_capture_is_refused():
    for column in ("validation", CAPTURE):
        frames = with_training(simulated_table({"walk": 40}), 2)
        frames.loc[frames.index[-1], column] = True
        words = r"1 training_capture frame\(s\) are also marked .* frame 41 \(registered\)"
        with pytest.raises(InputError, match=words):
            make_splits(frames)


# ------------------------------------------------------------------------ normalize


@pytest.fixture
def garment_and_capture(tmp_path):
    template = grid_template()
    simulated = deforming_sequence(template, n_frames=5)
    table = pd.DataFrame({"frame": np.arange(5), "clip": "walk", "subject": "s0",
                          "source": "sim"})
    write_garment(tmp_path / "data", GarmentData(template, simulated.astype(np.float32), table,
                                                 {"garment": "g"}))
    # the real frames in capture coordinates: turned and far from the simulated ones
    real = deforming_sequence(template, n_frames=2, seed=7) @ TURN.T + [400.0, -200.0, 1500.0]
    capture = pd.DataFrame({"frame": [0, 1], "clip": "default", "subject": "default",
                            "source": ["a.ply", "b.ply"]})
    write_garment(tmp_path / "capture", GarmentData(template, real.astype(np.float32), capture,
                                                    {"garment": "c", "source": "scans"}))
    return tmp_path, real


def test_normalize_appends_the_capture_aligned_to_the_simulated_mean(garment_and_capture):
    folder, real = garment_and_capture
    plain = normalize_garment(folder / "data", folder / "plain")
    normalize_garment(folder / "data", folder / "out", capture_dir=folder / "capture")
    out, alone = load_garment(folder / "out"), load_garment(folder / "plain")
    np.testing.assert_allclose(out.template.vertices, plain.mean)  # the capture moves no mean
    np.testing.assert_array_equal(out.vertices[:5], alone.vertices)
    assert out.frames[CAPTURE].tolist() == [False] * 5 + [True] * 2
    assert out.frames["frame"].tolist() == list(range(7))
    assert out.frames["source"].tolist()[5:] == ["a.ply", "b.ply"]
    assert out.meta["num_frames"] == 7 and out.meta["capture"]["frames"] == 2
    # aligned: far closer to the mean than in capture coordinates, and back to them exactly
    assert np.linalg.norm(out.vertices[5:] - out.template.vertices, axis=-1).mean() < 40.0
    rotations, translations = load_transforms(folder / "out")
    for i in (0, 1):
        np.testing.assert_allclose(apply_rigid(out.vertices[5 + i].astype(np.float64),
                                               rotations[5 + i], translations[5 + i]),
                                   real[i], atol=1e-2)
    splits = make_splits(out.frames, stride=2, validation_offset=1)
    assert held_out_frames(splits).tolist() == [5, 6]


def write_registered(folder, template, count: int, seed: int) -> np.ndarray:
    """Registered real frames in capture coordinates: turned, far off, deformed."""
    real = deforming_sequence(template, n_frames=count, seed=seed) @ TURN.T + [300.0, 0, 900]
    table = pd.DataFrame({"frame": np.arange(count), "clip": "default", "subject": "default",
                          "source": [f"r{i}.ply" for i in range(count)]})
    write_garment(folder, GarmentData(template, real.astype(np.float32), table,
                                      {"garment": "r", "source": "registered"}))
    return real


def test_training_frames_join_the_procrustes_analysis(garment_and_capture):
    folder, _ = garment_and_capture
    template = load_garment(folder / "data").template
    registered = write_registered(folder / "registered", template, 3, seed=11)
    result = normalize_garment(folder / "data", folder / "out", capture_dir=folder / "capture",
                               training_dir=folder / "registered")
    plain = normalize_garment(folder / "data", folder / "plain")
    out = load_garment(folder / "out")
    assert out.frames["frame"].tolist() == list(range(10))
    assert out.frames[TRAINING_CAPTURE].tolist() == [False] * 5 + [True] * 3 + [False] * 2
    assert out.frames[CAPTURE].tolist() == [False] * 8 + [True] * 2
    assert out.frames["source"].tolist()[5:8] == ["r0.ply", "r1.ply", "r2.ply"]
    assert out.meta["num_frames"] == 10 and out.meta["training_capture"]["frames"] == 3
    # they are in the analysis: the mean is that of all eight training frames, not the five
    np.testing.assert_allclose(out.template.vertices, result.mean)
    np.testing.assert_allclose(result.aligned.mean(axis=0), result.mean, atol=1e-6)
    assert np.abs(result.mean - plain.mean).max() > 0.5
    rotations, translations = load_transforms(folder / "out")
    for i, frame in ((0, 5), (2, 7)):
        np.testing.assert_allclose(apply_rigid(out.vertices[frame].astype(np.float64),
                                               rotations[frame], translations[frame]),
                                   registered[i], atol=1e-2)
    splits = make_splits(out.frames, stride=2, validation_offset=1)
    assert held_out_frames(splits).tolist() == [8, 9]
    assert {5, 6, 7} <= set(frames_of(splits, "train"))


def test_training_frames_of_another_topology_are_refused_in_one_line(garment_and_capture,
                                                                     capsys):
    folder, _ = garment_and_capture
    write_registered(folder / "registered", grid_template(6), 2, seed=3)
    rc = main(["normalize", "--data", str(folder / "data"), "--out", str(folder / "out"),
               "--train-frames", str(folder / "registered")])
    message = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(message) == 1 and "registered" in message[0]
    assert "topology" in message[0] and not (folder / "out").exists()


def test_a_capture_of_another_topology_is_refused_in_one_line(garment_and_capture, capsys):
    folder, _ = garment_and_capture
    other = grid_template(6)
    write_garment(folder / "other", GarmentData(
        other, deforming_sequence(other, 1).astype(np.float32),
        pd.DataFrame({"frame": [0], "clip": "c", "subject": "s", "source": "x.ply"}), {}))
    rc = main(["normalize", "--data", str(folder / "data"), "--out", str(folder / "out"),
               "--capture", str(folder / "other")])
    message = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(message) == 1 and "other" in message[0]
    assert "topology" in message[0] and not (folder / "out").exists()


# ------------------------------------------------------------------------ config


def config_with(extra: dict | None = None, **real: object) -> dict:
    garments = {"real": {"source": "simulate", "template": "t.obj", **real},
                "cap": {"source": "ingest", "frames": "frames", "template": "t.obj",
                        "files": "frame_*.ply"},
                "sim": {"source": "simulate", "pattern": "tshirt1"}, **(extra or {})}
    return validate_config({"run": "x", "garments": garments})


def test_the_capture_garment_is_no_garment_of_the_run():
    config = config_with(test_frames="cap")
    check_config_values(config)
    assert run_garments(config) == ["real", "sim"]
    assert run_garments(config_with()) == ["cap", "real", "sim"]


@pytest.mark.parametrize("value, words", [
    ("nope", "must name another garment"),
    ("real", "must name another garment"),
    ("sim", "has source 'simulate'"),
])
def test_bad_test_frames_are_refused_in_one_line(value, words):
    with pytest.raises(ConfigError, match=words) as caught:
        check_config_values(config_with(test_frames=value))
    assert "garments/real/test_frames" in str(caught.value)
    assert "\n" not in str(caught.value)


def test_test_frames_of_test_frames_and_non_strings_are_refused():
    config = config_with(test_frames="cap")
    config["garments"]["cap"]["test_frames"] = "real"
    with pytest.raises(ConfigError, match="'cap' has test_frames of its own"):
        check_config_values(config)
    with pytest.raises(ConfigError, match="test_frames"):
        config_with(test_frames=3)


def with_registered(**real: object) -> dict:
    return config_with({"reg": {"source": "ingest", "frames": "registered",
                                "template": "t.obj"}}, **real)


def test_the_training_frames_garment_is_no_garment_of_the_run():
    config = with_registered(test_frames="cap", train_frames="reg")
    check_config_values(config)
    assert run_garments(config) == ["real", "sim"]
    assert config["garments"]["sim"]["train_frames"] is None


@pytest.mark.parametrize("train, test, words", [
    ("nope", None, "must name another garment"),
    ("real", None, "must name another garment"),
    ("sim", None, "has source 'simulate'; train frames are a garment with source ingest"),
    ("cap", "cap", "'cap' is also test_frames of 'real'; a frame is trained on or tested"),
])
def test_bad_train_frames_are_refused_in_one_line(train, test, words):
    with pytest.raises(ConfigError, match=words) as caught:
        check_config_values(with_registered(train_frames=train, test_frames=test))
    assert "garments/real/train_frames" in str(caught.value)
    assert "\n" not in str(caught.value)


def test_train_frames_with_linked_frames_of_their_own_are_refused():
    config = with_registered(train_frames="reg")
    config["garments"]["reg"]["test_frames"] = "cap"
    with pytest.raises(ConfigError, match="'reg' has test_frames of its own"):
        check_config_values(config)
    config = with_registered(test_frames="cap")
    config["garments"]["cap"]["train_frames"] = "reg"
    with pytest.raises(ConfigError, match="'cap' is only another garment's test frames"):
        check_config_values(config)


def test_the_real_frames_become_the_scanned_test_set(real_tshirt, tmp_path):
    """The real config's chain on its data: ingest (its files glob), normalize, splits and
    the scan stage's choice of frames, with three stand-in simulated frames."""
    from clothreg.ingest import ingest
    from clothreg.scans.stage import select_frames
    from clothreg.splits import SplitSettings, write_splits

    capture = ingest(real_tshirt, real_tshirt / "template.obj", tmp_path / "capture",
                     pattern="frame_*.ply")
    template = capture.template
    lifts = np.arange(3)[:, None, None] * np.array([0.0, 0.0, 5.0])
    simulated = template.vertices + lifts
    write_garment(tmp_path / "data", GarmentData(
        template, simulated.astype(np.float32),
        pd.DataFrame({"frame": np.arange(3), "clip": "walk", "subject": "subject_00",
                      "source": "sim"}), {"garment": "real_tshirt"}))
    normalize_garment(tmp_path / "data", tmp_path / "normalized",
                      capture_dir=tmp_path / "capture")
    splits, _ = write_splits(tmp_path / "normalized" / "frames.parquet",
                             tmp_path / "splits.parquet", settings=SplitSettings(stride=2))
    chosen = select_frames(splits, train_count=10, validation_count=4)
    assert chosen["test"].tolist() == [3, 4]
    assert not set(chosen["train"]) & {3, 4} and not set(chosen["validation"]) & {3, 4}
    sources = load_garment(tmp_path / "normalized").frames.set_index("frame")["source"]
    assert sources[[3, 4]].tolist() == ["frame_4046.ply", "frame_skinned_004396.ply"]
