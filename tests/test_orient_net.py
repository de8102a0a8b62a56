"""The orientation network (egovip.fusion.orient_*; paper 4.5, eq. 11-13): the 72 features and
the unseen-bone code, eq. 8 and eq. 11 round trips, heading invariance, the eq. 13 loss, ONNX ==
PyTorch, the online ring buffer == a batched forward, a tiny training run that learns and
resumes, and bad input."""

import argparse
import dataclasses
import json
import logging

import numpy as np
import pytest
import torch

from egovip import geometry as geo
from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.fusion import orient_data as od
from egovip.fusion.orient_net import (
    THIGH_OUTPUTS,
    OrientationNetwork,
    OrientLimbSplit,
    OrientMLP,
    OrientNetConfig,
    OrientTransformer,
    build_orient_model,
    export_onnx,
    orient_loss,
    quantize_onnx,
)
from egovip.fusion.orient_train import OrientTrainConfig, cli_train_orient, train_orient
from egovip.motion import load_any
from egovip.rig.headset import default_rig
from egovip.sim.imu import ImuSimConfig, simulate_imu

log = logging.getLogger(__name__)

FPS = 30.0


def synthetic_arrays(motion: str, seconds: float, seed: int, noise: bool = True) -> dict:
    """The arrays of a ``write_sequence_npz`` file for a built-in motion, without rendering:
    FK on the default body, all 8 IMUs simulated, a simple visibility rule (a limb joint is
    visible when it is in front of the hips and above the knees of a standing body)."""
    m = load_any(motion, seconds=seconds, seed=seed, fps=FPS)
    lengths = sk.DEFAULT_BONE_LENGTHS
    joints = m.joints(lengths)
    rig = default_rig(imus=8)
    pos, rots = [], []
    for mount in rig.imus:
        b = sk.B[mount.bone]
        R = m.bone_rot[:, b]
        pos.append(joints[:, sk.BONE_BASE[b]] + R @ mount.p_bone(lengths[b]))
        rots.append(R)
    sites = [i.site for i in rig.imus]
    imu = simulate_imu(FPS, np.stack(rots, 1), np.stack(pos, 1),
                       np.stack([i.R_bone_sensor for i in rig.imus]), sites,
                       ImuSimConfig(noise=noise), np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    p_root = np.einsum("tji,tkj->tki", m.root_rot, joints[:, : sk.K] - m.root_pos[:, None])
    vis = np.where((p_root[..., 1] > -0.02) & (p_root[..., 2] > -0.35), 0, 1).astype(np.int8)
    vis = np.stack([vis, np.where(rng.uniform(size=vis.shape) < 0.3, 1, vis)], axis=1)
    vis[:, :, [sk.J[j] for j in sk.TORSO_JOINTS]] = 0
    T_world_head = np.tile(np.eye(4), (len(joints), 1, 1))
    T_world_head[:, :3, :3] = m.root_rot
    T_world_head[:, :3, 3] = joints[:, sk.EXT_JOINTS.index("head")]
    return dict(gt_joints=joints[:, : sk.K], gt_bone_rot=m.bone_rot[:, sk.LIMB_BONE_IDX],
                gt_T_world_head=T_world_head,
                gt_visibility=vis, gt_imu_offsets=imu.R_W, imu_quat=imu.quat_wxyz,
                imu_acc=imu.acc, imu_gyro=imu.gyro, imu_free_acc=imu.free_acc,
                imu_sites=np.array(sites), fps=FPS)


def write_seq(path, arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)


@pytest.fixture(scope="module")
def seq_arrays():
    return synthetic_arrays("jumping_jack", 3.0, seed=3)


@pytest.fixture(scope="module")
def seq(tmp_path_factory, seq_arrays):
    path = tmp_path_factory.mktemp("seq") / "jj.npz"
    write_seq(path, seq_arrays)
    return od.load_orient_sequence(path)


def rotate_sequence(seq: od.OrientSequence, R: np.ndarray) -> od.OrientSequence:
    """The same capture in a world turned by R: joints and bones turn, the sensors' global
    frames stay attached to them, so only R^W changes (R^W' = R R^W); readings are unchanged."""
    return od.OrientSequence(
        name=seq.name, fps=seq.fps, joints_world=seq.joints_world @ R.T,
        R_world_upper=R @ seq.R_world_upper, visibility=seq.visibility, quat_wxyz=seq.quat_wxyz,
        acc_sensor=seq.acc_sensor, R_W=R @ seq.R_W, R_bone_sensor=seq.R_bone_sensor,
        p_world_head=seq.p_world_head @ R.T)


# ----------------------------------------------------------------------------- features


def test_feature_layout_and_unseen_code(seq):
    f = od.sequence_features(seq)  # clean: true R^W, true root, exact directions
    T = seq.n_frames
    assert f.x.shape == (T, od.N_FEATURES) == (T, 72) and f.y.shape == (T, 36)
    seen = od.upper_bone_seen(seq.visibility)
    assert seen.any() and (~seen).any()
    vd = f.x[:, od.VIS_DIR].reshape(T, 4, 3)
    np.testing.assert_array_equal(vd[~seen], np.full(((~seen).sum(), 3), 1e-3, np.float32))
    # Seen: the true direction in the root frame (unit length).
    R_root = sk.root_rotation(seq.joints_world)
    d_true = np.einsum("tji,tsj->tsi", R_root, seq.R_world_upper[..., :, 1])
    np.testing.assert_allclose(vd[seen], d_true[seen], atol=1e-6)
    # The rotation block is R_root^T times eq. 8 (row-major), the velocity 0 at frame 0.
    R_low, _ = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R_N = np.swapaxes(R_root, -1, -2)[:, None] @ R_low
    np.testing.assert_allclose(f.x[:, od.ROT], R_N.reshape(T, 36), atol=1e-6)
    assert np.all(f.x[0, od.OMEGA] == 0)


def test_eq8_and_world_acceleration_noise_free(tmp_path):
    arrays = synthetic_arrays("walk", 2.0, seed=5, noise=False)
    write_seq(tmp_path / "w.npz", arrays)
    s = od.load_orient_sequence(tmp_path / "w.npz")
    R_low, a_low = od.lower_bone_inputs(s.quat_wxyz, s.acc_sensor, s.R_W, s.R_bone_sensor)
    err = geo.relative_angle(R_low, arrays["gt_bone_rot"][:, od.LOWER_LIMB_IDX])
    assert np.degrees(err).max() < 1e-6
    # a_world = R^W R^I acc + g is the simulator's world acceleration: R^W free_acc.
    sites = list(arrays["imu_sites"])
    sel = [sites.index(x) for x in od.LOWER_SITES]
    a_ref = np.einsum("sij,tsj->tsi", s.R_W, arrays["imu_free_acc"][:, sel])
    np.testing.assert_allclose(a_low, a_ref, atol=1e-9)
    assert np.abs(a_low).max() > 1.0  # walking: real accelerations, gravity removed


def test_time_warp_resamples_poses_and_scales_accelerations(seq):
    half = od.time_warp(seq, 0.5)  # twice as slow: frame 2k is source frame k
    n = (len(half.joints_world) + 1) // 2
    assert len(half.joints_world) == 2 * seq.n_frames - 1
    np.testing.assert_allclose(half.joints_world[::2], seq.joints_world[:n], atol=1e-12)
    np.testing.assert_allclose(half.R_world_upper[::2], seq.R_world_upper[:n], atol=1e-9)
    np.testing.assert_array_equal(half.visibility[::2], seq.visibility[:n])
    np.testing.assert_allclose(half.p_world_head[::2], seq.p_world_head[:n], atol=1e-12)
    R0, a0 = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R1, a1 = od.lower_bone_inputs(half.quat_wxyz, half.acc_sensor, half.R_W, half.R_bone_sensor)
    np.testing.assert_allclose(R1[::2], R0[:n], atol=1e-9)
    # Half the speed, a quarter of the gravity-free acceleration; gravity is not scaled.
    np.testing.assert_allclose(a1[::2], 0.25 * a0[:n], atol=1e-9)
    assert np.abs(a0).max() > 1.0
    # Midway frames lie between their neighbours (slerp): half the angle to each.
    mid = geo.relative_angle(R1[1:-1:2], R0[: n - 1]) - geo.relative_angle(R0[1:n], R0[: n - 1]) / 2
    assert np.abs(mid).max() < 1e-6
    # Back to full speed: the original sequence.
    back = od.time_warp(half, 2.0)
    np.testing.assert_allclose(back.joints_world, seq.joints_world, atol=1e-12)
    np.testing.assert_allclose(back.acc_sensor, seq.acc_sensor, atol=1e-9)
    assert od.time_warp(seq, 1.0) is seq
    # In training: each pass has its own length and every window indexes that pass.
    ds = od.OrientWindowDataset([seq, seq], od.OrientAugmentConfig(speed_range=(0.6, 1.4)), seed=2)
    lengths = set()
    for epoch in range(3):
        ds.set_epoch(epoch)
        assert len(ds) == len(ds.x) and ds._idx.max() == len(ds.x) - 1
        lengths.add(len(ds))
        b = ds.get_batch(np.arange(len(ds)))
        assert b.x.shape == (len(ds), od.WINDOW, od.N_FEATURES) and torch.isfinite(b.x).all()
    assert len(lengths) == 3  # the speed is drawn per pass
    # Held-out sequences are scored at their own speed: one window per real frame.
    from egovip.fusion.orient_train import _eval_augment

    ev = od.OrientWindowDataset([seq], _eval_augment(ds.augment), seed=2, fixed=True)
    assert len(ev) == seq.n_frames
    with pytest.raises(InputError, match="speed_range"):
        od.OrientAugmentConfig(speed_range=(1.2, 0.8))


def test_targets_round_trip(seq):
    R_root = sk.root_rotation(seq.joints_world) @ geo.rot_z(0.3)
    y = od.orient_targets(seq.R_world_upper, R_root)
    R_back = od.decode_output(y, R_root)
    assert np.degrees(geo.relative_angle(R_back, seq.R_world_upper)).max() < 1e-6
    # y columns: d(R) at indices 1, 4, 7 of each block.
    d = y.reshape(-1, 4, 9)[..., od.DIR_IDX]
    np.testing.assert_allclose(d, np.einsum("tji,tsj->tsi", R_root, seq.R_world_upper[..., :, 1]),
                               atol=1e-12)


@pytest.mark.parametrize("augment", [False, True])
def test_features_invariant_to_heading(seq, augment):
    aug = od.OrientAugmentConfig() if augment else None
    R = geo.rot_z(1.1)
    f0 = od.sequence_features(seq, aug, np.random.default_rng(7))
    f1 = od.sequence_features(rotate_sequence(seq, R), aug, np.random.default_rng(7))
    np.testing.assert_allclose(f1.x, f0.x, atol=2e-5)
    np.testing.assert_allclose(f1.y, f0.y, atol=2e-5)
    # A tilt of the world is not a symmetry (gravity): the acceleration block must change.
    f2 = od.sequence_features(rotate_sequence(seq, geo.rot_x(0.5)), aug, np.random.default_rng(7))
    np.testing.assert_allclose(f2.x[:, od.ROT], f0.x[:, od.ROT], atol=2e-5)
    assert np.abs(f2.x[:, od.ACC] - f0.x[:, od.ACC]).max() > 1.0


def mirror_sequence(seq: od.OrientSequence) -> od.OrientSequence:
    """The same capture mirrored across the sagittal plane, left and right swapped
    (docs/conventions.md), built independently of ``od.mirror_features``: the mirrored world's
    lower-bone sensors report ``S R S`` with identity offsets and mounts, and the specific
    force that gives the mirrored free acceleration."""
    S = sk.mirror_matrix()
    sw = od.BONE4_MIRROR
    R_low, a_low = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R_m = (S @ R_low @ S)[:, sw]
    f_m = ((a_low - od.GRAVITY_WORLD) @ S)[:, sw]  # S f_world (gravity is along z)
    return od.OrientSequence(
        name=seq.name + "_m", fps=seq.fps, joints_world=sk.mirror_points(seq.joints_world),
        R_world_upper=(S @ seq.R_world_upper @ S)[:, sw],
        visibility=seq.visibility[:, :, sk.JOINT13_MIRROR],
        quat_wxyz=geo.matrix_to_quat_wxyz(R_m),
        acc_sensor=np.einsum("tsji,tsj->tsi", R_m, f_m),
        R_W=np.tile(np.eye(3), (4, 1, 1)), R_bone_sensor=np.tile(np.eye(3), (4, 1, 1)),
        p_world_head=seq.p_world_head @ S)


def test_mirror_features_equal_the_features_of_the_mirrored_sequence(seq):
    # The jumping jack is nearly symmetric: give the headset a sideways sway (a head velocity
    # across the root's x axis), so the cue the mirror negates is not 0.
    t = np.arange(seq.n_frames) / seq.fps
    sway = 0.05 * np.sin(2 * np.pi * t)[:, None] * sk.root_rotation(seq.joints_world)[:, :, 0]
    seq = dataclasses.replace(seq, p_world_head=seq.p_world_head + sway)
    assert np.abs(od.sequence_features(seq, body_cues=True).x[:, od.BODY_CUES.start]).max() > 0.1
    for cues in (False, True):
        f0 = od.sequence_features(seq, body_cues=cues)
        f1 = od.sequence_features(mirror_sequence(seq), body_cues=cues)
        assert f0.seen.any() and not f0.seen.all()  # both codes of the visual block occur
        np.testing.assert_allclose(od.mirror_features(f0.x), f1.x, atol=2e-5)
        np.testing.assert_allclose(od.mirror_outputs(f0.y), f1.y, atol=2e-5)
        np.testing.assert_array_equal(od.mirror_features(od.mirror_features(f0.x)), f0.x)
        np.testing.assert_array_equal(od.mirror_outputs(od.mirror_outputs(f0.y)), f0.y)
        # A motion that is not left-right symmetric: mirroring changes its features.
        assert np.abs(od.mirror_features(f0.x) - f0.x).max() > 0.1
    with pytest.raises(InputError, match="mirror_features"):
        od.mirror_features(np.zeros((3, 71)))
    with pytest.raises(InputError, match="mirror_outputs"):
        od.mirror_outputs(np.zeros(35))


def test_augmentation_corrupts_as_configured(seq):
    clean = od.sequence_features(seq)
    aug = od.OrientAugmentConfig(dir_noise_deg=(6.0, 6.0), dir_smooth_deg=0.0, outlier_prob=0.0,
                                 max_visual_lag=0, drop_prob=0.5, burst_rate_hz=0.0,
                                 limb_rotation_prob=0.0)
    f = od.sequence_features(seq, aug, np.random.default_rng(1))
    seen0 = od.upper_bone_seen(seq.visibility)
    assert not np.any(f.seen & ~seen0)  # drop-out only removes
    assert 0.3 < f.seen.sum() / seen0.sum() < 0.7
    # Visual direction error: the perpendicular noise has mean angle sqrt(pi/2) * sigma (Rayleigh);
    # compared in the world frame (the roots differ).
    T = seq.n_frames
    d_w = np.einsum("tij,tsj->tsi", f.R_world_root, f.x[:, od.VIS_DIR].reshape(T, 4, 3))
    ang = np.degrees(geo.angle_between(d_w, seq.R_world_upper[..., :, 1]))[f.seen]
    assert 6.0 * 1.0 < ang.mean() < 6.0 * 1.5
    # Targets stay exact in the world through the perturbed root.
    R_back = od.decode_output(f.y, f.R_world_root)
    assert np.degrees(geo.relative_angle(R_back, seq.R_world_upper)).max() < 1e-3
    assert np.abs(f.x[:, od.ROT] - clean.x[:, od.ROT]).max() > 1e-3


def test_limb_rotation_keeps_each_limb_rigid(seq):
    clean = od.sequence_features(seq)
    aug = dataclasses.replace(od.OrientAugmentConfig.clean(), limb_rotation_prob=1.0,
                              arm_rotation_deg=60.0, leg_rotation_deg=20.0)
    f = od.sequence_features(seq, aug, np.random.default_rng(4))
    T = seq.n_frames

    def blocks(v, sl):
        return v[:, sl].reshape(T, 4, 3, 3).astype(float)

    # Upper relative to lower (the elbow and knee) is unchanged; the limb as a whole is turned.
    rel = np.swapaxes(blocks(f.y, od.ROT), -1, -2) @ blocks(f.x, od.ROT)
    rel0 = np.swapaxes(blocks(clean.y, od.ROT), -1, -2) @ blocks(clean.x, od.ROT)
    assert np.degrees(geo.relative_angle(rel, rel0)).max() < 1e-3
    turn = np.degrees(geo.relative_angle(blocks(f.y, od.ROT), blocks(clean.y, od.ROT)))
    assert np.all(turn.max(0) > 0.5) and np.all(turn[:, :2].max(0) <= 60.0 + 1e-3)
    assert np.all(turn[:, 2:].max(0) <= 20.0 + 1e-3)
    # Seen directions turn with their bone: still the target's y column.
    seen = f.seen
    vd = f.x[:, od.VIS_DIR].reshape(T, 4, 3)
    np.testing.assert_allclose(vd[seen], f.y.reshape(T, 4, 9)[..., od.DIR_IDX][seen], atol=1e-5)


def test_stereo_visibility_rule():
    vis = np.full((3, 2, sk.K), 1, np.int8)
    e, s = sk.J["l_elbow"], sk.J["l_shoulder"]
    vis[:, :, s] = 0
    vis[0, 1, e] = 0  # seen by the right view only: seen
    vis[1, :, e] = 2  # outside both views
    vis[2, 0, e] = 0
    vis[2, :, s] = 1  # tip seen but base not: unseen
    seen = od.upper_bone_seen(vis)
    assert seen[:, 0].tolist() == [True, False, False]
    assert not seen[:, 1:].any()


def test_online_feature_builder_matches_batch(seq):
    f = od.sequence_features(seq)
    R_low, a_low = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R_root = sk.root_rotation(seq.joints_world)
    d = od.upper_bone_directions(seq.joints_world)
    seen = od.upper_bone_seen(seq.visibility)
    fb = od.OrientFeatureBuilder(seq.fps)
    xs = np.stack([fb.step(R_low[t], a_low[t], R_root[t], d[t], seen[t])
                   for t in range(seq.n_frames)])
    np.testing.assert_allclose(xs, f.x, atol=1e-5)
    with pytest.raises(InputError, match="R_world_root"):
        fb.step(R_low[0], a_low[0], np.eye(4), d[0], seen[0])


def test_visual_hold_keeps_the_last_seen_direction_for_hold_frames(seq):
    """A bone seen at frame 0 and then lost keeps frame 0's world direction, in the current
    root frame, for ``hold_frames`` frames, then gets the unseen code; a bone seen again takes
    its new direction; hold 0 is the paper's features."""
    R_low, a_low = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R_r = sk.root_rotation(seq.joints_world)
    d = od.upper_bone_directions(seq.joints_world)
    T, t0 = 6, 45  # mid-jump, where the limbs move every frame
    R_low, a_low, R_r, d = R_low[t0:], a_low[t0:], R_r[t0:], d[t0:]
    seen = np.zeros((T, 4), bool)
    seen[0] = True
    seen[4, 1] = True  # bone 1 comes back at frame 4
    plain, held = od.OrientFeatureBuilder(seq.fps), od.OrientFeatureBuilder(seq.fps, hold_frames=2)
    xs0 = np.stack([plain.step(R_low[t], a_low[t], R_r[t], d[t], seen[t]) for t in range(T)])
    xs2 = np.stack([held.step(R_low[t], a_low[t], R_r[t], d[t], seen[t]) for t in range(T)])
    vis0 = xs0[:, od.VIS_DIR].reshape(T, 4, 3)
    vis2 = xs2[:, od.VIS_DIR].reshape(T, 4, 3)
    unseen = od.UNSEEN_WEIGHT * od.UNSEEN_DIRECTION
    np.testing.assert_allclose(vis0[1:4, 0], np.tile(unseen, (3, 1)))
    for t in (1, 2):  # held: frame 0's world direction seen from frame t's root
        np.testing.assert_allclose(vis2[t], d[0] @ R_r[t], atol=1e-9)
    np.testing.assert_allclose(vis2[3], np.tile(unseen, (4, 1)))
    np.testing.assert_allclose(vis2[4, 1], R_r[4].T @ d[4, 1], atol=1e-9)
    np.testing.assert_allclose(vis2[5, 1], R_r[5].T @ d[4, 1], atol=1e-9)
    np.testing.assert_allclose(vis2[4, 0], unseen)
    assert np.abs(d[2] - d[0]).max() > 1e-3  # the motion moves: the held values are not the new
    np.testing.assert_array_equal(np.delete(xs2, od.VIS_DIR, axis=1),
                                  np.delete(xs0, od.VIS_DIR, axis=1))
    # the batch form (training) is the same
    d_b, seen_b = od.hold_visual(d[:T], seen, 2)
    xs_b = od.orient_features(R_low[:T], a_low[:T], R_r[:T], d_b, seen_b, seq.fps,
                              None)
    np.testing.assert_allclose(xs_b[1:, od.VIS_DIR], xs2[1:, od.VIS_DIR], atol=1e-9)
    held.reset()  # reset forgets the last seen directions
    x = held.step(R_low[1], a_low[1], R_r[1], d[1], np.zeros(4, bool))
    np.testing.assert_allclose(x[od.VIS_DIR].reshape(4, 3), np.tile(unseen, (4, 1)))
    with pytest.raises(InputError, match="hold_frames"):
        od.OrientFeatureBuilder(seq.fps, hold_frames=-1)


def test_body_cues_known_values_invariance_and_online(seq):
    # Known values: the head moves 1 m/s along world x, the root faces +x (turned 90 deg about z).
    T = 4
    p = np.stack([np.array([t / FPS, 0.0, 1.6]) for t in range(T)])
    R_root = np.tile(geo.rot_z(np.pi / 2), (T, 1, 1))
    b = od.body_cue_features(p, np.full(T, -0.1), np.full(T, 0.55), R_root, FPS)
    np.testing.assert_allclose(b[1:, :3], np.tile([0.0, -1.0, 0.0], (T - 1, 1)), atol=1e-9)
    np.testing.assert_allclose(b[0, :3], 0.0)
    np.testing.assert_allclose(b[:, 3:], np.tile([-0.1, 0.55], (T, 1)))
    # The 72 features of eq. 12 do not change when the cues are added (same draws), and the
    # cues are heading invariant, augmentation on.
    aug = od.OrientAugmentConfig()
    f72 = od.sequence_features(seq, aug, np.random.default_rng(5))
    f77 = od.sequence_features(seq, aug, np.random.default_rng(5), body_cues=True)
    assert f77.x.shape == (seq.n_frames, 77)
    np.testing.assert_array_equal(f77.x[:, :72], f72.x)
    f_rot = od.sequence_features(rotate_sequence(seq, geo.rot_z(0.7)), aug,
                                 np.random.default_rng(5), body_cues=True)
    np.testing.assert_allclose(f_rot.x[:, od.BODY_CUES], f77.x[:, od.BODY_CUES], atol=2e-5)
    # Standing still at the start, the head's drop below the running standing height is 0.
    clean = od.sequence_features(seq, body_cues=True)
    assert abs(clean.x[0, 75]) < 1e-9 and 0.4 < clean.x[0, 76] < 0.7
    # Online builder == batch (clean inputs).
    from egovip.vision.depth_scale import WearerHeight

    R_low, a_low = od.lower_bone_inputs(seq.quat_wxyz, seq.acc_sensor, seq.R_W, seq.R_bone_sensor)
    R_r = sk.root_rotation(seq.joints_world)
    d = od.upper_bone_directions(seq.joints_world)
    seen = od.upper_bone_seen(seq.visibility)
    hip = seq.joints_world[:, [sk.J["l_hip"], sk.J["r_hip"]], 2].mean(1)
    fb, wh = od.OrientFeatureBuilder(seq.fps, body_cues=True), WearerHeight()
    xs = []
    for t in range(seq.n_frames):
        H = wh.step(seq.p_world_head[t, 2])
        xs.append(fb.step(R_low[t], a_low[t], R_r[t], d[t], seen[t], seq.p_world_head[t],
                          seq.p_world_head[t, 2] - H, hip[t] / H))
    np.testing.assert_allclose(np.stack(xs), clean.x, atol=1e-5)
    with pytest.raises(InputError, match="head_drop_m"):
        fb.step(R_low[0], a_low[0], R_r[0], d[0], seen[0], seq.p_world_head[0], None, 0.5)


# ----------------------------------------------------------------------------- network, loss


def test_loss_eq13_known_values():
    rng = np.random.default_rng(0)
    R = geo.rotvec_to_matrix(rng.normal(size=(2, 4, 3)))
    y_gt = torch.tensor(R.reshape(2, 36), dtype=torch.float32)
    seen = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    # Exact prediction: mse 0, acos term ~0 and a finite gradient despite acos'(1) = inf.
    y = y_gt.clone().requires_grad_(True)
    loss = orient_loss(y, y_gt, seen)
    loss.total.backward()
    assert loss.mse.item() == 0.0 and loss.direction.item() < 3e-3
    assert torch.isfinite(y.grad).all()
    # Turn bone 0 of sample 0 by 30 degrees about its x axis: its direction moves 30 degrees.
    R2 = R.copy()
    R2[0, 0] = R[0, 0] @ geo.rot_x(np.radians(30.0))
    y2 = torch.tensor(R2.reshape(2, 36), dtype=torch.float32)
    loss = orient_loss(y2, y_gt, seen)
    assert abs(loss.direction.item() - np.radians(30.0) / 2) < 2e-3  # mean over 2 samples
    expected_mse = ((R2 - R) ** 2).sum() / 2
    assert abs(loss.mse.item() - expected_mse) < 1e-5
    # The same error on an unseen bone costs no direction term.
    assert orient_loss(y2, y_gt, torch.zeros(2, 4)).direction.item() == 0.0


def test_bone_weights_weight_each_bone_in_both_terms():
    """bone_weights (0, 0, 1, 1): the loss is that of the thighs alone; all 1 is the paper's."""
    torch.manual_seed(0)
    y, y_gt = torch.randn(8, 36), torch.randn(8, 36)
    seen = (torch.rand(8, 4) > 0.5).float()
    base = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5)
    ones = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5, bone_weights=torch.ones(4))
    assert torch.allclose(base.total, ones.total)
    w = torch.tensor([0.0, 0.0, 1.0, 1.0])
    legs = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5, bone_weights=w)
    y2 = y.clone()
    y2[:, :18] = y_gt[:, :18]  # perfect arms: the thighs-only loss must not see the difference
    moved = orient_loss(y2, y_gt, seen, 3.0, unseen_dir_weight=0.5, bone_weights=w)
    assert torch.allclose(legs.total, moved.total) and moved.total < base.total
    assert orient_loss(y2, y_gt, seen, 3.0, unseen_dir_weight=0.5).total < base.total
    for bad in ((1, 1, 1), (0, 0, 0, 0), (1, -1, 1, 1)):
        with pytest.raises(InputError, match="bone_weights"):
            OrientTrainConfig(bone_weights=bad)
    from egovip.fusion.orient_train import _bone_weights

    assert _bone_weights("0,0,1,1") == (0.0, 0.0, 1.0, 1.0) and _bone_weights(None) == (1,) * 4
    with pytest.raises(InputError, match="--bone-weights"):
        _bone_weights("1,2")
    cfg = OrientTrainConfig(bone_weights=(0, 0, 1, 1))
    assert OrientTrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def small_model(seed=0) -> OrientTransformer:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    return OrientTransformer(OrientNetConfig(d_model=32, n_heads=4, n_layers=2, d_ff=64),
                             feature_mean=rng.normal(size=72) * 0.1,
                             feature_std=rng.uniform(0.5, 2.0, size=72),
                             output_mean=rng.normal(size=36) * 0.1).eval()


