"""Split rules: disjoint sets, the rare clip never in training, every 20th frame exactly."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from clothreg.errors import InputError
from clothreg.splits import (
    CAPTURE,
    SPLITS,
    SplitSettings,
    cross_subject_folds,
    evenly_spread,
    fold_splits,
    frames_of,
    held_out_frames,
    load_splits,
    make_splits,
    validation_frames,
    write_splits,
)


def frame_table(clip_lengths: dict[str, int], subject: str = "subject_00",
                start: int = 0) -> pd.DataFrame:
    clips = np.concatenate([[name] * n for name, n in clip_lengths.items()])
    n = len(clips)
    return pd.DataFrame({"frame": np.arange(start, start + n), "clip": clips,
                         "subject": subject, "source": "test"})


def test_sets_are_disjoint_and_cover_every_frame():
    frames = frame_table({"walk": 130, "rare": 35, "jump": 77, "rare2": 21})
    table = make_splits(frames, stride=20, extrapolation_clips=["rare"],
                        validation_clips=["rare2"], extrapolation_stride=2)
    assert len(table) == len(frames)
    assert not table["frame"].duplicated().any()
    assert set(table["split"]) == set(SPLITS) - {CAPTURE}  # no real frames here
    sets = [set(frames_of(table, s)) for s in SPLITS]
    assert sum(len(s) for s in sets) == len(frames)
    assert set.union(*sets) == set(frames["frame"])
    for i in range(len(sets)):
        for j in range(i + 1, len(sets)):
            assert not sets[i] & sets[j]


def test_validation_frames_are_held_out_and_not_test_frames():
    frames = frame_table({"walk": 130, "rare": 35, "jump": 77, "rare2": 21})
    frames["extrapolation"] = frames["clip"] == "rare"
    frames["validation"] = frames["clip"] == "rare2"
    table = make_splits(frames, stride=20)
    ordinary = frames.loc[~frames["clip"].isin(["rare", "rare2"]), "frame"].to_numpy()
    np.testing.assert_array_equal(frames_of(table, "validation_interpolation"), ordinary[10::20])
    np.testing.assert_array_equal(frames_of(table, "interpolation"), ordinary[::20])
    assert set(frames_of(table, "validation_extrapolation")) == set(
        frames.loc[frames["clip"] == "rare2", "frame"])
    train = set(frames_of(table, "train"))
    assert not train & set(validation_frames(table))
    assert not set(validation_frames(table)) & set(held_out_frames(table))
    none = make_splits(frames, stride=20, validation_offset=None)
    assert not len(frames_of(none, "validation_interpolation"))
    with pytest.raises(InputError, match="validation_offset must differ"):
        make_splits(frames, stride=20, offset=3, validation_offset=3)


def test_extrapolation_clip_never_in_training():
    frames = frame_table({"walk": 100, "rare": 40, "jump": 60})
    table = make_splits(frames, extrapolation_clips=["rare"])
    rare = set(frames.loc[frames["clip"] == "rare", "frame"])
    assert set(frames_of(table, "extrapolation")) == rare
    assert not rare & set(frames_of(table, "train"))
    assert not rare & set(frames_of(table, "interpolation"))


def test_extrapolation_stride_tests_every_nth_rare_frame_and_trains_on_none():
    frames = frame_table({"walk": 100, "rare": 9, "jump": 60})
    table = make_splits(frames, extrapolation_clips=["rare"], extrapolation_stride=3)
    np.testing.assert_array_equal(frames_of(table, "extrapolation"), [100, 103, 106])
    unused = frames_of(table, "unused")
    np.testing.assert_array_equal(unused, [101, 102, 104, 105, 107, 108])
    assert not set(unused) & set(frames_of(table, "train"))
    every = make_splits(frames, extrapolation_clips=["rare"])
    np.testing.assert_array_equal(frames_of(every, "train"), frames_of(table, "train"))
    with pytest.raises(InputError, match="extrapolation_stride"):
        make_splits(frames, extrapolation_clips=["rare"], extrapolation_stride=0)


def test_extrapolation_column_marks_the_rare_frames():
    frames = frame_table({"walk": 50, "rare": 10})
    frames["extrapolation"] = frames["clip"] == "rare"
    table = make_splits(frames)
    assert set(frames_of(table, "extrapolation")) == set(range(50, 60))


def test_every_20th_ordinary_frame_exactly():
    frames = frame_table({"walk": 130, "rare": 35, "jump": 77})
    table = make_splits(frames, stride=20, offset=0, extrapolation_clips=["rare"])
    ordinary = frames.loc[frames["clip"] != "rare", "frame"].to_numpy()  # in frame order
    np.testing.assert_array_equal(frames_of(table, "interpolation"), ordinary[::20])
    assert len(frames_of(table, "interpolation")) == int(np.ceil(len(ordinary) / 20))
    shifted = make_splits(frames, stride=20, offset=19, extrapolation_clips=["rare"],
                          validation_offset=9)
    np.testing.assert_array_equal(frames_of(shifted, "interpolation"), ordinary[19::20])


def test_order_of_rows_does_not_matter():
    frames = frame_table({"walk": 90, "rare": 20})
    shuffled = frames.sample(frac=1.0, random_state=1)
    a = make_splits(frames, extrapolation_clips=["rare"])
    b = make_splits(shuffled, extrapolation_clips=["rare"])
    pd.testing.assert_frame_equal(a, b)


def test_bad_split_inputs_are_refused():
    frames = frame_table({"walk": 30})
    with pytest.raises(InputError, match="not in the frames table"):
        make_splits(frames, extrapolation_clips=["missing"])
    with pytest.raises(InputError, match="stride"):
        make_splits(frames, stride=20, offset=20)
    with pytest.raises(InputError, match="duplicate"):
        make_splits(pd.concat([frames, frames]))


def test_cross_subject_folds():
    parts = [frame_table({"walk": 45 + 10 * k}, subject=f"subject_0{k}",
                         start=sum(45 + 10 * j for j in range(k))) for k in range(4)]
    frames = pd.concat(parts, ignore_index=True)
    folds = cross_subject_folds(frames, stride=20)
    assert sorted(folds["fold"].unique()) == [0, 1, 2, 3]
    for fold, held_out in enumerate(sorted(frames["subject"].unique())):
        rows = folds[folds["fold"] == fold]
        train = set(rows.loc[rows["split"] == "train", "frame"])
        val = rows.loc[rows["split"] == "validation", "frame"].to_numpy()
        others = frames.loc[frames["subject"] != held_out, "frame"]
        own = frames.loc[frames["subject"] == held_out, "frame"].to_numpy()
        assert train == set(others)  # all frames of the other three subjects
        np.testing.assert_array_equal(np.sort(val), own[::20])
        assert not train & set(val)


def two_subjects() -> pd.DataFrame:
    return pd.concat([frame_table({"walk": 50, "rare": 12}, subject="subject_00"),
                      frame_table({"walk": 41, "rare": 12}, subject="subject_01", start=62)],
                     ignore_index=True)


def test_a_fold_is_a_split_table_testing_on_the_held_out_subject():
    frames = two_subjects()
    folds = cross_subject_folds(frames, stride=20)
    for fold, held_out in enumerate(("subject_00", "subject_01")):
        table = fold_splits(folds, fold)
        train, test = frames_of(table, "train"), held_out_frames(table)
        own = frames.loc[frames["subject"] == held_out, "frame"].to_numpy()
        assert not set(train) & set(test)
        assert set(table.loc[table["split"] != "train", "subject"]) == {held_out}
        assert held_out not in set(table.loc[table["split"] == "train", "subject"])
        np.testing.assert_array_equal(test, own[::20])
        np.testing.assert_array_equal(train, np.setdiff1d(frames["frame"], own))
    with pytest.raises(InputError, match="no fold 2"):
        fold_splits(folds, 2)


def test_the_main_sets_can_be_drawn_from_some_subjects_only():
    frames = two_subjects()
    table = make_splits(frames, stride=20, extrapolation_clips=["rare"],
                        subjects=["subject_00"])
    other = table["subject"] == "subject_01"
    assert (table.loc[other, "split"] == "unused").all()
    alone = make_splits(frames[frames["subject"] == "subject_00"], stride=20,
                        extrapolation_clips=["rare"])
    pd.testing.assert_frame_equal(table[~other].reset_index(drop=True), alone)
    with pytest.raises(InputError, match="subject_07"):
        make_splits(frames, subjects=["subject_07"])


def test_single_subject_has_no_folds():
    folds = cross_subject_folds(frame_table({"walk": 30}))
    assert len(folds) == 0
    assert list(folds.columns) == ["frame", "subject", "fold", "split"]


def test_evenly_spread():
    frames = np.arange(100, 200)
    chosen = evenly_spread(frames, 10)
    assert len(chosen) == 10 and chosen[0] == 100 and chosen[-1] == 199
    assert np.all(np.diff(chosen) >= 10)
    np.testing.assert_array_equal(evenly_spread(frames, None), frames)
    np.testing.assert_array_equal(evenly_spread(frames, 500), frames)


def test_write_splits_and_cli(tmp_path, monkeypatch):
    from clothreg.cli import main

    monkeypatch.setenv("CLOTHREG_RESULTS", str(tmp_path / "results"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    frames = frame_table({"walk": 60, "rare": 15})
    frames.to_parquet(tmp_path / "frames.parquet", index=False)
    table, _ = write_splits(tmp_path / "frames.parquet", tmp_path / "direct.parquet",
                            settings=SplitSettings(extrapolation_clips=("rare",)))
    rc = main(["splits", "--frames", str(tmp_path / "frames.parquet"),
               "--out", str(tmp_path / "g.parquet"), "--cross-out", str(tmp_path / "g_x.parquet"),
               "--settings", '{"extrapolation_clips": ["rare"]}', "--garment", "g"])
    assert rc == 0
    written = load_splits(tmp_path / "g.parquet")
    pd.testing.assert_frame_equal(written, table)
    assert set(held_out_frames(written)) == set(range(0, 60, 20)) | set(range(60, 75))
    assert set(validation_frames(written)) == set(range(10, 60, 20))
    assert len(pd.read_parquet(tmp_path / "g_x.parquet")) == 0
    rc = main(["splits", "--frames", str(tmp_path / "frames.parquet"),
               "--out", str(tmp_path / "bad.parquet"),
               "--settings", '{"extrapolation_clips": ["nope"]}'])
    assert rc == 1 and not (tmp_path / "bad.parquet").exists()


def test_splits_markdown_lists_every_set_with_its_frames():
    from clothreg.splits import frame_ranges, splits_markdown

    assert frame_ranges(np.array([5, 0, 1, 2, 9, 10])) == "0-2, 5, 9-10"
    frames = frame_table({"walk": 60, "rare": 5, "rare2": 4})
    frames["extrapolation"] = frames["clip"] == "rare"
    frames["validation"] = frames["clip"] == "rare2"
    text = splits_markdown({"g": make_splits(frames)})
    assert "| g | extrapolation | 5 | rare | 60-64 |" in text
    assert "| g | validation_extrapolation | 4 | rare2 | 65-68 |" in text
    assert "| g | validation_interpolation | 3 | walk | 10, 30, 50 |" in text


def test_scan_sets_cap_the_validation_frames_per_set():
    from clothreg.scans.stage import select_frames

    frames = frame_table({"walk": 200, "rare": 30, "rare2": 30})
    frames["extrapolation"] = frames["clip"] == "rare"
    frames["validation"] = frames["clip"] == "rare2"
    table = make_splits(frames)
    chosen = select_frames(table, train_count=20, validation_count=4)
    assert set(chosen["test"]) == set(held_out_frames(table))
    held = set(chosen["validation"])
    assert len(held & set(frames_of(table, "validation_interpolation"))) == 4
    assert len(held & set(frames_of(table, "validation_extrapolation"))) == 4
    assert not held & set(chosen["test"]) and not held & set(chosen["train"])
    assert len(select_frames(table, None)["validation"]) == len(validation_frames(table))
