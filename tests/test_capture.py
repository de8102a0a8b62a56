"""Synthetic captures: the writer, the validating loader, determinism, and the labels."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egovip import capture as cap
from egovip import skeleton as sk
from egovip.errors import InputError


@pytest.fixture(scope="module")
def body():
    from egovip.body import BodyModel

    return BodyModel.load()


@pytest.fixture(scope="module")
def walk_capture(tmp_path_factory, body):
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("cap") / "walk"
    motion = load_any("walk", seconds=1.0, seed=3)
    synthesize(motion, out, SynthConfig(seconds=1.0, seed=3), body=body)
    return out


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_capture_loads_and_has_the_design_layout(walk_capture):
    c = cap.load(walk_capture)
    T = c.n_frames
    assert T == 30 and c.fps == 30
    assert c.imu.quat_wxyz.shape == (T, 4, 4) and c.imu.acc.shape == (T, 4, 3)
    assert list(c.imu.sites) == list(sk.IMU_SITES_4)
    assert c.T_world_head.shape == (T, 4, 4)
    gt = c.groundtruth
    assert gt["joints"].shape == (T, 13, 3) and gt["bone_rot"].shape == (T, 8, 3, 3)
    assert gt["visibility"].shape == (T, 2, 13) and gt["imu_offsets"].shape == (4, 3, 3)
    img = c.image("left", 0)
    assert img.shape == (320, 320, 3) and img.dtype == np.uint8
    meta = json.loads((walk_capture / "capture.json").read_text())
    assert meta["source"]["kind"] == "synthetic" and meta["source"]["seed"] == 3
    # Torso joints are visible whenever inside the image (paper 3.2).
    torso = [sk.J[j] for j in sk.TORSO_JOINTS]
    assert np.all(gt["visibility"][:, :, torso] != 1)


def test_imu_follows_eq8_and_the_ground_truth(walk_capture):
    from egovip.geometry import relative_angle
    from egovip.rig.headset import default_rig
    from egovip.sim.imu import calibrated_bone_rotation

    c = cap.load(walk_capture)
    rig = default_rig(4)
    R_bs = np.stack([rig.imu(s).R_bone_sensor for s in c.imu.sites])
    R = calibrated_bone_rotation(c.imu.quat_wxyz, c.groundtruth["imu_offsets"], R_bs)
    idx = [sk.LIMB_BONES.index(sk.IMU_SITE_BONE[s]) for s in c.imu.sites]
    err = np.degrees(relative_angle(R, c.groundtruth["bone_rot"][:, idx]))
    # With sensor noise on, the reported orientation errs by about a degree (docs/imu.md).
    assert err.mean() < 3.0 and err.max() < 8.0


def test_vslam_trajectory_is_close_to_the_clean_one(walk_capture):
    c = cap.load(walk_capture)
    d = np.linalg.norm(c.T_world_head[:, :3, 3] - c.groundtruth["T_world_head"][:, :3, 3], axis=1)
    assert 0 < d.mean() < 0.02


def test_same_seed_same_bytes(tmp_path, body, walk_capture):
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    again = tmp_path / "again"
    synthesize(load_any("walk", seconds=1.0, seed=3), again, SynthConfig(seconds=1.0, seed=3),
               body=body)
    assert _digest(again) == _digest(walk_capture)
    other = tmp_path / "other"
    synthesize(load_any("walk", seconds=1.0, seed=3), other, SynthConfig(seconds=1.0, seed=4),
               body=body)
    assert _digest(other)["imu.npz"] != _digest(walk_capture)["imu.npz"]


def test_existing_capture_is_not_overwritten(walk_capture, body):
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    before = _digest(walk_capture)
    with pytest.raises(InputError, match="already exists"):
        synthesize(load_any("walk", seconds=1.0), walk_capture, SynthConfig(seconds=1.0), body=body)
    assert _digest(walk_capture) == before


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: (d / "capture.json").unlink(), "capture.json: file not found"),
        (lambda d: (d / "capture.json").write_text("{ not json"), "invalid JSON"),
        (lambda d: (d / "imu.npz").write_bytes(b"garbage"), "imu.npz: not a readable .npz"),
        (lambda d: (d / "left" / "000007.png").unlink(), "000007.png: image missing"),
        (lambda d: (d / "head.txt").write_text("0 1 2 3\n"), "head.txt"),
        (lambda d: (d / "groundtruth.npz").unlink(), "groundtruth.npz: file not found"),
    ],
)
def test_corrupt_captures_get_one_line_errors(tmp_path, walk_capture, damage, message):
    d = tmp_path / "c"
    shutil.copytree(walk_capture, d)
    damage(d)
    with pytest.raises(InputError) as e:
        cap.load(d)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_wrong_shapes_and_nan_are_named(tmp_path, walk_capture):
    d = tmp_path / "c"
    shutil.copytree(walk_capture, d)
    z = dict(np.load(d / "groundtruth.npz"))
    z["joints"] = z["joints"][:, :12]
    np.savez(d / "groundtruth.npz", **z)
    with pytest.raises(InputError, match="'joints' has shape"):
        cap.load(d)
    z["joints"] = np.full((30, 13, 3), np.nan)
    np.savez(d / "groundtruth.npz", **z)
    with pytest.raises(InputError, match="'joints' holds NaN"):
        cap.load(d)


def test_cli_synth_bad_motion_is_one_line(tmp_path):
    exe = Path(sys.executable).with_name("egovip")
    r = subprocess.run([str(exe), "synth", "--motion", "no_such_motion", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith("egovip: error: no_such_motion") and r.stderr.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_cli_bad_shape_range_is_one_line(tmp_path):
    exe = Path(sys.executable).with_name("egovip")
    for cmd in (["synth", "--motion", "walk", "--out", str(tmp_path / "x")],
                ["compare", "--motions", "walk", "--out", str(tmp_path / "c")]):
        r = subprocess.run([str(exe), *cmd, "--shape-range", "weight=0.9:0.2"],
                           capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        assert r.stderr.startswith("egovip: error: --shape-range: weight: need 0 <= lo <= hi")
        assert r.stderr.count("\n") == 1
    assert not (tmp_path / "x").exists() and not (tmp_path / "c").exists()


def test_synth_from_an_asf_amc_file(tmp_path):
    """``egovip synth`` takes a CMU ASF/AMC pair (NN.asf found beside NN_MM.amc)."""
    from test_motion_import import ROOT_Y, amc_text, asf_text

    (tmp_path / "07.asf").write_text(asf_text())
    frames = [{"root": (0, ROOT_Y, 0, 0, 0, 0), "lhumerus": (60 * np.sin(np.pi * k / 120), 0, 0)}
              for k in range(120)]  # one second at CMU's 120 fps: an arm raise
    amc = tmp_path / "07_01.amc"
    amc.write_text(amc_text(frames))
    exe = Path(sys.executable).with_name("egovip")
    out = tmp_path / "cap"
    r = subprocess.run([str(exe), "synth", "--motion", str(amc), "--out", str(out), "--seconds", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    c = cap.load(out)
    assert c.n_frames == 30
    assert c.meta["source"]["motion"]["preset"] == "cmu"


def _stance_ankle_heights(body, rest, motion) -> np.ndarray:
    """Ankle heights in the frames where the ankle moves slower than 5 cm/s, after the
    synthesizer's floor offset."""
    from egovip.sim.synth import floor_offset

    m = motion.retarget(rest.bone_lengths)
    m.root_pos[:, 2] -= floor_offset(body, rest, m)
    J = body.pose_batch(rest, m.root_pos, m.root_rot, m.bone_rot, with_vertices=False).joints
    out = []
    for s in ("l", "r"):
        a = J[:, sk.J[f"{s}_ankle"]]
        speed = np.r_[np.inf, np.linalg.norm(np.diff(a, axis=0), axis=-1) * m.fps]
        out.append(a[speed < 0.05, 2])
    return np.concatenate(out)


