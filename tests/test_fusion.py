"""Fusion (paper 4.3, 4.4, 4.6): multi-view joints, online IMU offsets, body fit.

Inputs are built from arrays: built-in procedural motions put on the skeleton by forward
kinematics, a headset on the head bone, visibility from the cameras' fields of view (no
body occlusion: that needs the renderer), detections by ``simulated_detections``.
"""

import dataclasses
import logging
import time

import numpy as np
import pytest

from egovip import geometry as geo
from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.fusion import (
    BodyFit,
    BodyFitConfig,
    CameraBatch,
    DetectionFrame,
    ImuCalibConfig,
    ImuCalibration,
    ImuOffsetCalibrator,
    JointWeights,
    MultiViewConfig,
    MultiViewFusion,
    bone_rotation_from_imu,
    correct_orientation,
    inertial_direction,
    simulated_detections,
    triangulate_direct,
)
from egovip.fusion.multiview import PARENT
from egovip.motion.procedural import make_motion
from egovip.rig import default_rig
from egovip.sim.imu import ImuSimConfig, heading_reset, simulate_imu

log = logging.getLogger(__name__)

RIG = default_rig()
CAMS = [RIG.camera("left"), RIG.camera("right")]
FPS = 30.0
NO_NOISE = dict(px_noise=0.0, depth_noise=0.0, miss_rate=0.0, outlier_rate=0.0)


# ----------------------------------------------------------------------------- test inputs
def headset_pose(joints_ext: np.ndarray, R_head_bone: np.ndarray) -> np.ndarray:
    """T_world_head (T, 4, 4) on the head bone: axes (right, forward, up) = (-s_x, s_z, s_y),
    10 cm in front of and 15 cm below the top of the head."""
    R = np.stack([-R_head_bone[..., 0], R_head_bone[..., 2], R_head_bone[..., 1]], -1)
    p = joints_ext[:, sk.J["head"]] + R @ np.array([0.0, 0.10, -0.15])
    return geo.make_T(R, p)


def fov_visibility(joints: np.ndarray, T_world_head: np.ndarray) -> np.ndarray:
    """(T, 2, 13) codes: 0 inside a camera's field of view, 2 outside (torso always 0)."""
    T_head_world = geo.invert_T(T_world_head)
    j_head = geo.transform_points(T_head_world, joints)
    vis = np.full((len(joints), 2, sk.K), 2, np.int8)
    for c, cam in enumerate(CAMS):
        p_cam = geo.transform_points(geo.invert_T(cam.T_head_cam), j_head)
        vis[:, c][cam.in_fov(p_cam)] = 0
    torso = [sk.J[n] for n in sk.TORSO_JOINTS]
    vis[:, :, torso] = 0
    return vis


def sequence(names=("arm_raise_side",), seconds=4.0, seed=0, lengths=None) -> dict:
    """Ground truth of built-in motions played one after another (each starts and ends
    standing), as a capture's groundtruth.npz would hold it."""
    lengths = sk.DEFAULT_BONE_LENGTHS if lengths is None else lengths
    parts = [make_motion(n, seconds=seconds, seed=seed + i, fps=FPS, bone_lengths=lengths)
             for i, n in enumerate(names)]
    root_pos = np.concatenate([m.root_pos for m in parts])
    bone_rot = np.concatenate([m.bone_rot for m in parts])
    joints_ext = sk.forward_kinematics(root_pos, bone_rot, lengths)
    T_world_head = headset_pose(joints_ext, bone_rot[:, sk.B["head"]])
    joints = joints_ext[:, : sk.K]
    return dict(
        joints=joints, joints_ext=joints_ext, bone_rot_all=bone_rot,
        bone_rot=bone_rot[:, sk.LIMB_BONE_IDX], T_world_head=T_world_head,
        visibility=fov_visibility(joints, T_world_head), bone_lengths=np.asarray(lengths),
    )


def run_fusion(gt, dets, config=None, feedback=None):
    """Per-frame world joints (T, 13, 3), valid flags and step times of MultiViewFusion."""
    fusion = MultiViewFusion(RIG, config)
    out, valid, ms = [], [], []
    for t, det in enumerate(dets):
        prev = None if feedback is None or t == 0 else feedback[t - 1]
        r = fusion.step(det, gt["T_world_head"][t], prev)
        out.append(r.joints_world)
        valid.append(r.valid)
        ms.append(r.elapsed_ms)
    return np.array(out), np.array(valid), np.array(ms), fusion


@pytest.fixture(scope="module")
def arms():
    return sequence(("arm_raise_side", "wave"), seconds=3.0)


# ----------------------------------------------------------------------------- cameras
def test_projection_and_jacobian_match_the_camera_model_and_finite_differences():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 3)) * 0.4 + [0.0, 0.1, -0.6]
    X[0] = CAMS[0].T_head_cam[:3, :3] @ [1e-9, 0.0, 0.5] + CAMS[0].T_head_cam[:3, 3]  # on axis
    X[1] = CAMS[0].T_head_cam[:3, :3] @ [0.5, 0.0, -0.1] + CAMS[0].T_head_cam[:3, 3]  # beyond FoV
    cb = CameraBatch(CAMS)
    m, J = cb.project_with_jacobian(X)
    for c, cam in enumerate(CAMS):
        p_cam = geo.transform_points(geo.invert_T(cam.T_head_cam), X)
        assert np.abs(m[c, :, :2] - cam.project(p_cam)).max() < 1e-9
        assert np.abs(m[c, :, 2] - np.linalg.norm(p_cam, axis=-1)).max() < 1e-12
    h = 1e-6
    proj = cb.project_with_jacobian
    J_num = np.stack([(proj(X + h * e)[0] - proj(X - h * e)[0]) / (2 * h) for e in np.eye(3)], -1)
    rel = np.abs(J_num - J).max() / np.abs(J).max()
    assert rel < 1e-6


# ----------------------------------------------------------------------------- detections
def test_detection_frame_rejects_bad_input():
    good = dict(px=np.zeros((2, 13, 2)), depth=np.ones((2, 13)), conf=np.ones((2, 13)),
                visible=np.ones((2, 13), bool), p_head=np.zeros((2, 13, 3)))
    DetectionFrame(**good)
    with pytest.raises(InputError, match="depth must be"):
        DetectionFrame(**{**good, "depth": np.ones((2, 12))})
    px = good["px"].copy()
    px[1, 5, 0] = np.nan
    with pytest.raises(InputError, match="l_wrist"):
        DetectionFrame(**{**good, "px": px})
    # NaN is fine where the joint is not visible.
    vis = good["visible"].copy()
    vis[1, 5] = False
    DetectionFrame(**{**good, "px": px, "visible": vis})
    with pytest.raises(InputError, match="not positive"):
        DetectionFrame(**{**good, "depth": np.zeros((2, 13))})


def test_simulated_detections_are_the_truth_without_noise(arms):
    dets = simulated_detections(arms, RIG, 0, **NO_NOISE)
    T_head_world = geo.invert_T(arms["T_world_head"])
    j_head = geo.transform_points(T_head_world, arms["joints"])
    for t in (0, 40, 120):
        d = dets[t]
        assert np.array_equal(d.visible, arms["visibility"][t] == 0)
        err = np.linalg.norm(d.p_head - j_head[t][None], axis=-1)[d.visible]
        assert err.max() < 1e-9
        assert np.all(np.isnan(d.px[~d.visible]))
    # Back-projection from pixels and depths alone gives the same points.
    d = dets[40]
    again = DetectionFrame.from_pixels(d.px, d.depth, d.conf, d.visible, CAMS)
    assert np.allclose(again.p_head[d.visible], d.p_head[d.visible], atol=1e-9)
    # With noise: outliers appear at about the asked rate and misses remove detections.
    noisy = simulated_detections(arms, RIG, 1, outlier_rate=0.1, miss_rate=0.2)
    vis = np.array([d.visible for d in noisy])
    assert abs(vis.sum() / (arms["visibility"] == 0).sum() - 0.8) < 0.03
    err = np.concatenate([np.linalg.norm(d.p_head - j_head[t][None], axis=-1)[d.visible]
                          for t, d in enumerate(noisy)])
    assert 0.05 < np.mean(err > 0.15) < 0.15