@pytest.mark.parametrize("arch", ["transformer", "mlp"])
@pytest.mark.parametrize("skip", ["lower", "visual"])
def test_skip_at_zero_head(seq, skip, arch):
    """With the last layer zeroed the network outputs its skip: the lower bone, or (visual) the
    lower bone turned by the smallest rotation onto the visual direction where seen."""
    m = build_orient_model(OrientNetConfig(arch=arch, d_model=32, n_layers=1, skip=skip)).eval()
    with torch.no_grad():
        m.head.weight.zero_()
        m.head.bias.zero_()
    f = od.sequence_features(seq, od.OrientAugmentConfig(limb_rotation_prob=0.0),
                             np.random.default_rng(3))
    windows = f.x[od.window_indices(seq.n_frames)]
    with torch.no_grad():
        y = m(torch.from_numpy(windows)).numpy().astype(float)
    T = seq.n_frames
    R_out = y.reshape(T, 4, 3, 3)
    R_low = f.x[:, od.ROT].reshape(T, 4, 3, 3).astype(float)
    d_vis = f.x[:, od.VIS_DIR].reshape(T, 4, 3)
    seen = f.seen if skip == "visual" else np.zeros_like(f.seen)
    assert f.seen.any()
    np.testing.assert_allclose(R_out[~seen], R_low[~seen], atol=1e-6)
    if skip == "visual":
        np.testing.assert_allclose(R_out[seen][:, :, 1], d_vis[seen], atol=1e-4)
        assert np.abs(np.swapaxes(R_out, -1, -2) @ R_out - np.eye(3)).max() < 1e-4
        # The smallest turn: it is about the axis d(R_low) x d_vis (that axis is fixed).
        axis = geo.normalize(np.cross(R_low[seen][:, :, 1], d_vis[seen]))
        turn = R_out[seen] @ np.swapaxes(R_low[seen], -1, -2)
        np.testing.assert_allclose(np.einsum("nij,nj->ni", turn, axis), axis, atol=1e-4)
    with pytest.raises(InputError, match="skip"):
        OrientNetConfig(skip="nope")
    with pytest.raises(InputError, match="arch"):
        OrientNetConfig(arch="lstm")


