"""Training-set builder: layout, splits by clip, mirrored copies, resuming after a kill."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.sim.dataset import DatasetConfig, build_dataset, split_of


def test_split_is_a_function_of_the_clip_name_and_seed_only():
    clips = [f"clip_{i:03d}" for i in range(2000)]
    a = {c: split_of(c, seed=0) for c in clips}
    b = {c: split_of(c, seed=0) for c in reversed(clips[:500])}
    assert all(a[c] == b[c] for c in b)
    frac = np.mean([s == "test" for s in a.values()])
    assert 0.12 < frac < 0.18  # test_fraction 0.15
    assert any(split_of(c, seed=1) != a[c] for c in clips[:50])


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "set"
    cfg = DatasetConfig(seconds=0.5, workers=2, image_stride=5, imus=8)
    summary = build_dataset(["walk", "squat"], out, cfg)
    return out, cfg, summary


def test_layout_and_mirrored_copies(small_set):
    out, _cfg, summary = small_set
    assert summary["jobs"] == 4
    meta = json.loads((out / "dataset.json").read_text())
    assert set(meta["clips"]) == {"walk", "squat"} and "rig" in meta
    for clip, info in meta["clips"].items():
        seqs = sorted((out / "sequences" / info["split"]).glob(f"{clip}__*.npz"))
        assert [p.name for p in seqs] == [f"{clip}__b0.npz", f"{clip}__b0__m.npz"]
        z = np.load(seqs[0])
        T = len(z["imu_t"])
        assert z["imu_quat"].shape == (T, 8, 4) and z["gt_joints"].shape == (T, 13, 3)
        lab = np.load(out / "detector" / info["split"] / f"{clip}__b0" / "labels.npz")
        # Every 5th frame, both views: the right view flipped into a left-camera sample.
        assert len(lab["frame"]) == 2 * len(range(0, T, 5))
        assert set(lab["flipped"].tolist()) == {False, True}
        for name in lab["image"]:
            assert (out / "detector" / info["split"] / f"{clip}__b0" / str(name)).exists()
    # The mirrored copy of a clip is the mirror image of its motion: the same body (same seed
    # stream would differ), so compare the motions' limb directions in the root frame instead.
    split = meta["clips"]["squat"]["split"]
    a = np.load(out / "sequences" / split / "squat__b0.npz")
    m = np.load(out / "sequences" / split / "squat__b0__m.npz")
    la = a["gt_joints"][:, sk.J["l_knee"]] - a["gt_joints"][:, sk.J["l_hip"]]
    rm = m["gt_joints"][:, sk.J["r_knee"]] - m["gt_joints"][:, sk.J["r_hip"]]
    # Mirroring x: the left thigh of one is the right thigh of the other with x negated.
    da = la / np.linalg.norm(la, axis=1, keepdims=True)
    dm = rm / np.linalg.norm(rm, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(da * dm * [-1, 1, 1], axis=1), -1, 1))).max() < 3.0


def test_resume_after_a_kill_rebuilds_only_what_was_unfinished(small_set, tmp_path):
    out, cfg, _ = small_set
    d = tmp_path / "set"
    shutil.copytree(out, d)
    split = json.loads((d / "dataset.json").read_text())["clips"]["walk"]["split"]
    # A kill in the middle of the walk job: its marker never written, a partial folder left.
    (d / "done" / "walk__b0.json").unlink()
    (d / "detector" / split / "walk__b0").rename(d / "detector" / split / "walk__b0.partial")
    squat_split = json.loads((d / "dataset.json").read_text())["clips"]["squat"]["split"]
    keep = d / "sequences" / squat_split / "squat__b0.npz"
    before = keep.stat().st_mtime_ns
    summary = build_dataset(["walk", "squat"], d, DatasetConfig(**{**cfg.__dict__, "workers": 1}))
    assert summary["jobs"] == 4
    assert keep.stat().st_mtime_ns == before  # finished work is never redone
    assert (d / "detector" / split / "walk__b0" / "labels.npz").exists()
    assert not (d / "detector" / split / "walk__b0.partial").exists()
    # The rebuilt job equals the original one (same seed, same bytes).
    a = np.load(out / "sequences" / split / "walk__b0.npz")
    b = np.load(d / "sequences" / split / "walk__b0.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_a_folder_built_with_another_seed_is_refused(small_set, tmp_path):
    out, cfg, _ = small_set
    d = tmp_path / "set"
    shutil.copytree(out, d)
    with pytest.raises(InputError, match="seed"):
        build_dataset(["walk"], d, DatasetConfig(**{**cfg.__dict__, "seed": 5}))


def test_unknown_motion_source_is_named(tmp_path):
    with pytest.raises(InputError, match="no_such_clip"):
        build_dataset(["no_such_clip"], tmp_path / "x", DatasetConfig())


def test_first_body_builds_exactly_the_second_body_of_a_two_body_set(tmp_path):
    """``first_body=1`` adds bodies to a set without re-rendering the ones it has: its job is
    the same sequence as body 1 of a two-body build (same name, seed and bytes)."""
    base = DatasetConfig(seconds=0.3, workers=1, image_stride=0, imus=4, mirror=False)
    two = build_dataset(["walk"], tmp_path / "two", DatasetConfig(**{**base.__dict__, "bodies_per_clip": 2}))
    one = build_dataset(["walk"], tmp_path / "b1", DatasetConfig(**{**base.__dict__, "first_body": 1}))
    assert two["jobs"] == 2 and one["jobs"] == 1
    split = split_of("walk")
    a = np.load(tmp_path / "two" / "sequences" / split / "walk__b1.npz")
    b = np.load(tmp_path / "b1" / "sequences" / split / "walk__b1.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)
    c = np.load(tmp_path / "two" / "sequences" / split / "walk__b0.npz")
    assert not np.allclose(c["gt_joints"], b["gt_joints"])  # another body
    assert not (tmp_path / "b1" / "sequences" / split / "walk__b0.npz").exists()


def test_splits_filter_builds_only_those_clips_and_bad_values_are_refused(tmp_path):
    clips = ["walk", "squat", "wave", "march", "kick", "punch", "idle", "lunge"]
    splits = {c: split_of(c) for c in clips}
    keep = next(s for s in ("train", "val", "test") if s in splits.values())
    cfg = DatasetConfig(seconds=0.2, workers=1, image_stride=0, imus=4, mirror=False, splits=(keep,))
    summary = build_dataset(clips, tmp_path / "s", cfg)
    built = {p.stem for p in (tmp_path / "s" / "done").glob("*.json")}
    assert built == {f"{c}__b0" for c in clips if splits[c] == keep}
    assert summary["jobs"] == sum(s == keep for s in splits.values())
    manifest = json.loads((tmp_path / "s" / "dataset.json").read_text())
    assert set(manifest["clips"]) == {c for c in clips if splits[c] == keep}
    # another split into the same folder adds to it: the manifest keeps the clips built before
    other = next(s for s in ("train", "val", "test") if s != keep and s in splits.values())
    build_dataset(clips, tmp_path / "s", DatasetConfig(**{**cfg.__dict__, "splits": (other,)}))
    manifest = json.loads((tmp_path / "s" / "dataset.json").read_text())
    assert set(manifest["clips"]) == {c for c in clips if splits[c] in (keep, other)}
    assert {p.stem for p in (tmp_path / "s" / "done").glob("*.json")} == {
        f"{c}__b0" for c in clips if splits[c] in (keep, other)}
    (tmp_path / "s" / "dataset.json").write_text("{not json")
    with pytest.raises(InputError, match="invalid JSON"):
        build_dataset(clips, tmp_path / "s", cfg)
    with pytest.raises(InputError, match="splits"):
        build_dataset(["walk"], tmp_path / "x", DatasetConfig(splits=("training",)))
    with pytest.raises(InputError, match="first_body"):
        build_dataset(["walk"], tmp_path / "x", DatasetConfig(first_body=-1))


def test_shape_ranges_give_those_bodies_and_a_folder_keeps_its_ranges(tmp_path):
    """``shape_ranges`` (``--shape-range``) draws each body's phenotypes from the given ranges;
    the phenotypes left out are the ones the same job gets without ranges (same draws), and a
    folder built with other ranges is refused rather than mixed."""
    base = DatasetConfig(seconds=0.3, workers=1, image_stride=0, imus=4, mirror=False,
                         bodies_per_clip=2)
    heavy = DatasetConfig(**{**base.__dict__, "shape_ranges": {"weight": (0.85, 0.9),
                                                                "muscle": (0.1, 0.2)}})
    build_dataset(["walk"], tmp_path / "plain", base)
    build_dataset(["walk"], tmp_path / "heavy", heavy)
    split = split_of("walk")

    def shape(folder, job):
        src = np.load(tmp_path / folder / "sequences" / split / f"{job}.npz")["source"]
        return json.loads(str(src))["shape"]

    for job in ("walk__b0", "walk__b1"):
        p, h = shape("plain", job), shape("heavy", job)
        assert 0.85 <= h["weight"] <= 0.9 and 0.1 <= h["muscle"] <= 0.2
        assert not (0.85 <= p["weight"] <= 0.9 and 0.1 <= p["muscle"] <= 0.2)
        for k in ("gender", "age", "height", "proportions"):
            assert h[k] == pytest.approx(p[k]), k
    manifest = json.loads((tmp_path / "heavy" / "dataset.json").read_text())
    assert manifest["config"]["shape_ranges"] == {"weight": [0.85, 0.9], "muscle": [0.1, 0.2]}
    with pytest.raises(InputError, match="shape ranges"):
        build_dataset(["walk"], tmp_path / "heavy", base)
    with pytest.raises(InputError, match="shape ranges"):
        build_dataset(["walk"], tmp_path / "plain", heavy)