# ----------------------------------------------------------------------------- multi-view
def test_noise_free_detections_give_the_true_joints(arms):
    true_lengths = dict(rest_bone_lengths=tuple(arms["bone_lengths"]))
    # A body standing still: every prior agrees with the measurements.
    still = {k: (np.repeat(v[:1], 10, axis=0) if k != "bone_lengths" else v)
             for k, v in arms.items()}
    dets = simulated_detections(still, RIG, 0, **NO_NOISE)
    J, valid, _, _ = run_fusion(still, dets, MultiViewConfig(**true_lengths))
    err = np.linalg.norm(J - still["joints"], axis=-1)[valid]
    assert valid[:, :9].all() and err.max() < 1e-6
    # A moving body with the priors off (w_l = w_t = 0): the measurements alone, exact.
    off = MultiViewConfig(
        torso=JointWeights(1.0, 0.0, 0.0), arm=JointWeights(2.0, 0.0, 0.0),
        leg=JointWeights(1.0, 0.0, 0.0), **true_lengths,
    )
    dets = simulated_detections(arms, RIG, 0, **NO_NOISE)
    J, valid, _, _ = run_fusion(arms, dets, off)
    err = np.linalg.norm(J - arms["joints"], axis=-1)[valid]
    assert err.max() < 1e-6
    # With the paper's priors, the temporal term lags a moving joint a little (the torso,
    # w_t = 10, most along the camera rays).
    J, valid, _, _ = run_fusion(arms, dets, MultiViewConfig(**true_lengths))
    err = np.linalg.norm(J - arms["joints"], axis=-1)[valid]
    speed = np.linalg.norm(np.diff(arms["joints"], axis=0), axis=-1).max()
    log.info("noise-free, paper weights: mean %.2f mm, p99 %.2f mm, max %.2f mm (fastest joint "
             "%.0f mm/frame)", err.mean() * 1e3, np.percentile(err, 99) * 1e3, err.max() * 1e3,
             speed * 1e3)
    assert err.mean() < 1e-3
    assert np.percentile(err, 99) < 0.1 * speed


def test_multiview_beats_direct_triangulation_on_noisy_detections(arms):
    errs_mv, errs_tri, times = [], [], []
    for seed in range(2):
        dets = simulated_detections(arms, RIG, seed, px_noise=2.0, depth_noise=0.03,
                                    miss_rate=0.05, outlier_rate=0.03)
        J, valid, ms, _ = run_fusion(arms, dets)
        tri = np.array([triangulate_direct(d, CAMS).world(arms["T_world_head"][t])
                        for t, d in enumerate(dets)])
        both = valid & np.isfinite(tri).all(-1)
        errs_mv.append(np.linalg.norm(J - arms["joints"], axis=-1)[both])
        errs_tri.append(np.linalg.norm(tri - arms["joints"], axis=-1)[both])
        times.append(ms[1:])
    mv, tri = np.concatenate(errs_mv), np.concatenate(errs_tri)
    ms = np.concatenate(times)
    log.info("joint error, multi-view: mean %.1f mm, p95 %.1f mm; direct triangulation: "
             "mean %.1f mm, p95 %.1f mm; %d joint-frames", mv.mean() * 1e3,
             np.percentile(mv, 95) * 1e3, tri.mean() * 1e3, np.percentile(tri, 95) * 1e3, len(mv))
    log.info("MultiViewFusion.step: median %.3f ms, p99 %.3f ms a frame", np.median(ms),
             np.percentile(ms, 99))
    assert mv.mean() < 0.6 * tri.mean()
    assert np.percentile(mv, 95) < np.percentile(tri, 95)
    assert mv.mean() < 0.03


def test_joint_schedule_reaches_the_levels_fixed_point(arms):
    """The Jacobi sweep (every joint at once, parents at their current iterate) and the
    parents-first levels minimise the same energy: run to convergence they agree (but where
    an outlier gives the robust cost two minima, and the paths end in different ones); at
    the default 3 iterations their errors are the same."""
    dets = simulated_detections(arms, RIG, 1, px_noise=2.0, depth_noise=0.03,
                                miss_rate=0.05, outlier_rate=0.03)
    out = {}
    for sched in ("levels", "joint"):
        for it in (3, 40):
            out[sched, it] = run_fusion(arms, dets, MultiViewConfig(schedule=sched,
                                                                    iterations=it))[:2]
    (Ja, va), (Jb, vb) = out["levels", 40], out["joint", 40]
    assert np.array_equal(va, vb)
    gap = np.linalg.norm(Ja - Jb, axis=-1)[va]
    log.info("levels vs joint, 40 iterations: %.3f %% of joint-frames differ by > 0.1 mm "
             "(max %.2g m, median %.2g m)", 100 * np.mean(gap > 1e-4), gap.max(), np.median(gap))
    assert np.median(gap) < 1e-9 and np.mean(gap > 1e-4) < 0.002
    (Ja, va), (Jb, vb) = out["levels", 3], out["joint", 3]
    assert np.array_equal(va, vb)
    gap = np.linalg.norm(Ja - Jb, axis=-1)[va]
    err_a = np.linalg.norm(Ja - arms["joints"], axis=-1)[va]
    err_b = np.linalg.norm(Jb - arms["joints"], axis=-1)[va]
    log.info("3 iterations: gap p99 %.2f mm; error levels %.2f mm, joint %.2f mm",
             np.percentile(gap, 99) * 1e3, err_a.mean() * 1e3, err_b.mean() * 1e3)
    assert np.percentile(gap, 99) < 0.003 and abs(err_a.mean() - err_b.mean()) < 1e-4
    with pytest.raises(InputError, match="schedule"):
        MultiViewConfig(schedule="gauss-seidel")


def test_temporal_filter_rejects_a_bone_that_turns_too_fast(arms):
    still = {k: (np.repeat(v[:1], 12, axis=0) if k != "bone_lengths" else v)
             for k, v in arms.items()}
    dets = simulated_detections(still, RIG, 0, **NO_NOISE)
    w = sk.J["l_wrist"]
    assert dets[0].visible[:, w].all()
    cam = CAMS[0]
    T_head_world = geo.invert_T(still["T_world_head"][0])
    j_head = geo.transform_points(T_head_world, still["joints"][0])
    elbow, wrist = j_head[sk.J["l_elbow"]], j_head[w]

    def turned(deg):
        """The wrist with the forearm turned by ``deg`` about a horizontal axis."""
        axis = geo.normalize(np.cross(wrist - elbow, [0.0, 0.0, 1.0]))
        return elbow + geo.axis_angle(axis, np.radians(deg)) @ (wrist - elbow)

    def moved(det, c, p_head):
        d = dataclasses.replace(det)
        d.p_head = det.p_head.copy()
        d.px = det.px.copy()
        d.depth = det.depth.copy()
        p_cam = geo.transform_points(geo.invert_T(cam.T_head_cam), p_head[None])[0]
        d.p_head[c, w] = p_head
        d.px[c, w] = cam.project(p_cam)
        d.depth[c, w] = np.linalg.norm(p_cam)
        return d

    true_lengths = MultiViewConfig(rest_bone_lengths=tuple(still["bone_lengths"]))
    fusion = MultiViewFusion(RIG, true_lengths)
    for t in range(5):
        fusion.step(dets[t], still["T_world_head"][t])
    # Left view only: a 60 degree jump is rejected, the fused wrist stays put.
    r = fusion.step(moved(dets[5], 0, turned(60.0)), still["T_world_head"][5])
    assert r.rejected[0, w] and not r.rejected[1, w]
    assert np.linalg.norm(r.joints_head[w] - wrist) < 1e-3
    # A 20 degree change is accepted.
    r = fusion.step(moved(dets[6], 0, turned(20.0)), still["T_world_head"][6])
    assert not r.rejected[:, w].any()
    # Without the filter the same 60 degree jump drags the fused wrist away (the robust
    # kernel and the other view keep it from going all the way).
    nofilter = MultiViewFusion(RIG, MultiViewConfig(max_bone_change_deg=180.0,
                                                    rest_bone_lengths=true_lengths.rest_bone_lengths))
    for t in range(5):
        nofilter.step(dets[t], still["T_world_head"][t])
    r = nofilter.step(moved(dets[5], 0, turned(60.0)), still["T_world_head"][5])
    assert not r.rejected.any() and np.linalg.norm(r.joints_head[w] - wrist) > 0.01


def test_rejected_joint_is_reacquired_and_undetected_joints_are_flagged(arms):
    still = {k: (np.repeat(v[:1], 20, axis=0) if k != "bone_lengths" else v)
             for k, v in arms.items()}
    dets = simulated_detections(still, RIG, 0, **NO_NOISE)
    w = sk.J["r_wrist"]
    cfg = MultiViewConfig(max_reject_frames=3)
    fusion = MultiViewFusion(RIG, cfg)
    fusion.step(dets[0], still["T_world_head"][0])
    # The wrist seen in one view only, 40 cm away (a wrong previous estimate, say).
    shifted = []
    for d in dets[1:]:
        d = dataclasses.replace(d)
        d.visible = d.visible.copy()
        d.visible[1, w] = False
        d.p_head = d.p_head.copy()
        d.p_head[0, w] += [0.0, 0.4, 0.0]
        shifted.append(d)
    runs = [fusion.step(d, still["T_world_head"][t + 1]) for t, d in enumerate(shifted[:6])]
    rejected = [bool(r.rejected[0, w]) for r in runs]
    assert rejected[:3] == [True, True, True]  # rejected max_reject_frames times ...
    assert runs[3].reacquired[w] and not rejected[3]  # ... then accepted again
    assert not runs[0].valid[w] and np.isnan(runs[0].joints_world[w]).all()
    # Joints no view sees are not estimated.
    d = dataclasses.replace(dets[10])
    d.visible = d.visible.copy()
    d.visible[:, sk.J["l_elbow"]] = False
    r = MultiViewFusion(RIG).step(d, still["T_world_head"][10])
    assert not r.valid[sk.J["l_elbow"]] and r.valid[sk.J["l_wrist"]]