def test_mlp_reads_the_strided_frames_exports_and_steps_online(tmp_path, seq):
    """The MLP sees frames 19, 17, ..., 1 of the window (stride 2, back from the last): a change
    in frame 0 or 18 leaves its output alone, one in frame 1 does not; ONNX == torch; the online
    ring buffer == the batch; a window of another length is a one-line error."""
    torch.manual_seed(0)
    cfg = OrientNetConfig(arch="mlp", d_model=32, n_layers=2, mlp_stride=2, body_cues=True)
    model = OrientMLP(cfg).eval()
    assert model.frames.tolist() == list(range(19, 0, -2))
    f = od.sequence_features(seq, body_cues=True)
    w = torch.from_numpy(f.x[od.window_indices(seq.n_frames)][30:40])
    with torch.no_grad():
        ref = model(w)
        for frame, same in ((0, True), (18, True), (1, False), (19, False)):
            w2 = w.clone()
            w2[:, frame, :36] += 0.5
            assert torch.allclose(model(w2), ref) == same, frame
    net = OrientationNetwork.from_file(export_onnx(model, tmp_path / "mlp.onnx"))
    assert net.body_cues and net.window == 20
    windows = f.x[od.window_indices(seq.n_frames)]
    with torch.no_grad():
        full = model(torch.from_numpy(windows)).numpy()
    assert np.abs(net.predict_root(windows) - full).max() < 1e-4
    R_step = np.stack([net.step(f.x[t], f.R_world_root[t]) for t in range(seq.n_frames)])
    np.testing.assert_allclose(R_step, od.decode_output(full, f.R_world_root), atol=1e-4)
    with pytest.raises(InputError, match="windows of 20 frames"):
        model(w[:, :10])