@pytest.mark.parametrize("seed", [0, 1])
def test_floor_offset_stands_a_planted_foot_like_the_rest_pose(body, seed):
    """A planted foot's ankle is as high as in the body's rest pose (standing flat on the
    floor): the floor offset ignores the toes, which a rigid foot dips under the ball of the
    foot at push-off. Measured: 0.6 mm off for the built-in walk and 1-2 mm for this Bandai
    walk; before the Bandai toe point was fixed, 10 Bandai walks stood 7-8 cm higher."""
    from egovip.body import Shape
    from egovip.motion import load_any
    from egovip.paths import shared_data_dir
    from egovip.sim.synth import contact_vertices

    rest = body.rest(Shape.random(np.random.default_rng(seed)))
    ankle_rest = rest.joints[sk.J["l_ankle"], 2]
    keep = contact_vertices(body, rest)
    toes = np.setdiff1d(np.arange(body.n_vertices), keep)
    feet = np.isin(body.vertex_part[toes], [sk.P["l_foot"], sk.P["r_foot"]])
    assert len(toes) > 100 and feet.all()  # only foot vertices, ahead of the toe joints
    assert (rest.vertices[toes, 1] > rest.joints[sk.J["l_toe"], 1] - 1e-9).all()
    assert rest.vertices[keep, 2].min() < 1e-3  # the rest body's soles touch the floor
    walk = _stance_ankle_heights(body, rest, load_any("walk", seconds=4.0, seed=seed))
    assert len(walk) > 20
    assert abs(np.median(walk) - ankle_rest) < 0.003
    folder = shared_data_dir()
    if folder is not None:
        clip = load_any(str(folder / "dataset-2_walk_normal_001.bvh")).resample(30.0)
        bandai = _stance_ankle_heights(body, rest, clip)
        assert len(bandai) > 20
        assert abs(np.median(bandai) - ankle_rest) < 0.01