def test_bone_lengths_start_from_the_scaled_model_and_converge(arms):
    lengths = sk.DEFAULT_BONE_LENGTHS * 1.1
    lengths[sk.B["l_forearm"]] *= 1.05  # not proportional to the model
    gt = sequence(("arm_raise_side",), seconds=4.0, lengths=lengths)
    dets = simulated_detections(gt, RIG, 0, **NO_NOISE)
    fusion = MultiViewFusion(RIG, MultiViewConfig(length_prior=False))  # the paper's rule
    assert np.allclose(fusion.bone_lengths, sk.DEFAULT_BONE_LENGTHS)
    r = fusion.step(dets[0], gt["T_world_head"][0])
    assert r.lengths_initialised  # the detected spine fixed the scale: 1.1
    unmeasured = [sk.B[b] for b in ("head", "l_foot", "r_foot")]
    assert np.allclose(r.bone_lengths[unmeasured], 1.1 * sk.DEFAULT_BONE_LENGTHS[unmeasured])
    for t in range(1, len(dets)):
        r = fusion.step(dets[t], gt["T_world_head"][t])
    b = sk.B["l_forearm"]
    err0 = abs(sk.DEFAULT_BONE_LENGTHS[b] * 1.1 - lengths[b])
    err = abs(r.bone_lengths[b] - lengths[b])
    log.info("l_forearm length: start error %.1f mm, after %d frames %.1f mm", err0 * 1e3,
             len(dets), err * 1e3)
    assert err < 0.25 * err0


def test_bone_length_prior_fills_the_legs_from_the_measured_bones():
    """A random anny body whose legs no camera sees: with the prior the legs follow the
    measured torso and arms; the paper's scaled model misses them."""
    from egovip.body import BodyModel, Shape

    model = BodyModel.load()
    true = model.rest(Shape(gender=0.2, age=0.7, weight=0.15, height=0.8)).bone_lengths
    gt = sequence(("arm_raise_side",), seconds=3.0, lengths=true)
    dets = simulated_detections(gt, RIG, 0, **NO_NOISE)
    legs = [sk.B[b] for b in ("l_thigh", "r_thigh", "l_lower_leg", "r_lower_leg")]
    leg_joints = [sk.J[j] for j in sk.LEG_JOINTS]
    errs = {}
    for name, cfg in (("prior", MultiViewConfig()), ("paper", MultiViewConfig(length_prior=False))):
        fusion = MultiViewFusion(RIG, cfg)
        for t in range(len(dets)):
            d = dets[t]
            d.visible[:, leg_joints] = False  # the cameras never see the legs
            r = fusion.step(d, gt["T_world_head"][t])
        assert fusion._s.length_count[legs].max() == 0
        errs[name] = np.abs(r.bone_lengths[legs] - true[legs]).mean()
    log.info("unseen leg lengths: prior %.1f mm, scaled model %.1f mm", errs["prior"] * 1e3,
             errs["paper"] * 1e3)
    assert errs["prior"] < 0.5 * errs["paper"] and errs["prior"] < 0.012


@pytest.mark.parametrize("weight", [1.0, 300.0])
def test_bone_length_running_mean_counts_the_prior_length_prior_weight_times(weight):
    """Oracle: with exact detections of a forearm 15 % longer than the default body, after
    n measurements the length is (w l0 + n l_true) / (w + n), l0 the prior's value at the
    first measurement and w ``length_prior_weight``."""
    true = sk.DEFAULT_BONE_LENGTHS.copy()
    b = sk.B["l_forearm"]
    true[b] *= 1.15
    gt = sequence(("arm_raise_side",), seconds=3.0, lengths=true)
    dets = simulated_detections(gt, RIG, 0, **NO_NOISE)
    fusion = MultiViewFusion(RIG, MultiViewConfig(length_prior_weight=weight))
    dets[0].visible[:, sk.J["l_wrist"]] = False  # frame 0 sets the scale, not the forearm
    fusion.step(dets[0], gt["T_world_head"][0])
    assert fusion._s.length_count[b] == 0
    l0 = fusion.bone_lengths[b]
    for t in range(1, len(dets)):
        fusion.step(dets[t], gt["T_world_head"][t])
    n = fusion._s.length_count[b]
    assert n > 30 and abs(l0 - true[b]) > 0.02
    expected = (weight * l0 + n * true[b]) / (weight + n)
    assert abs(fusion.bone_lengths[b] - expected) < 0.002, (fusion.bone_lengths[b], expected)
    with pytest.raises(InputError, match="length_prior_weight"):
        MultiViewConfig(length_prior_weight=0.5)


def test_multiview_rejects_bad_input(arms):
    fusion = MultiViewFusion(RIG)
    det = simulated_detections(arms, RIG, 0, **NO_NOISE)[0]
    one_view = DetectionFrame(det.px[:1], det.depth[:1], det.conf[:1], det.visible[:1],
                              det.p_head[:1])
    with pytest.raises(InputError, match="2 \\(left, right\\)"):
        fusion.step(one_view, np.eye(4))
    with pytest.raises(InputError, match="T_world_head"):
        fusion.step(det, np.eye(3))
    with pytest.raises(InputError, match="prev_joints_world"):
        fusion.step(det, np.eye(4), np.zeros((12, 3)))
    with pytest.raises(InputError, match="no camera"):
        MultiViewFusion(RIG, MultiViewConfig(views=("left", "up")))
    with pytest.raises(InputError, match="norm"):
        MultiViewConfig(norm="l1")


# ----------------------------------------------------------------------------- IMU offsets
def imu_signals(gt, config=None, seed=0, R_W=None):
    """Simulated IMUs (paper eq. 8 read backwards) on the rig's 4 sites."""
    bones = [sk.B[m.bone] for m in RIG.imus]
    R_wb = gt["bone_rot_all"][:, bones]
    R_bs = np.stack([m.R_bone_sensor for m in RIG.imus])
    p = gt["joints_ext"][:, sk.BONE_BASE[bones]]
    return simulate_imu(FPS, R_wb, p, R_bs, RIG.sites, config, rng=seed, R_W=R_W), R_bs


def test_eq8_and_eq9_invert_the_simulator(arms):
    sig, R_bs = imu_signals(arms, ImuSimConfig(noise=False))
    R_I = geo.quat_wxyz_to_matrix(sig.quat_wxyz)
    R_true = arms["bone_rot"][:, [2, 3, 6, 7]]  # forearms, lower legs
    assert np.abs(bone_rotation_from_imu(sig.R_W, R_I, R_bs) - R_true).max() < 1e-9
    d_I = inertial_direction(R_I, R_bs)
    assert np.abs(np.einsum("sij,tsj->tsi", sig.R_W, d_I) - R_true[..., :, 1]).max() < 1e-9


def test_algorithm1_merges_near_samples_and_replaces_the_closest_pair():
    cal = ImuOffsetCalibrator(ImuCalibConfig(prior_weight=0.0), k=3)
    e = np.eye(3)
    for v in e:  # fill: three pushes
        assert not cal.update(v, v)
    assert cal.n_clusters == 3
    # nndist(c_min) = sqrt(2 * 2) = 2; a sample within 2 of cluster 0 merges into it.
    x_I = geo.normalize(np.array([1.0, 0.2, 0.0]))
    assert cal.update(x_I, x_I)
    assert np.allclose(cal.counts, [2, 1, 1])
    assert np.allclose(cal.clusters[0], np.concatenate([(e[0] + x_I) / 2] * 2))
    # Now the closest pair is (0, 1); a far sample replaces its lighter member, cluster 1.
    far = -geo.normalize(np.array([1.0, 1.0, 1.0]))
    gap = np.linalg.norm(cal.clusters[:, None] - cal.clusters[None], axis=-1)
    d_far = np.linalg.norm(cal.clusters - np.concatenate([far, far]), axis=-1).min()
    assert d_far > np.min(gap + 9 * np.eye(3))
    assert not cal.update(far, far)
    assert np.allclose(cal.clusters[1], np.concatenate([far, far]))
    assert np.allclose(cal.counts, [2, 1, 1])