def test_limb_split_takes_the_arms_from_one_network_and_the_thighs_from_the_other(tmp_path, seq):
    torch.manual_seed(0)
    arms = small_model()
    legs = OrientMLP(OrientNetConfig(arch="mlp", d_model=16, n_layers=1)).eval()
    split = OrientLimbSplit(arms, legs).eval()
    f = od.sequence_features(seq)
    w = torch.from_numpy(f.x[od.window_indices(seq.n_frames)])
    with torch.no_grad():
        ya, yl, ys = arms(w).numpy(), legs(w).numpy(), split(w).numpy()
    thigh = np.zeros(36, bool)
    thigh[THIGH_OUTPUTS] = True
    assert thigh.sum() == 18 and thigh[18:].all()  # UPPER_BONES: two arms, then two thighs
    np.testing.assert_array_equal(ys[:, ~thigh], ya[:, ~thigh])
    np.testing.assert_array_equal(ys[:, thigh], yl[:, thigh])
    assert np.abs(ya[:, thigh] - yl[:, thigh]).max() > 1e-3
    net = OrientationNetwork.from_file(export_onnx(split, tmp_path / "split.onnx"))
    assert np.abs(net.predict_root(w.numpy()) - ys).max() < 1e-4
    cues = OrientMLP(OrientNetConfig(arch="mlp", d_model=16, n_layers=1, body_cues=True))
    with pytest.raises(InputError, match="differ in window or features"):
        OrientLimbSplit(arms, cues)
    # The same split made from the two exported files (ONNX level) is the same network.
    from egovip.fusion.orient_net import compose_limb_split_onnx

    pa, pl = export_onnx(arms, tmp_path / "a.onnx"), export_onnx(legs, tmp_path / "l.onnx")
    composed = OrientationNetwork.from_file(compose_limb_split_onnx(pa, pl, tmp_path / "c.onnx"))
    assert np.abs(composed.predict_root(w.numpy()) - ys).max() < 1e-5
    with pytest.raises(InputError, match="n_features"):
        compose_limb_split_onnx(pa, export_onnx(cues.eval(), tmp_path / "cues.onnx"),
                                tmp_path / "bad.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        compose_limb_split_onnx(pa, tmp_path / "junk.onnx", tmp_path / "bad.onnx")


def test_onnx_equals_torch_and_step_equals_batch(tmp_path, seq):
    model = small_model()
    path = export_onnx(model, tmp_path / "net.onnx", metadata={"fps": 30.0})
    net = OrientationNetwork.from_file(path)
    assert net.window == 20 and net.fps == 30.0
    f = od.sequence_features(seq, od.OrientAugmentConfig(), np.random.default_rng(2))
    windows = f.x[od.window_indices(seq.n_frames)]  # (T, 20, 72), padded at the start
    with torch.no_grad():
        ref = model(torch.from_numpy(windows)).numpy()
    assert np.abs(net.predict_root(windows) - ref).max() < 1e-4
    # Online: the ring buffer's window at every frame, including the padded start.
    R_ref = od.decode_output(ref, f.R_world_root)
    for _ in range(2):  # and again after reset()
        net.reset()
        R_step = np.stack([net.step(f.x[t], f.R_world_root[t]) for t in range(seq.n_frames)])
        assert np.degrees(geo.relative_angle(R_step, R_ref)).max() < 0.05
    np.testing.assert_allclose(net.run(f.x, f.R_world_root), R_step, atol=1e-6)
    # Outputs are world rotations.
    assert np.abs(np.linalg.det(R_step) - 1).max() < 1e-9
    with pytest.raises(InputError, match="features"):
        net.step(np.zeros(71), np.eye(3))
    assert not net.body_cues and net.n_features == 72


def test_mirror_augmented_network_is_exactly_left_right_symmetric(tmp_path, seq):
    """With the mirror test-time augmentation the output for the mirrored capture is the
    mirrored output (an untrained network is not symmetric by itself), online == offline, and
    the output is the mean of the two passes."""
    torch.manual_seed(1)
    model = OrientTransformer(OrientNetConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32,
                                              body_cues=True)).eval()
    path = export_onnx(model, tmp_path / "m.onnx")
    plain, tta = OrientationNetwork.from_file(path), OrientationNetwork.from_file(path, mirror=True)
    assert tta.mirror and not plain.mirror
    f0 = od.sequence_features(seq, body_cues=True)
    f1 = od.sequence_features(mirror_sequence(seq), body_cues=True)
    S = sk.mirror_matrix()
    R_root1 = S @ f0.R_world_root @ S

    def mirrored(R):  # world upper-bone rotations of the mirrored capture, mapped back
        return (S @ R @ S)[:, od.BONE4_MIRROR]

    gap_plain = geo.relative_angle(mirrored(plain.run(f1.x, R_root1)), plain.run(f0.x, f0.R_world_root))
    gap_tta = geo.relative_angle(mirrored(tta.run(f1.x, R_root1)), tta.run(f0.x, f0.R_world_root))
    assert np.degrees(gap_plain).max() > 0.5
    assert np.degrees(gap_tta).max() < 0.01
    R_run = tta.run(f0.x, f0.R_world_root)
    tta.reset()
    R_step = np.stack([tta.step(f0.x[t], f0.R_world_root[t]) for t in range(seq.n_frames)])
    assert np.degrees(geo.relative_angle(R_step, R_run)).max() < 0.01
    w = f0.x[od.window_indices(seq.n_frames)]
    mean = 0.5 * (plain.predict_root(w) + od.mirror_outputs(plain.predict_root(od.mirror_features(w))))
    np.testing.assert_allclose(R_run, od.decode_output(mean, f0.R_world_root), atol=1e-6)
    # A file with a fixed batch of 1 cannot take the mirrored window: a one-line error.
    import onnx

    proto = onnx.load(str(path))
    dim = proto.graph.input[0].type.tensor_type.shape.dim[0]
    dim.ClearField("dim_param")
    dim.dim_value = 1
    onnx.save(proto, str(tmp_path / "fixed.onnx"))
    assert not OrientationNetwork.from_file(tmp_path / "fixed.onnx").mirror
    with pytest.raises(InputError, match="fixed batch of 1"):
        OrientationNetwork.from_file(tmp_path / "fixed.onnx", mirror=True)