def test_a_known_offset_is_recovered_and_the_search_backends_agree():
    rng = np.random.default_rng(3)
    R_W = geo.rotvec_to_matrix(geo.normalize(rng.normal(size=3)) * np.radians(25.0))
    d_I = geo.normalize(rng.normal(size=(600, 3)))
    d_V = d_I @ R_W.T
    times = {}
    results = {}
    for nn in ("brute", "kdtree"):
        cal = ImuOffsetCalibrator(ImuCalibConfig(k=200, nn=nn, prior_weight=0.0))
        t0 = time.perf_counter()
        for a, b in zip(d_I, d_V):
            cal.update(a, b)
        times[nn] = (time.perf_counter() - t0) / len(d_I) * 1e3
        results[nn] = cal
        assert np.degrees(geo.relative_angle(cal.R_W, R_W)) < 1e-6
        assert cal.n_clusters == 200 and cal.n_merged > 0
    assert np.allclose(results["brute"].clusters, results["kdtree"].clusters)
    log.info("algorithm 1 update, k = 200: brute force %.3f ms, cKDTree %.3f ms a sample",
             times["brute"], times["kdtree"])
    with pytest.raises(InputError):
        results["brute"].update(np.array([np.nan, 0, 1]), np.array([0.0, 0, 1]))


def test_offsets_within_3_degrees_after_10_s_of_varied_motion():
    """10 s of jumping jacks, side arm raises and marching; offsets up to 30 deg; visual
    directions from the true joints + 1.5 cm noise, where the cameras see both ends."""
    gt = sequence(("jumping_jack", "arm_raise_side", "march"), seconds=10.0 / 3, seed=5)
    vis = (gt["visibility"] == 0).any(1)
    joints = gt["joints"] + np.random.default_rng(11).normal(0.0, 0.015, gt["joints"].shape)
    R_true = gt["bone_rot"][:, [sk.LIMB_BONES.index(m.bone) for m in RIG.imus]]
    for imu_noise in (False, True):
        sig, R_bs = imu_signals(gt, ImuSimConfig(noise=imu_noise), seed=7)
        R_I = geo.quat_wxyz_to_matrix(sig.quat_wxyz)
        for name, cfg in (("paper", ImuCalibConfig(prior_weight=0.0)), ("ours", ImuCalibConfig())):
            calib = ImuCalibration(RIG.imus, cfg)
            ms = []
            for t in range(len(R_I)):
                r = calib.step(R_I[t], joints[t], vis[t], bone_lengths=gt["bone_lengths"])
                ms.append(r.elapsed_ms)
            err = np.degrees(geo.relative_angle(r.R_W, sig.R_W))
            # Eq. 8 over the sequence with the final estimate and with the true offsets.
            bone_est = np.degrees(geo.relative_angle(
                bone_rotation_from_imu(r.R_W[None], R_I, R_bs[None]), R_true)).mean(0)
            bone_true = np.degrees(geo.relative_angle(
                bone_rotation_from_imu(sig.R_W[None], R_I, R_bs[None]), R_true)).mean(0)
            log.info("IMU noise %s, %s: R^W error after %.0f s: %s deg (true offsets %s deg; "
                     "samples %s); eq. 8 bone error %s deg (true R^W: %s); %.3f ms a frame",
                     imu_noise, name, len(R_I) / FPS,
                     ", ".join(f"{s} {e:.2f}" for s, e in zip(r.sites, err)),
                     ", ".join(f"{a:.1f}" for a in np.degrees(geo.rotation_angle(sig.R_W))),
                     r.n_samples.tolist(), np.round(bone_est, 2).tolist(),
                     np.round(bone_true, 2).tolist(), np.median(ms))
            assert np.all(r.n_samples > 50)
            assert np.allclose(r.R_H, heading_reset(r.R_W))
            assert np.all(bone_est < 3.0)
            if imu_noise:
                # The AHRS's slow orientation error (~1.8 deg RMS) is part of what R^W
                # absorbs: the estimate orients the bones better than the true offset does.
                assert np.all(bone_est < bone_true + 0.5)
                assert np.all(err < 5.0)
            else:
                assert np.all(err < 3.0)


def test_gravity_and_hinge_pairs_calibrate_legs_the_cameras_never_see():
    """egovip's additions to eq. 10: with no visual sample of the legs at all, the
    accelerometer mean fixes the tilt of R^W and the hinge pair its heading; both off, R^W
    stays at the prior (the paper's algorithm has nothing to go on)."""
    gt = sequence(("march", "knee_raise_left", "walk"), seconds=4.0, seed=2)
    sig, R_bs = imu_signals(gt, ImuSimConfig(noise=True), seed=3)
    R_I = geo.quat_wxyz_to_matrix(sig.quat_wxyz)
    root = np.stack([sk.root_rotation(j) for j in gt["joints"]])
    legs = [i for i, m in enumerate(RIG.imus) if m.bone.endswith("lower_leg")]
    true_err = np.degrees(geo.relative_angle(np.eye(3), sig.R_W[legs]))
    R_true = gt["bone_rot"][:, [sk.LIMB_BONES.index(RIG.imus[i].bone) for i in legs]]
    errs = {}
    for name, cfg in (("paper", ImuCalibConfig(gravity_weight=0.0, hinge_weight=0.0)),
                      ("gravity", ImuCalibConfig(hinge_weight=0.0)), ("both", ImuCalibConfig())):
        calib = ImuCalibration(RIG.imus, cfg)
        for t in range(len(R_I)):  # no joints: nothing is ever seen
            r = calib.step(R_I[t], acc=sig.acc[t], root_rot=root[t])
        up_err = np.degrees(np.arccos(np.clip(np.einsum(
            "si,si->s", r.R_W[legs].transpose(0, 2, 1)[:, :, 2],
            sig.R_W[legs].transpose(0, 2, 1)[:, :, 2]), -1, 1)))
        bone = np.degrees(geo.relative_angle(
            bone_rotation_from_imu(r.R_W[legs][None], R_I[:, legs], R_bs[legs][None]), R_true))
        errs[name] = (np.degrees(geo.relative_angle(r.R_W[legs], sig.R_W[legs])), up_err,
                      bone.mean(0))
        log.info("%s: leg R^W error %s deg (tilt %s; true offsets %s); eq. 8 lower-leg error %s",
                 name, np.round(errs[name][0], 2), np.round(up_err, 2), np.round(true_err, 1),
                 np.round(errs[name][2], 2))
    assert np.allclose(errs["paper"][0], true_err, atol=1e-6)  # never moved from the prior
    assert np.all(errs["gravity"][1] < 1.5)  # the tilt from the accelerometer alone
    assert np.all(errs["both"][1] < 1.5)
    assert np.all(errs["both"][2] < 0.5 * errs["paper"][2])
    assert np.all(errs["both"][2] < 6.0)


def test_visual_samples_are_gated(arms):
    calib = ImuCalibration(RIG.imus)
    R_I = np.tile(np.eye(3), (4, 1, 1))
    J = arms["joints"][0].copy()
    valid = np.ones(sk.K, bool)
    assert calib.step(R_I, J, valid, bone_lengths=arms["bone_lengths"]).used.all()
    valid[sk.J["l_wrist"]] = False  # filled in by forward kinematics: not a visual sample
    J[sk.J["r_wrist"]] = J[sk.J["r_elbow"]] + 0.5 * (J[sk.J["r_wrist"]] - J[sk.J["r_elbow"]])
    r = calib.step(R_I, J, valid, bone_lengths=arms["bone_lengths"])
    assert r.used.tolist() == [False, False, True, True]
    assert np.isnan(r.d_V[:2]).all()
    # Without visual input eq. 8 still gives every lower bone's rotation.
    r = calib.step(R_I)
    assert not r.used.any() and np.isfinite(r.R_world_bone).all()
    with pytest.raises(InputError, match="quaternions"):
        calib.step(np.zeros((3, 4)))


# ----------------------------------------------------------------------------- body fit
def test_fk_of_known_rotations_reproduces_the_unseen_joints(arms):
    fit = BodyFit(arms["bone_lengths"])
    torso_only = np.zeros(sk.K, bool)
    torso_only[[sk.J[n] for n in sk.TORSO_JOINTS]] = True
    for t in (0, 50, 100):
        J = np.where(torso_only[:, None], arms["joints"][t], np.nan)
        s = fit.step(J, torso_only, arms["bone_rot"][t])
        assert s.valid.all() and not s.corrected.any()
        assert np.abs(s.joints_world - arms["joints"][t]).max() < 1e-9
        assert np.abs(s.bone_rot - arms["bone_rot"][t]).max() < 1e-12
        R = s.bone_rot_all
        assert np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() < 1e-9
        assert np.allclose(np.linalg.det(R), 1.0)
    # An unseen wrist = seen elbow + l_forearm d(R_forearm); the seen joints stay as measured.
    valid = torso_only.copy()
    valid[sk.J["l_elbow"]] = True
    J = np.where(valid[:, None], arms["joints"][80] + [0.0, 0.0, 0.01], np.nan)
    s = fit.step(J, valid, arms["bone_rot"][80])
    lf = sk.LIMB_BONES.index("l_forearm")
    expect = J[sk.J["l_elbow"]] + arms["bone_lengths"][sk.B["l_forearm"]] * s.bone_rot[lf][:, 1]
    assert np.allclose(s.joints_world[sk.J["l_wrist"]], expect)
    assert np.allclose(s.joints_world[valid], J[valid])


def test_orientation_correction_is_eq14():
    rng = np.random.default_rng(2)
    R = geo.rotvec_to_matrix(rng.normal(size=(20, 3)))
    d_V = geo.normalize(R[:, :, 1] + 0.4 * rng.normal(size=(20, 3)))
    for alpha in (0.0, 0.8, 1.0):
        Rc = correct_orientation(R, d_V, alpha)
        target = geo.normalize(alpha * d_V + (1 - alpha) * R[:, :, 1])
        assert np.abs(Rc[:, :, 1] - target).max() < 1e-9
        # The smallest turn: the correction's axis is orthogonal to both directions.
        axis = geo.matrix_to_rotvec(Rc @ np.swapaxes(R, -1, -2))
        assert np.abs(np.sum(axis * R[:, :, 1], -1)).max() < 1e-9
    # In BodyFit: a seen bone turns 80% of the way toward its visual direction.
    gt = sequence(("arm_raise_side",), seconds=2.0)
    t = 30
    R_true = gt["bone_rot"][t]
    off = geo.axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(20.0)) @ R_true
    s = BodyFit(gt["bone_lengths"]).step(gt["joints"][t], np.ones(sk.K, bool), off)
    assert s.corrected.all()
    before = np.degrees(geo.angle_between(off[:, :, 1], R_true[:, :, 1]))
    after = np.degrees(geo.angle_between(s.bone_rot[:, :, 1], R_true[:, :, 1]))
    assert np.all(after < 0.3 * before + 1e-6)
    no = BodyFit(gt["bone_lengths"], BodyFitConfig(alpha=0.0)).step(
        gt["joints"][t], np.ones(sk.K, bool), off)
    assert np.allclose(no.bone_rot, off)


def test_body_fit_without_rotations_and_bad_input(arms):
    fit = BodyFit()
    s = fit.step(arms["joints"][0], np.ones(sk.K, bool), None)
    # Seen bones take their visual direction.
    dirs = geo.normalize(arms["joints"][0][sk.LIMB_BONE_TIP] - arms["joints"][0][sk.LIMB_BONE_BASE])
    assert np.abs(s.bone_rot[:, :, 1] - dirs).max() < 1e-9 and s.bone_valid.all()
    # Next frame, nothing but the torso seen: limbs keep the previous rotations.
    torso = np.zeros(sk.K, bool)
    torso[[sk.J[n] for n in sk.TORSO_JOINTS]] = True
    s2 = fit.step(arms["joints"][1], torso, None)
    assert np.allclose(s2.bone_rot, s.bone_rot) and s2.valid.all()
    assert fit.fit_shape() is None  # no body model given
    with pytest.raises(InputError, match="joints_world"):
        fit.step(np.zeros((12, 3)), torso, None)
    with pytest.raises(InputError, match="bone_rot"):
        fit.step(arms["joints"][1], torso, np.zeros((4, 3, 3)))
    with pytest.raises(InputError, match="alpha"):
        BodyFitConfig(alpha=1.5)


def test_body_fit_shape_by_eq4_reproduces_the_bone_lengths():
    from egovip.body import BodyModel, Shape
    from egovip.body.shape_fit import MEASURABLE_BONES

    model = BodyModel.load()
    rest = model.rest(Shape(gender=0.3, age=0.8, weight=0.4, height=0.7))
    gt = sequence(("arm_raise_side",), seconds=2.0, lengths=rest.bone_lengths)
    fit = BodyFit(None, BodyFitConfig(shape_every=25, shape_min_frames=20), body_model=model)
    for t in range(25):
        s = fit.step(gt["joints"][t], np.ones(sk.K, bool), gt["bone_rot"][t])
    assert s.shape_fit is not None and s.shape is not None
    fitted = model.rest(s.shape_fit.shape).bone_lengths
    b = [sk.B[n] for n in MEASURABLE_BONES]
    err = np.abs(fitted[b] - rest.bone_lengths[b])
    log.info("shape fit (eq. 4) from 25 frames: bone lengths within %.2f mm", err.max() * 1e3)
    assert err.max() < 2e-3
    fit.reset()
    assert fit.shape_fit is None and fit.fit_shape() is None  # the buffer is empty again


# ----------------------------------------------------------------------------- together
def test_fusion_imu_calibration_and_body_fit_in_a_loop():
    gt = sequence(("arm_raise_side", "march"), seconds=3.0, seed=1)
    dets = simulated_detections(gt, RIG, 4)
    sig, _ = imu_signals(gt, ImuSimConfig(), seed=2)
    R_I = geo.quat_wxyz_to_matrix(sig.quat_wxyz)
    fusion, calib, fit = MultiViewFusion(RIG), ImuCalibration(RIG.imus), BodyFit()
    lower = [sk.LIMB_BONES.index(m.bone) for m in RIG.imus]
    errs, ms = [], []
    state = None
    for t, det in enumerate(dets):
        t0 = time.perf_counter()
        mv = fusion.step(det, gt["T_world_head"][t], None if state is None else state.joints_world)
        imu = calib.step(R_I[t], mv.joints_world, mv.valid, bone_lengths=mv.bone_lengths)
        R = np.full((8, 3, 3), np.nan)
        R[lower] = imu.R_world_bone
        state = fit.step(mv.joints_world, mv.valid, R, np.isfinite(R).all((1, 2)),
                         mv.bone_lengths)
        ms.append((time.perf_counter() - t0) * 1e3)
        errs.append(np.linalg.norm(state.joints_world - gt["joints"][t], axis=-1))
    errs = np.array(errs)
    assert np.isfinite(errs).all()
    unseen = (gt["visibility"] == 2).all(1)
    log.info("loop: joints %.1f mm (seen) / %.1f mm (unseen) mean; %.2f ms a frame (median)",
             errs[~unseen].mean() * 1e3, errs[unseen].mean() * 1e3 if unseen.any() else np.nan,
             np.median(ms))
    assert errs[~unseen].mean() < 0.03
    assert errs[-30:].mean() < 0.05
    assert PARENT[sk.J["l_wrist"]] == sk.J["l_elbow"]