def test_the_thighs_mirror_pass_averages_the_thighs_alone_through_their_branch(tmp_path, seq):
    """``mirror_thighs``: on a limb-split file the mirrored window goes through the thighs'
    branch only (``thigh_branch_onnx``, the legs network exactly); the thighs are those of the
    full mirror pass and left-right symmetric, the arms those of the plain network; online ==
    offline. A one-network file has no branch and runs as without the option."""
    import onnxruntime as ort

    from egovip.fusion.orient_net import THIGH_OUTPUTS, compose_limb_split_onnx, thigh_branch_onnx

    torch.manual_seed(2)
    arms = small_model()
    legs = OrientMLP(OrientNetConfig(arch="mlp", d_model=16, n_layers=1)).eval()
    pa, pl = export_onnx(arms, tmp_path / "a.onnx"), export_onnx(legs, tmp_path / "l.onnx")
    split = compose_limb_split_onnx(pa, pl, tmp_path / "split.onnx")
    f0 = od.sequence_features(seq)
    f1 = od.sequence_features(mirror_sequence(seq))
    S = sk.mirror_matrix()
    R_root1 = S @ f0.R_world_root @ S
    w = f0.x[od.window_indices(seq.n_frames)]
    branch = thigh_branch_onnx(split)
    assert branch is not None and thigh_branch_onnx(pa) is None
    legs_net = OrientationNetwork.from_file(pl)
    y_branch = ort.InferenceSession(branch, providers=["CPUExecutionProvider"]).run(None, {"x": w})[0]
    np.testing.assert_allclose(y_branch, legs_net.predict_root(w), atol=1e-6)
    thigh_bones = [i for i, b in enumerate(od.UPPER_BONES) if "thigh" in b]
    arm_bones = [i for i, b in enumerate(od.UPPER_BONES) if "arm" in b]
    assert len(THIGH_OUTPUTS) == 9 * len(thigh_bones) == 18
    single = OrientationNetwork.from_file(pa, mirror_thighs=True)
    assert not single.mirror_thighs
    np.testing.assert_array_equal(single.run(f0.x, f0.R_world_root),
                                  OrientationNetwork.from_file(pa).run(f0.x, f0.R_world_root))
    plain = OrientationNetwork.from_file(split)
    full = OrientationNetwork.from_file(split, mirror=True)
    half = OrientationNetwork.from_file(split, mirror_thighs=True)
    assert half.mirror_thighs and half._thigh_session is not None
    assert not OrientationNetwork.from_file(split, mirror=True, mirror_thighs=True).mirror_thighs
    R_half, R_full = half.run(f0.x, f0.R_world_root), full.run(f0.x, f0.R_world_root)
    R_plain = plain.run(f0.x, f0.R_world_root)
    np.testing.assert_allclose(R_half[:, thigh_bones], R_full[:, thigh_bones], atol=1e-6)
    np.testing.assert_array_equal(R_half[:, arm_bones], R_plain[:, arm_bones])
    assert np.degrees(geo.relative_angle(R_half[:, thigh_bones],
                                         R_plain[:, thigh_bones])).max() > 0.5
    # the thighs are left-right symmetric: the mirrored capture's, mapped back, are the same
    R_m = (S @ half.run(f1.x, R_root1) @ S)[:, od.BONE4_MIRROR]
    assert np.degrees(geo.relative_angle(R_m[:, thigh_bones], R_half[:, thigh_bones])).max() < 0.01
    half.reset()
    R_step = np.stack([half.step(f0.x[t], f0.R_world_root[t]) for t in range(seq.n_frames)])
    assert np.degrees(geo.relative_angle(R_step, R_half)).max() < 0.01