def test_saved_calibration_continues_exactly(tmp_path):
    """A calibration saved after k frames and loaded into a fresh one gives, frame by frame,
    the same offsets as the uninterrupted run; a file of another rig is refused."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration
    from egovip.rig.headset import default_rig

    rig = default_rig(imus=4)
    rng = np.random.default_rng(3)
    T = 60
    R_I = geo.rotvec_to_matrix(rng.normal(size=(T, 4, 3)) * 0.8)
    J = rng.normal(size=(T, 13, 3))
    acc = rng.normal(size=(T, 4, 3)) + [0, 0, 9.81]
    for nn in ("brute", "kdtree"):
        cfg = ImuCalibConfig(nn=nn, k=8)
        full = ImuCalibration(rig.imus, cfg)
        ref = [full.step(R_I[t], J[t], acc=acc[t], root_rot=np.eye(3)).R_W for t in range(T)]
        part = ImuCalibration(rig.imus, cfg)
        for t in range(30):
            part.step(R_I[t], J[t], acc=acc[t], root_rot=np.eye(3))
        path = part.save(tmp_path / f"calib_{nn}.npz")
        cont = ImuCalibration(rig.imus, cfg)
        cont.load(path)
        np.testing.assert_array_equal(cont.R_W, ref[29])
        for t in range(30, T):
            np.testing.assert_allclose(cont.step(R_I[t], J[t], acc=acc[t],
                                                 root_rot=np.eye(3)).R_W, ref[t], atol=1e-12)
        assert any(c.n_samples > 0 for c in cont.calibrators)
    with pytest.raises(InputError, match="IMU sites"):
        ImuCalibration(default_rig(imus=8).imus, ImuCalibConfig(k=8)).load(path)
    with pytest.raises(InputError, match="k = 8"):
        ImuCalibration(rig.imus, ImuCalibConfig(k=200)).load(path)
    bad = dict(np.load(path))
    bad["0/R_W"] = np.full((3, 3), np.nan)
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(InputError, match="non-finite"):
        ImuCalibration(rig.imus, ImuCalibConfig(k=8)).load(tmp_path / "nan.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="junk"):
        ImuCalibration(rig.imus).load(tmp_path / "junk.npz")


def _tilted_still_leg(T: int, tilt_deg: float, acc_world=(0.0, 0.0, 0.0)):
    """One lower-leg sensor hanging still (or accelerating by ``acc_world``) whose IMU offset
    is ``tilt_deg`` about x: (R_I, acc) for T frames and the true R^W."""
    R_W = geo.rotvec_to_matrix(np.array([np.radians(tilt_deg), 0.0, 0.0]))
    R_world_sensor = np.eye(3)
    R_I = np.tile(R_W.T @ R_world_sensor, (T, 1, 1))
    f_world = np.asarray(acc_world, float) + [0.0, 0.0, 9.81]
    acc = np.tile(R_world_sensor.T @ f_world, (T, 1))
    return R_I, acc, R_W


def test_a_still_lower_leg_has_its_tilt_from_the_first_frames():
    """ImuCalibConfig.still_weight: a lower-leg sensor standing still with a 20-degree tilt
    offset; its R^W tilt is right (the gravity pair active) from the third frame with the
    stillness weight (two still samples count 32, over ``still_gravity_min_samples``), and
    only after ``still_gravity_min_samples`` without; a wrist with the same signals gets
    neither the weight nor the longer wait (``gravity_min_samples``); without a frame rate
    no sample is still."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration
    from egovip.rig.headset import default_rig

    T = 40
    rig = default_rig(imus=4)
    leg = [m.bone for m in rig.imus].index("l_lower_leg")
    wrist = [m.bone for m in rig.imus].index("l_forearm")
    R_I1, acc1, R_W = _tilted_still_leg(T, 20.0)
    R_I = np.tile(np.eye(3), (T, 4, 1, 1))
    acc = np.tile([0.0, 0.0, 9.81], (T, 4, 1))
    R_I[:, leg], acc[:, leg] = R_I1, acc1
    R_I[:, wrist], acc[:, wrist] = R_I1, acc1  # the same still, tilted sensor on a wrist

    def tilt_err(R):  # degrees between the estimated and the true up in the sensor frame
        return np.degrees(np.arccos(np.clip(R[2] @ R_W[2], -1, 1)))

    def run(cfg, fps):
        calib = ImuCalibration(rig.imus, cfg, fps=fps)
        return np.array([[tilt_err(R) for R in calib.step(R_I[t], acc=acc[t]).R_W[[leg, wrist]]]
                         for t in range(T)])

    on = run(ImuCalibConfig(), 30.0)
    # the plain mean alone (a still shin also closes cycles, which would give gravity sooner)
    off = run(ImuCalibConfig(still_weight=0.0, zupt_min_samples=0, cycle_match_deg=0.0), 30.0)
    no_fps = run(ImuCalibConfig(), None)
    n_leg = ImuCalibConfig().still_gravity_min_samples
    n_wrist = ImuCalibConfig().gravity_min_samples
    assert n_leg > n_wrist
    assert np.all(on[:2, 0] > 15) and np.all(on[2:, 0] < 1.0)  # frame 0 has no turn rate yet
    assert np.all(off[: n_leg - 1, 0] > 15) and np.all(off[n_leg - 1:, 0] < 1.0)  # prior: 0.5
    assert np.all(off[: n_wrist - 1, 1] > 15) and np.all(off[n_wrist - 1:, 1] < 1.0)
    np.testing.assert_allclose(on[:, 1], off[:, 1])  # a wrist: as without the weight
    np.testing.assert_allclose(no_fps[:, 1], off[:, 1])
    np.testing.assert_allclose(no_fps[:, 0], off[:, 0], atol=1e-6)  # no still weight
    # the same leg turning about the vertical at 2 rad/s (|f| = g throughout): not still
    Rz = geo.rotvec_to_matrix(np.outer(np.arange(T) * 2.0 / 30.0, [0.0, 0.0, 1.0]))
    R_I[:, leg] = np.einsum("ji,tjk->tik", R_W, Rz)
    acc[:, leg] = np.einsum("tji,j->ti", Rz, [0.0, 0.0, 9.81])
    turning = run(ImuCalibConfig(cycle_match_deg=0.0), 30.0)
    turning_off = run(ImuCalibConfig(still_weight=0.0, zupt_min_samples=0, cycle_match_deg=0.0),
                      30.0)
    np.testing.assert_allclose(turning, turning_off)
    assert np.all(turning[: n_leg - 1, 0] > 15)


def test_still_samples_fade_out_for_the_plain_mean():
    """Samples that pass the stillness test but carry a horizontal acceleration (2 m/s^2: |f|
    changes by 0.2, its direction by 11.5 degrees) bias the gravity direction at first; once
    the plain mean has ``still_fade_samples`` samples it alone counts."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuOffsetCalibrator

    cfg = ImuCalibConfig(still_fade_samples=40)
    c = ImuOffsetCalibrator(cfg)
    g = np.array([0.0, 0.0, 9.81])
    biased = g + [2.0, 0.0, 0.0]
    for _ in range(5):
        c.add_gravity(biased, still=True)
    angle = lambda v: np.degrees(np.arccos(np.clip(v @ g / np.linalg.norm(v) / 9.81, -1, 1)))  # noqa: E731
    assert angle(c.gravity_direction) == pytest.approx(angle(biased), abs=1e-9)
    plain = []
    for k in range(40):  # symmetric motion: its mean is gravity
        c.add_gravity(g + [0.5 * (-1) ** k, 0.0, 0.0])
        plain.append(angle(c.gravity_direction))
    assert plain[10] < plain[0] and plain[-1] < plain[10]
    mean_plain = (5 * biased + 40 * g) / 45  # what the plain mean of all samples is
    assert plain[-1] == pytest.approx(angle(mean_plain), abs=1e-9)


def test_zero_velocity_intervals_give_gravity_exactly_mid_swing():
    """ImuCalibConfig.zupt_min_samples: a foot's sensor (offset R^W tilted 20 degrees) stands,
    swings forward to 3 m/s and back to rest, stands again, then is caught half-way through
    the next swing. The world acceleration between the two stances integrates to zero, so
    the interval's mean specific force is gravity to rounding, while the running mean of
    every sample carries the half swing's 3 m/s (about 8 degrees); with zupt off, or before
    the interval holds ``zupt_min_samples`` samples, the running mean is what is used."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuOffsetCalibrator

    fps = 30.0
    R_W = geo.rotvec_to_matrix(np.array([np.radians(20.0), 0.0, 0.0]))
    up = R_W.T @ [0.0, 0.0, 1.0]  # the true gravity pair direction in the sensor's frame
    swing = 3.0 * np.sin(np.pi * np.arange(1, 31) / 30) ** 2  # forward speed, m/s
    v = np.concatenate([np.zeros(10), swing, np.zeros(10), swing[:15]])
    still = np.concatenate([np.ones(10, bool), np.zeros(30, bool), np.ones(10, bool),
                            np.zeros(15, bool)])
    a = np.diff(np.concatenate([[0.0], v])) * fps  # telescopes: sum a / fps = v(end) - v(0)
    f_global = np.array([R_W.T @ [ak, 0.0, 9.81] for ak in a])

    def angle(d):  # NaN before the gravity pair starts (gravity_min_samples)
        return np.nan if d is None else np.degrees(np.arccos(np.clip(d @ up, -1.0, 1.0)))

    def run(cfg):
        c = ImuOffsetCalibrator(cfg)
        errs = []
        for f, s_ in zip(f_global, still):
            c.add_gravity(f, still=bool(s_))
            errs.append(angle(c.gravity_direction))
        return np.array(errs), c

    on, c = run(ImuCalibConfig(still_weight=0.0))
    off, c_off = run(ImuCalibConfig(still_weight=0.0, zupt_min_samples=0))
    assert on[-1] < 1e-4 and off[-1] > 5.0  # mid-swing: exact against the half swing's bias
    np.testing.assert_allclose(on[:40], off[:40])  # no closed interval of 10 samples yet
    assert np.all(on[40:] < 1e-4)  # from the first still sample after the swing on
    # the R^W solve takes it (against the prior's pull toward the nominal mount)
    tilt = [np.degrees(np.arccos(np.clip(x.R_W[2] @ R_W[2], -1, 1))) for x in (c, c_off)]
    assert tilt[0] < 1.0 and tilt[1] > 5.0
    # saved mid-swing and loaded for a next capture that starts at rest: the swing's open
    # interval is not continued (the motion between the captures is unseen), so the next
    # capture's intervals add to the closed one exactly
    d = ImuOffsetCalibrator(ImuCalibConfig(still_weight=0.0))
    d.load_state_dict(c.state_dict())
    for f, s_ in zip(f_global[:50], still[:50]):
        d.add_gravity(f, still=bool(s_))
    assert angle(d.gravity_direction) < 1e-4 and d._z_closed_n == 49 + 49
    long_enough, _ = run(ImuCalibConfig(still_weight=0.0, zupt_min_samples=50))
    np.testing.assert_allclose(long_enough, off)  # the longest interval: 49 samples
    with pytest.raises(InputError, match="zupt_min_samples"):
        ImuCalibConfig(zupt_min_samples=-1)


def test_a_single_slow_frame_in_mid_swing_is_not_a_zero_velocity_instant():
    """ImuCalibration's zero-velocity test (``zupt_frames``): a shin swings forward at up to
    3 m/s, turning 6 rad/s, except for one frame at the peak of its speed where it turns
    slowly with no acceleration (|f| = g): the still start's test passes there. Taken as a
    zero-velocity instant (``zupt_frames=1``) it ends an interval whose velocity change is
    3 m/s, and the gravity pair is degrees off in the next swing; with the shipped 3 frames
    in a row only the stances end intervals, and the pair is exact."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration
    from egovip.rig.headset import default_rig

    fps = 30.0
    rig = default_rig(imus=4)
    leg = [m.bone for m in rig.imus].index("l_lower_leg")
    R_W = geo.rotvec_to_matrix(np.array([0.0, np.radians(15.0), 0.0]))
    swing = 3.0 * np.sin(np.pi * np.arange(1, 31) / 30) ** 2
    v = np.concatenate([np.zeros(10), swing, np.zeros(10), swing])
    a = np.diff(np.concatenate([[0.0], v])) * fps
    turn = np.concatenate([np.zeros(10), np.full(30, 0.2), np.zeros(10), np.full(30, 0.2)])
    turn[[24, 64]] = 0.01  # the slow frame at each swing's peak speed (a = 0 there)
    theta = np.cumsum(turn)
    T = len(v)
    R_I = np.tile(np.eye(3), (T, 4, 1, 1))
    acc = np.tile([0.0, 0.0, 9.81], (T, 4, 1))
    for t in range(T):
        R_ws = geo.rotvec_to_matrix(np.array([theta[t], 0.0, 0.0]))
        R_I[t, leg] = R_W.T @ R_ws
        acc[t, leg] = R_ws.T @ [a[t], 0.0, 9.81]
    up = R_W.T @ [0.0, 0.0, 1.0]

    def error_at(t_end, **kw):
        kw.setdefault("cycle_match_deg", 0.0)  # the zero-velocity instants alone
        calib = ImuCalibration(rig.imus, ImuCalibConfig(**kw), fps=fps)
        for t in range(t_end + 1):
            calib.step(R_I[t], acc=acc[t])
        g = calib.calibrators[leg].gravity_direction
        return np.degrees(np.arccos(np.clip(g @ up, -1.0, 1.0)))

    assert error_at(70) < 1e-3  # the last instant: the second stance (frames 40-49)
    assert error_at(70, zupt_frames=1) > 3.0  # ... or the slow frame at 64
    assert error_at(70, zupt_min_samples=0) > 3.0  # the running mean, 2/3 through a swing


def test_still_settings_and_state_round_trip(tmp_path):
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration, ImuOffsetCalibrator
    from egovip.rig.headset import default_rig

    for kw in ({"still_weight": -1.0}, {"still_rate_rad_s": float("nan")},
               {"still_frames": 0}, {"still_fade_samples": 0}, {"still_acc_m_s2": True}):
        with pytest.raises(InputError, match=r"ImuCalibConfig\.still") as e:
            ImuCalibConfig(**kw)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="fps"):
        ImuCalibration(default_rig(imus=4).imus, fps=0.0)
    c = ImuOffsetCalibrator(ImuCalibConfig(k=8))
    for k in range(26):
        c.add_gravity(np.array([0.3 * (k % 3), 0.0, 9.8]), still=k % 12 == 0)
    assert c._z_closed_n == 24 and c._z_open_n == 1  # two closed intervals, one open
    state = c.state_dict()
    d = ImuOffsetCalibrator(ImuCalibConfig(k=8))
    d.load_state_dict(state)
    np.testing.assert_array_equal(d.gravity_direction, c.gravity_direction)
    np.testing.assert_array_equal(d._z_closed, c._z_closed)
    assert d._z_open_n == -1  # the open interval is not continued across a gap
    old = {k: v for k, v in state.items()  # an older file
           if k not in ("gs_sum", "gs_n", "z_closed", "z_closed_n", "c_sum", "c_n")}
    e = ImuOffsetCalibrator(ImuCalibConfig(k=8))
    e.load_state_dict(old)
    assert e._gs_n == 0 and np.all(e._gs_sum == 0)
    assert e._z_open_n == -1 and e._z_closed_n == 0 and np.all(e._z_closed == 0)
    assert e._c_n == 0 and np.all(e._c_sum == 0)


def _running_shin(T: int, fps: float, R_W: np.ndarray, period: int = 21):
    """A shin that never stands still: it swings +-0.6 rad about x with a period of
    ``period`` frames while its forward speed swings about 3 m/s, ``3 + 3 cos`` (never zero),
    in step. Velocities telescope (``a = dv fps``), so any whole number of periods integrates
    the world acceleration to zero exactly. Returns (R_I, acc) of the sensor, offset R^W."""
    k = np.arange(T + 1)
    w = 2 * np.pi / period
    v = 3.0 + 3.0 * np.cos(w * k)
    a = np.diff(v) * fps  # frames 1..T
    theta = 0.6 * np.sin(w * k[1:])
    R_ws = geo.rotvec_to_matrix(np.outer(theta, [1.0, 0.0, 0.0]))
    f_world = np.stack([np.zeros(T), a, np.full(T, 9.81)], axis=1)
    acc = np.einsum("tji,tj->ti", R_ws, f_world)
    R_I = np.einsum("ji,tjk->tik", R_W, R_ws)
    return R_I, acc


def test_gait_cycle_closures_give_gravity_where_a_run_never_stands_still():
    """ImuCalibConfig.cycle_match_deg: a running shin (offset R^W tilted 15 degrees) has no
    zero-velocity instant. The running mean of its specific force carries the velocity
    change since the first frame (degrees off at any time that is not a whole number of
    strides); once the shin is back at the orientation (and lagged orientation) of a frame
    one stride earlier, the interval between them integrates to gravity exactly. Only the
    ``still_bones`` sensors get closures: the same signals on a wrist keep the running mean."""
    from egovip.fusion.imu_calib import CycleClosure, ImuCalibConfig, ImuCalibration
    from egovip.rig.headset import default_rig

    fps, T = 30.0, 60
    rig = default_rig(imus=4)
    bones = [m.bone for m in rig.imus]
    leg, wrist = bones.index("l_lower_leg"), bones.index("l_forearm")
    R_W = geo.rotvec_to_matrix(np.array([np.radians(15.0), 0.0, 0.0]))
    up = R_W.T @ [0.0, 0.0, 1.0]
    R1, a1 = _running_shin(T, fps, R_W)
    R_I = np.tile(np.eye(3), (T, 4, 1, 1))
    acc = np.tile([0.0, 0.0, 9.81], (T, 4, 1))
    R_I[:, leg], acc[:, leg] = R1, a1
    R_I[:, wrist], acc[:, wrist] = R1, a1

    def errors(**kw):
        calib = ImuCalibration(rig.imus, ImuCalibConfig(**kw), fps=fps)
        out = []
        for t in range(T):
            calib.step(R_I[t], acc=acc[t])
            g = [c.gravity_direction for c in calib.calibrators]
            out.append([np.nan if g[i] is None else
                        np.degrees(np.arccos(np.clip(g[i] @ up, -1.0, 1.0))) for i in (leg, wrist)])
        return np.array(out), calib

    on, calib = errors(cycle_min_samples=1)
    off, _ = errors(cycle_match_deg=0.0)
    assert calib.calibrators[leg]._z_closed_n == 0  # no zero-velocity interval: a run
    assert calib.calibrators[wrist]._c_n == 0 and calib.calibrators[leg]._c_n > 0
    first = 21  # the first frame one period after a frame that has a lagged orientation
    assert np.all(on[first + 3:, 0] < 1e-4)  # exact to rounding, once a lagged match exists
    assert np.nanmax(off[first + 3:, 0]) > 3.0  # the running mean is degrees off
    np.testing.assert_allclose(on[:, 1], off[:, 1])  # the wrist: unchanged
    # the closure finder alone, over 300 frames (its buffers wrap at 128): whole periods
    # apart, nothing shorter than min_s, and the sums those of the intervals
    T2 = 300
    R2, a2 = _running_shin(T2, fps, R_W)
    f_g = np.einsum("tij,tj->ti", R2, a2)
    C = np.cumsum(f_g, axis=0)
    cc = CycleClosure(fps, 10.0, 0.1, 0.4, 2.0)
    found = []
    for t in range(T2):
        sums, n = cc.step(R2[t][None], f_g[t][None])
        found.append(int(n[0]))
        if n[0]:
            np.testing.assert_allclose(sums[0], C[t] - C[t - n[0]], atol=1e-9)
    assert all(n == 0 for n in found[:first + 3]) and found[first + 3] == 21
    assert all(n in (21, 42) for n in found[first + 3:])
    with pytest.raises(InputError, match=r"ImuCalibConfig\.cycle_min_s"):
        ImuCalibConfig(cycle_min_s=3.0)
    for kw in ({"cycle_match_deg": -1.0}, {"cycle_min_samples": -1}, {"stride_weight": np.nan},
               {"stride_min_m": True}, {"cycle_bones": ("l_shin",)},
               {"cycle_bones": "l_lower_leg"}):
        with pytest.raises(InputError, match=r"ImuCalibConfig\.(cycle|stride)") as e:
            ImuCalibConfig(**kw)
        assert "\n" not in str(e.value)


def test_a_stride_gives_the_heading_that_gravity_leaves_open():
    """ImuCalibConfig.stride_weight: a foot's sensor whose offset R^W is a 20-degree yaw
    (gravity says nothing of it) walks four strides along a world direction 30 degrees off
    the x axis, standing between them; the neck moves steadily along the same line. The
    displacement between two zero-velocity instants is the double integral of the specific
    force less its own mean, exact whatever the tilt; its horizontal direction against the
    neck's is the heading. Without the pair R^W keeps its prior's heading (20 degrees
    off); with it, after four strides, under 3."""
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuOffsetCalibrator

    fps = 30.0
    dt = 1.0 / fps
    R_W = geo.rotvec_to_matrix(np.array([0.0, 0.0, np.radians(20.0)]))
    R_tilt = geo.rotvec_to_matrix(np.array([0.0, np.radians(10.0), 0.0]))
    R_W = R_W @ R_tilt  # a tilt as well: the stride's integral must not depend on it
    u = np.array([np.cos(np.radians(30.0)), np.sin(np.radians(30.0)), 0.0])
    swing = 3.0 * np.sin(np.pi * np.arange(1, 16) / 15) ** 2
    speed = np.concatenate([np.zeros(10)] + [np.concatenate([swing, np.zeros(10)])] * 4)
    still = speed == 0
    T = len(speed)
    a = np.diff(np.concatenate([[0.0], speed])) * fps
    f_global = np.array([R_W.T @ (ak * u + [0.0, 0.0, 9.81]) for ak in a])
    foot = np.cumsum(speed[:, None] * u * dt, axis=0)
    neck = np.arange(T)[:, None] * (foot[-1] / T) + [0.0, 0.0, 1.5]

    def heading_err(c):
        x = c.R_W @ R_W.T @ [1.0, 0.0, 0.0]
        return abs(np.degrees(np.arctan2(x[1], x[0])))

    def run(cfg):
        c = ImuOffsetCalibrator(cfg)
        checked = 0
        for t in range(T):
            if still[t] and c._z_open_n >= 2 and not still[t - 1]:  # an interval about to close
                c._z_open += f_global[t]  # what add_gravity does first, then undone
                c._z_open_n += 1
                c._z_open1 += c._z_open_n * f_global[t]
                d = c.stride_displacement(dt)
                np.testing.assert_allclose(R_W @ d, foot[t] - foot[t - c._z_open_n], atol=1e-9)
                c._z_open1 -= c._z_open_n * f_global[t]
                c._z_open -= f_global[t]
                c._z_open_n -= 1
                checked += 1
            c.add_gravity(f_global[t], still=bool(still[t]), ref_world=neck[t], dt=dt)
        return c, checked

    on, checked = run(ImuCalibConfig(still_weight=0.0))
    off, _ = run(ImuCalibConfig(still_weight=0.0, stride_weight=0.0))
    assert checked == 4 and on.n_strides == 4 and off.n_strides == 0
    assert heading_err(off) > 15.0 and heading_err(on) < 3.0
    # a step on the spot (the neck does not move) gives no pair
    c = ImuOffsetCalibrator(ImuCalibConfig(still_weight=0.0))
    for t in range(T):
        c.add_gravity(f_global[t], still=bool(still[t]), ref_world=neck[0], dt=dt)
    assert c.n_strides == 0


def test_stillness_test_counts_frames_in_a_row_per_sensor():
    """Two sensors at rest, the second starts turning at 2 rad/s at frame 4; a frame without
    accelerations or with a NaN one breaks every run; a bad frame rate is refused."""
    from egovip.fusion.imu_calib import StillnessTest

    st = StillnessTest(30.0, rate_max=1.0, acc_tol=1.0, frames=3)
    acc = np.array([[0.0, 0.0, 9.81], [0.0, 0.3, 9.7]])
    got = []
    for t in range(8):
        R = np.stack([np.eye(3), geo.rotvec_to_matrix(np.array([0.0, 0.0, 2.0 * max(t - 3, 0) / 30]))])
        got.append(st.step(R, acc).tolist())
    assert got[:3] == [[False, False]] * 3  # frame 0 has no turn rate; then 2 still frames
    assert got[3] == [True, True] and got[4:] == [[True, False]] * 4
    R = np.stack([np.eye(3)] * 2)
    assert not st.step(R, None).any() and not st.step(R, acc).any()  # the run starts again
    assert not st.step(R, np.full((2, 3), np.nan)).any()
    for bad in (0.0, float("nan"), "30"):
        with pytest.raises(InputError, match="fps"):
            StillnessTest(bad, 1.0, 1.0, 3)


def test_acceleration_pairs_give_a_seen_wrist_its_heading():
    """ImuCalibConfig.acc_pair_weight: a forearm sensor whose offset R^W is a 20-degree yaw
    and a 10-degree tilt, its wrist (the forearm's tip) seen moving on a 20 cm horizontal
    circle at 1 Hz while the elbow is never seen (so no direction pair). The wrist's
    second difference over 2h frames is the world image of the triangularly weighted sum of
    the specific force; the circle's centripetal acceleration turns in the horizontal plane,
    so the pairs fix the heading that gravity leaves open: R^W within 1 degree after 3 s,
    20 degrees off without. A frame without accelerations starts the history afresh."""
    from egovip import skeleton as sk
    from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration
    from egovip.rig.headset import default_rig

    fps, T = 30.0, 90
    rig = default_rig(imus=4)
    wrist_s = [m.bone for m in rig.imus].index("l_forearm")
    R_W = (geo.rotvec_to_matrix(np.array([0.0, 0.0, np.radians(20.0)]))
           @ geo.rotvec_to_matrix(np.array([np.radians(10.0), 0.0, 0.0])))
    t = np.arange(T) / fps
    w = 2 * np.pi
    p = np.stack([0.2 * np.cos(w * t), 0.3 + 0.2 * np.sin(w * t), np.full(T, 1.0)], 1)
    a = -w * w * (p - [0.0, 0.3, 1.0])
    R_ws = geo.rotvec_to_matrix(np.outer(0.5 * np.sin(w * t / 3), [0.0, 1.0, 0.0]))
    f = np.einsum("tji,tj->ti", R_ws, a + [0.0, 0.0, 9.81])
    R_I = np.tile(np.eye(3), (T, 4, 1, 1))
    acc = np.tile([0.0, 0.0, 9.81], (T, 4, 1))
    R_I[:, wrist_s] = np.einsum("ji,tjk->tik", R_W, R_ws)
    acc[:, wrist_s] = f
    J = np.full((T, 13, 3), np.nan)
    J[:, sk.JOINTS.index("l_wrist")] = p
    valid = np.zeros(13, bool)
    valid[sk.JOINTS.index("l_wrist")] = True

    def final_error(**kw):
        calib = ImuCalibration(rig.imus, ImuCalibConfig(**kw), fps=fps)
        for k in range(T):
            res = calib.step(R_I[k], J[k], valid, acc=None if k == 40 else acc[k])
        assert res.n_samples[wrist_s] == 0  # no direction pair: the elbow is never seen
        return float(np.degrees(geo.relative_angle(res.R_W[wrist_s], R_W)))

    assert final_error() < 1.0
    assert final_error(acc_pair_weight=0.0) > 15.0
    with pytest.raises(InputError, match=r"ImuCalibConfig\.acc_pair_frames"):
        ImuCalibConfig(acc_pair_frames=0)
    with pytest.raises(InputError, match=r"ImuCalibConfig\.acc_pair_bones"):
        ImuCalibConfig(acc_pair_bones=("l_hand",))