def test_body_cue_network_onnx(tmp_path, seq):
    torch.manual_seed(0)
    model = OrientTransformer(OrientNetConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32,
                                              body_cues=True)).eval()
    net = OrientationNetwork.from_file(export_onnx(model, tmp_path / "cues.onnx"))
    assert net.body_cues and net.n_features == 77
    f = od.sequence_features(seq, body_cues=True)
    windows = f.x[od.window_indices(seq.n_frames)]
    with torch.no_grad():
        ref = model(torch.from_numpy(windows)).numpy()
    assert np.abs(net.predict_root(windows) - ref).max() < 1e-4
    # The cues matter: zeroing them changes the output.
    w0 = windows.copy()
    w0[..., od.BODY_CUES] = 0.0
    assert np.abs(net.predict_root(w0) - ref).max() > 1e-4
    with pytest.raises(InputError, match=r"\(77,\)"):
        net.step(f.x[0, :72], np.eye(3))


# ----------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    for split, motion, seed in (("train", "jumping_jack", 1), ("train", "arm_raise_side", 2),
                                ("train", "march", 3), ("val", "jumping_jack", 4)):
        write_seq(root / "sequences" / split / f"{motion}_{seed}.npz",
                  synthetic_arrays(motion, 3.0, seed))
    return root


def test_outside_weight_marks_the_limbs_out_of_view_and_weights_their_windows():
    """upper_bone_outside: a limb whose elbow or wrist (knee or ankle) is outside both views;
    sample weights scale both loss terms per window and bone; the config checks the value."""
    vis = np.zeros((4, 2, sk.K), dtype=np.int8)  # frame 0: everything visible
    j = sk.JOINTS.index
    vis[1, :, j("l_wrist")] = 2                  # left wrist out of both views
    vis[2, 0, j("r_elbow")] = 2                  # right elbow out of one view only: not outside
    vis[2, 1, j("r_elbow")] = 1
    vis[3, :, j("r_knee")] = 2                   # right knee out of both views
    vis[3, :, j("l_shoulder")] = 2               # a base joint does not count
    out = od.upper_bone_outside(vis)
    assert out.tolist() == [[False] * 4, [True, False, False, False], [False] * 4,
                            [False, False, False, True]]
    torch.manual_seed(1)
    y, y_gt = torch.randn(6, 36), torch.randn(6, 36)
    seen = (torch.rand(6, 4) > 0.5).float()
    base = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5)
    assert torch.allclose(base.total, orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5,
                                                  sample_weights=torch.ones(6, 4)).total)
    # Weight 0 on window 0: the loss equals the other windows' mean times 5/6.
    w = torch.ones(6, 4)
    w[0] = 0.0
    rest = orient_loss(y[1:], y_gt[1:], seen[1:], 3.0, unseen_dir_weight=0.5)
    got = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5, sample_weights=w)
    assert torch.allclose(got.total, rest.total * 5 / 6, atol=1e-6)
    # Weight 3 on one bone of one window equals that window's bone counted three times.
    w = torch.ones(6, 4)
    w[2, 1] = 3.0
    got = orient_loss(y, y_gt, seen, 3.0, unseen_dir_weight=0.5, sample_weights=w)
    one = orient_loss(y[2:3], y_gt[2:3], seen[2:3], 3.0, unseen_dir_weight=0.5,
                      bone_weights=torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.allclose(got.total, base.total + 2 * one.total / 6, atol=1e-6)
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(InputError, match="outside_weight"):
            OrientTrainConfig(outside_weight=bad)
    cfg = OrientTrainConfig(outside_weight=3)
    assert OrientTrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    old = cfg.to_dict()
    del old["outside_weight"]  # a config written before the option
    assert OrientTrainConfig.from_dict(old).outside_weight == 1.0


def test_tiny_training_lowers_loss_exports_and_resumes(tmp_path, tiny_dataset):
    cfg = OrientTrainConfig(
        epochs=6, batch_size=32, lr=3e-3, warmup_steps=5, window_fraction=1.0, seed=0,
        net=OrientNetConfig(d_model=32, n_heads=4, n_layers=1, d_ff=64, skip="none"))
    out = tmp_path / "run"
    res = train_orient(tiny_dataset, out, cfg, command="pytest tiny")
    rows = [json.loads(line) for line in (out / "loss_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(1, 7))
    # No skip: the layers must learn everything (measured 3.2 -> 1.1 train, 2.1 -> 0.44 val).
    assert rows[-1]["train_loss"] < 0.6 * rows[0]["train_loss"]
    assert rows[-1]["val_loss"] < 0.5 * rows[0]["val_loss"]
    assert res.onnx_max_abs_diff < 1e-4 and res.onnx_path.is_file()
    card = (out / "orient_net.md").read_text()
    assert "pytest tiny" in card and "Seed: 0" in card
    m = res.metrics["val"]
    assert m["windows"] == 90 and m["net"]["rot_deg"]["all"]["mean"] is not None
    assert 0.0 <= m["outside_fraction"] <= 1.0 and set(m["net_outside_rot_deg"]) == set(
        od.UPPER_BONES)
    # The batches' outside flags are those of each window's last frame.
    seqs = od.load_split(tiny_dataset, "train")
    vis = seqs[1].visibility.copy()
    vis[5:9, :, sk.JOINTS.index("l_wrist")] = 2  # the left wrist leaves both views
    seqs[1] = dataclasses.replace(seqs[1], visibility=vis)
    ds = od.OrientWindowDataset(seqs, augment=od.OrientAugmentConfig.clean())
    flags = ds.get_batch(np.arange(len(ds))).outside.numpy().astype(bool)
    want = np.concatenate([od.upper_bone_outside(q.visibility) for q in seqs])
    assert np.array_equal(flags, want) and flags[:, 0].sum() >= 4
    # Resume through the command-line handler: two more epochs continue the log from epoch 7.
    args = argparse.Namespace(data=[str(tiny_dataset)], out=str(out), epochs=8, batch_size=32,
                              lr=3e-3, seed=0, max_minutes=None, no_resume=False, threads=1,
                              d_model=32, layers=1, heads=4, d_ff=64, skip="none")
    assert cli_train_orient(args) == 0
    rows2 = [json.loads(line) for line in (out / "loss_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows2] == list(range(1, 9))
    assert rows2[6]["train_loss"] < rows[0]["train_loss"]
    # A different network cannot resume from that checkpoint.
    cfg3 = dataclasses.replace(cfg, net=OrientNetConfig(d_model=16, n_heads=2))
    with pytest.raises(InputError, match=r"last\.pt"):
        train_orient(tiny_dataset, out, cfg3)


def test_cli_window_length_reaches_the_onnx_file_and_the_online_step(tmp_path, tiny_dataset):
    """``egovip train orient --window 6 --dir-weight 2.5``: the network, its ONNX file and the
    online step all use 6-frame windows, the config keeps the weight; a window under 1 frame
    or a negative weight is a one-line error."""
    args = argparse.Namespace(data=[str(tiny_dataset)], out=str(tmp_path / "w6"), epochs=1,
                              batch_size=32, lr=3e-3, seed=0, max_minutes=None, no_resume=False,
                              threads=1, d_model=16, layers=1, heads=2, d_ff=32, skip="none",
                              window=6, dir_weight=2.5)
    assert cli_train_orient(args) == 0
    saved = json.loads((tmp_path / "w6" / "config.json").read_text())
    assert saved["dir_weight"] == 2.5 and saved["net"]["window"] == 6
    net = OrientationNetwork.from_file(tmp_path / "w6" / "orient_net.onnx")
    assert net.window == 6
    x = np.random.default_rng(0).normal(size=(9, net.n_features)).astype(np.float32)
    for t in range(9):
        net.push(x[t])
    np.testing.assert_array_equal(net.window_features(), x[3:9])  # the last 6 frames
    online = net.predict_root(net.window_features()[None])
    assert online.shape == (1, 36) and np.isfinite(online).all()
    np.testing.assert_array_equal(online, net.predict_root(x[None, 3:9]))
    with pytest.raises(InputError, match="--window"):
        cli_train_orient(argparse.Namespace(**{**vars(args), "window": 0,
                                               "out": str(tmp_path / "w0")}))
    with pytest.raises(InputError, match="--dir-weight"):
        cli_train_orient(argparse.Namespace(**{**vars(args), "dir_weight": -1.0,
                                               "out": str(tmp_path / "dw")}))


# ----------------------------------------------------------------------------- bad input


def test_bad_input(tmp_path, seq_arrays):
    bad = dict(seq_arrays)
    del bad["imu_acc"]
    write_seq(tmp_path / "no_acc.npz", bad)
    with pytest.raises(InputError, match=r"no_acc\.npz.*imu_acc"):
        od.load_orient_sequence(tmp_path / "no_acc.npz")
    bad = dict(seq_arrays, gt_joints=seq_arrays["gt_joints"].copy())
    bad["gt_joints"][5, 3, 1] = np.nan
    write_seq(tmp_path / "nan.npz", bad)
    with pytest.raises(InputError, match="non-finite"):
        od.load_orient_sequence(tmp_path / "nan.npz")
    bad = dict(seq_arrays, imu_sites=np.array(["l_wrist", "r_wrist", "l_ankle", "x", "a", "b",
                                                "c", "d"]))
    write_seq(tmp_path / "sites.npz", bad)
    with pytest.raises(InputError, match="r_ankle"):
        od.load_orient_sequence(tmp_path / "sites.npz")
    with pytest.raises(InputError, match="not found"):
        od.load_orient_sequence(tmp_path / "missing.npz")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match=r"junk\.onnx"):
        OrientationNetwork.from_file(tmp_path / "junk.onnx")
    with pytest.raises(InputError, match="no training sequences"):
        train_orient(tmp_path, tmp_path / "out", OrientTrainConfig(epochs=1))


def test_augment_file(tmp_path, seq_arrays):
    from egovip.fusion.orient_train import load_augment_config

    good = tmp_path / "aug.json"
    good.write_text(json.dumps({"offset_error_deg": 14, "dir_noise_deg": [2, 5]}))
    aug = load_augment_config(good)
    assert aug.offset_error_deg == 14.0 and aug.dir_noise_deg == (2.0, 5.0)
    assert aug.root_bias_deg == od.OrientAugmentConfig().root_bias_deg  # the rest: defaults
    for text, msg in (('{"offset_err": 3}', "unknown field.*offset_err"),
                      ('{"offset_error_deg": "big"}', "offset_error_deg"),
                      ('{"dir_noise_deg": [1]}', "dir_noise_deg"),
                      ('{"max_visual_lag": 1.5}', "max_visual_lag"),
                      ('{"speed_range": [1.2, 0.8]}', "bad.json.*speed_range"),
                      ("[1, 2]", "JSON object"), ("{", "invalid JSON")):
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(InputError, match=msg):
            load_augment_config(tmp_path / "bad.json")
    # A sequence without a headset track cannot give body cues.
    bad = {k: v for k, v in seq_arrays.items() if k != "gt_T_world_head"}
    write_seq(tmp_path / "nohead.npz", bad)
    s = od.load_orient_sequence(tmp_path / "nohead.npz")
    assert s.p_world_head is None
    with pytest.raises(InputError, match="headset track"):
        od.sequence_features(s, body_cues=True)


def test_ensemble_of_runs_is_the_mean_of_its_members(tmp_path, tiny_dataset):
    from egovip.fusion.orient_train import ensemble_orient

    runs = []
    for seed in (0, 1):
        cfg = OrientTrainConfig(epochs=2, batch_size=32, warmup_steps=2, window_fraction=0.5,
                                seed=seed, net=OrientNetConfig(d_model=16, n_heads=2,
                                                               n_layers=1, d_ff=32))
        train_orient(tiny_dataset, tmp_path / f"run{seed}", cfg, command=f"pytest seed {seed}")
        runs.append(tmp_path / f"run{seed}")
    res = ensemble_orient(runs, tiny_dataset, tmp_path / "ens", command="pytest ensemble")
    ens = OrientationNetwork.from_file(res.onnx_path)
    members = [OrientationNetwork.from_file(r / "orient_net.onnx") for r in runs]
    seq = od.load_split(tiny_dataset, "val")[0]
    f = od.sequence_features(seq, od.OrientAugmentConfig(), np.random.default_rng(0))
    w = f.x[od.window_indices(seq.n_frames)]
    mean = np.mean([m.predict_root(w) for m in members], axis=0)
    assert np.abs(ens.predict_root(w) - mean).max() < 1e-4
    # The two members differ (else the test could not tell a mean from a copy).
    assert np.abs(members[0].predict_root(w) - members[1].predict_root(w)).max() > 1e-3
    card = res.card_path.read_text()
    assert "pytest seed 0" in card and "pytest seed 1" in card and "pytest ensemble" in card
    assert res.metrics["val"]["net"]["rot_deg"]["all"]["mean"] is not None
    with pytest.raises(InputError, match="at least 2"):
        ensemble_orient(runs[:1], tiny_dataset, tmp_path / "one")
    # --leg-runs: the upper arms from the first group's mean, the thighs from the second's;
    # then one run in each group is enough.
    cfg = OrientTrainConfig(epochs=2, batch_size=32, warmup_steps=2, window_fraction=0.5,
                            seed=2, net=OrientNetConfig(arch="mlp", d_model=16, n_layers=1))
    train_orient(tiny_dataset, tmp_path / "mlp", cfg, command="pytest mlp")
    legs = OrientationNetwork.from_file(tmp_path / "mlp" / "orient_net.onnx")
    res2 = ensemble_orient(runs, tiny_dataset, tmp_path / "split", command="pytest split",
                           leg_runs=[tmp_path / "mlp"])
    got = OrientationNetwork.from_file(res2.onnx_path).predict_root(w)
    assert np.abs(got[:, :18] - mean[:, :18]).max() < 1e-4
    assert np.abs(got[:, 18:] - legs.predict_root(w)[:, 18:]).max() < 1e-4
    card2 = res2.card_path.read_text()
    assert "thighs from 1" in card2 and "| thighs |" in card2 and "pytest mlp" in card2
    one = ensemble_orient(runs[:1], tiny_dataset, tmp_path / "split1", leg_runs=[tmp_path / "mlp"])
    got1 = OrientationNetwork.from_file(one.onnx_path).predict_root(w)
    assert np.abs(got1[:, :18] - members[0].predict_root(w)[:, :18]).max() < 1e-4
    # --arms-onnx: the upper arms of an exported file (here the ensemble), the thighs of runs,
    # composed at the ONNX level; through the command line, with its one-line errors.
    from egovip.cli import main as cli_main

    out = tmp_path / "composed"
    assert cli_main(["train", "orient-ensemble", "--arms-onnx", str(res.onnx_path), "--leg-runs",
                     str(runs[1]), str(tmp_path / "mlp"), "--data", str(tiny_dataset),
                     "--out", str(out)]) == 0
    comp = OrientationNetwork.from_file(out / "orient_net.onnx").predict_root(w)
    legs2 = OrientationNetwork.from_file(out / "legs" / "orient_net.onnx").predict_root(w)
    np.testing.assert_array_equal(comp[:, :18], ens.predict_root(w)[:, :18])
    np.testing.assert_array_equal(comp[:, 18:], legs2[:, 18:])
    two = np.mean([members[1].predict_root(w), legs.predict_root(w)], axis=0)
    assert np.abs(legs2[:, 18:] - two[:, 18:]).max() < 1e-4
    card3 = (out / "orient_net.md").read_text()
    assert "--arms-onnx" in card3 and "pytest ensemble" in card3 and "pytest mlp" in card3
    assert cli_main(["train", "orient-ensemble", "--data", str(tiny_dataset), "--out",
                     str(tmp_path / "x")]) == 2
    assert cli_main(["train", "orient-ensemble", "--arms-onnx", str(tmp_path / "none.onnx"),
                     "--leg-runs", str(runs[1]), "--data", str(tiny_dataset), "--out",
                     str(tmp_path / "y")]) == 2
    with pytest.raises(InputError, match=r"config\.json"):
        ensemble_orient([runs[0], tmp_path / "nothing"], tiny_dataset, tmp_path / "bad")


def test_quantized_network_is_close_to_the_float_one_and_batch_invariant(tmp_path, tiny_dataset):
    """``egovip train orient-quantize``: int8 weights (a quarter of the float file's bytes for
    the weight matrices), the metadata kept, outputs within a measured bound of the float
    file; since its activations are quantized over the whole input, a batch goes in one
    window at a time, so ``run`` equals ``step`` exactly; bad sources are one-line errors."""
    import onnx

    from egovip.cli import main as cli_main
    from egovip.fusion.orient_net import QUANT_KEY
    from egovip.fusion.orient_train import _rotation_change_deg

    cfg = OrientTrainConfig(epochs=2, batch_size=32, warmup_steps=2, window_fraction=0.5, seed=3,
                            net=OrientNetConfig(arch="mlp", d_model=256, n_layers=2))
    run = tmp_path / "mlp"
    train_orient(tiny_dataset, run, cfg, command="pytest mlp 256")
    out = tmp_path / "q"
    assert cli_main(["train", "orient-quantize", "--onnx", str(run / "orient_net.onnx"),
                     "--data", str(tiny_dataset), "--out", str(out)]) == 0
    f32 = OrientationNetwork.from_file(run / "orient_net.onnx")
    q8 = OrientationNetwork.from_file(out / "orient_net.onnx")
    assert q8.quantized and not f32.quantized
    assert (q8.window, q8.n_features, q8.fps) == (f32.window, f32.n_features, f32.fps)
    meta = {p.key: p.value for p in onnx.load(str(out / "orient_net.onnx")).metadata_props}
    assert "reduced range" in meta[QUANT_KEY] and meta["format"] == f32.metadata["format"]
    # 256 x 720 + 256 x 256 float weights (0.99 MB) -> int8
    assert (out / "orient_net.onnx").stat().st_size < 0.4 * (run / "orient_net.onnx").stat().st_size
    seq = od.load_split(tiny_dataset, "val")[0]
    f = od.sequence_features(seq, od.OrientAugmentConfig(), np.random.default_rng(0))
    w = f.x[od.window_indices(seq.n_frames)]
    yq, yf = q8.predict_root(w), f32.predict_root(w)
    ang = _rotation_change_deg(yq, yf)
    # measured: mean 0.2-0.3, max 1-2 degrees; a float copy would give 0
    assert 1e-3 < ang.mean() < 1.0 and ang.max() < 5.0, (ang.mean(), ang.max())
    # batch invariance: the batch equals the windows one by one, and run() equals step()
    one = np.concatenate([q8.predict_root(w[i : i + 1]) for i in range(len(w))])
    np.testing.assert_array_equal(yq, one)
    together = q8._session.run(None, {"x": w.astype(np.float32)})[0]
    assert np.abs(together - one).max() > 0  # what a batched call would have given instead
    R = np.broadcast_to(np.eye(3), (len(f.x), 3, 3))
    offline = q8.run(f.x, R)
    q8.reset()
    for t in range(len(f.x)):
        np.testing.assert_array_equal(q8.step(f.x[t], R[t]), offline[t])
    # ... with the mirror pass too (each window and its mirror in calls of their own)
    q8m = OrientationNetwork.from_file(out / "orient_net.onnx", mirror=True)
    offline_m = q8m.run(f.x, R)
    assert np.abs(offline_m - offline).max() > 1e-4  # the mirror pass does change the output
    q8m.reset()
    for t in range(len(f.x)):
        np.testing.assert_array_equal(q8m.step(f.x[t], R[t]), offline_m[t])
    card = json.loads((out / "orient_net.json").read_text())
    assert card["source"]["card"]["command"] == "pytest mlp 256"
    assert card["change_vs_float"]["val"]["windows"] == 90
    assert "orient-quantize" in (out / "orient_net.md").read_text()
    # bad sources: already quantized, no card, not a network
    assert cli_main(["train", "orient-quantize", "--onnx", str(out / "orient_net.onnx"), "--data",
                     str(tiny_dataset), "--out", str(tmp_path / "qq")]) == 2
    bare = tmp_path / "bare.onnx"
    bare.write_bytes((run / "orient_net.onnx").read_bytes())
    assert cli_main(["train", "orient-quantize", "--onnx", str(bare), "--data", str(tiny_dataset),
                     "--out", str(tmp_path / "qb")]) == 2
    before = (run / "orient_net.onnx").read_bytes()  # --out on the source: refused, kept
    assert cli_main(["train", "orient-quantize", "--onnx", str(run / "orient_net.onnx"), "--data",
                     str(tiny_dataset), "--out", str(run)]) == 2
    assert (run / "orient_net.onnx").read_bytes() == before
    assert not list(out.glob(".*partial"))  # the int8 file was renamed once its card was written
    junk = tmp_path / "junk.onnx"
    junk.write_text("not onnx")
    with pytest.raises(InputError, match=r"junk\.onnx"):
        quantize_onnx(junk, tmp_path / "qj.onnx")
    # --legs-onnx: float arms with the int8 file's thighs. The composed file is quantized (one
    # window a call) and equals its parts; composed again with that split as its thighs, only
    # the split's thigh branch is kept (no node of its arms left in the graph).
    comp = tmp_path / "comp"
    assert cli_main(["train", "orient-ensemble", "--arms-onnx", str(run / "orient_net.onnx"),
                     "--legs-onnx", str(out / "orient_net.onnx"), "--data", str(tiny_dataset),
                     "--out", str(comp)]) == 0
    c = OrientationNetwork.from_file(comp / "orient_net.onnx")
    assert c.quantized
    yc = c.predict_root(w)
    np.testing.assert_array_equal(yc[:, 18:], yq[:, 18:])
    assert np.abs(yc[:, :18] - yf[:, :18]).max() < 1e-5
    card_c = json.loads((comp / "orient_net.json").read_text())
    assert card_c["legs"]["card"]["source"]["card"]["command"] == "pytest mlp 256"
    assert "--legs-onnx" in (comp / "orient_net.md").read_text()
    from egovip.fusion.orient_net import compose_limb_split_onnx

    nested = compose_limb_split_onnx(run / "orient_net.onnx", comp / "orient_net.onnx",
                                     tmp_path / "nested.onnx")
    names = [n.name for n in onnx.load(str(nested)).graph.node]
    assert not any(n.startswith("legs/arms/") for n in names)
    assert any(n.startswith("legs/legs/") for n in names)
    yn = OrientationNetwork.from_file(nested).predict_root(w)
    np.testing.assert_array_equal(yn[:, 18:], yq[:, 18:])
    assert cli_main(["train", "orient-ensemble", "--arms-onnx", str(run / "orient_net.onnx"),
                     "--legs-onnx", str(out / "orient_net.onnx"), "--leg-runs", str(run),
                     "--data", str(tiny_dataset), "--out", str(tmp_path / "z")]) == 2

