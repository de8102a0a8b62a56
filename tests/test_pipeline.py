"""The Reconstructor (paper 4.2-4.6 end to end), the result file and the evaluation."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.evaluate import (
    evaluate,
    format_report,
    frame_errors,
    joint_classes,
    rotation_angle_deg,
    summarize,
)
from egovip.fusion import JointWeights, MultiViewConfig
from egovip.geometry import rotvec_to_matrix
from egovip.pipeline import (
    Reconstructor,
    ReconstructorConfig,
    default_orient_path,
    frame_from_capture,
    load_result,
    save_result,
)
from egovip.vision.detector import Detections, GroundTruthDetector, GroundTruthNoise, detect_capture


@pytest.fixture(scope="module")
def cap8(tmp_path_factory):
    """A 2.5 s, 8-IMU synthetic capture of the built-in walk (legs come into view)."""
    from egovip import capture
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("pipeline") / "walk8"
    synthesize(load_any("walk"), out, SynthConfig(seconds=2.5, seed=4, imus=8, lod="low",
                                                    image_format="jpg"))
    return capture.load(out)


@pytest.fixture(scope="module")
def gt_det(cap8):
    return detect_capture(cap8, GroundTruthDetector(), progress=False)


def _all_visible(det: Detections) -> Detections:
    return Detections(det.px, det.depth, det.conf, np.ones_like(det.visible), det.p_head,
                      det.latency_ms, "all")


def _config(method: str, **kw) -> ReconstructorConfig:
    return ReconstructorConfig(method=method, fit_shape=False, pose_params=False, **kw)


def test_online_path_equals_offline_path_frame_by_frame(cap8, gt_det, tmp_path):
    rec = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    offline = rec.run(cap8, detections=gt_det, progress=False)
    online = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    online.reset()
    for i in range(cap8.n_frames):  # one frame in, one pose out
        state = online.step(frame_from_capture(cap8, i, gt_det.frame(i)))
        np.testing.assert_array_equal(state.joints_world, offline.joints[i])
        np.testing.assert_array_equal(state.bone_rot, offline.bone_rot[i])
        np.testing.assert_array_equal(state.bone_rot_all, offline.bone_rot_all[i])
    # and a second run() after the first gives the same (reset() forgets everything)
    again = rec.run(cap8, detections=gt_det, progress=False)
    np.testing.assert_array_equal(again.joints, offline.joints)
    # the result file round-trips exactly
    back = load_result(save_result(offline, tmp_path / "r.npz"))
    for name in ("joints", "bone_rot", "bone_rot_all", "root_pos", "root_rot", "joint_observed",
                 "latency_ms", "det_px", "det_visible"):
        np.testing.assert_array_equal(getattr(back, name), getattr(offline, name))
    assert back.method == "ours" and back.config["reconstructor"]["method"] == "ours"


def test_noise_free_detections_give_the_true_joints_and_ik_the_true_directions(cap8, gt_det):
    """HG3D: every joint detected (noise-free) -> the true joints; the bones' y axes by IK are
    the true bone directions (the twist follows the rest rule, so only directions are exact)."""
    gt = cap8.groundtruth
    cap8 = dataclasses.replace(cap8, T_world_head=gt["T_world_head"])  # not the VSLAM estimate
    # the measurements alone (w_l = w_t = 0), the true bone lengths: exact
    off = MultiViewConfig(torso=JointWeights(1.0, 0.0, 0.0), arm=JointWeights(2.0, 0.0, 0.0),
                          leg=JointWeights(1.0, 0.0, 0.0),
                          rest_bone_lengths=tuple(gt["bone_lengths"]))
    res = Reconstructor(cap8.rig, _config("hg3d", multiview=off), fps=cap8.fps).run(
        cap8, detections=_all_visible(gt_det), progress=False)
    err = np.linalg.norm(res.joints - gt["joints"], axis=-1)
    assert np.nanmax(err) < 1e-4, np.nanmax(err)
    # with the paper's priors the temporal term lags a moving joint by millimetres
    paper = Reconstructor(cap8.rig, _config("hg3d"), fps=cap8.fps).run(
        cap8, detections=_all_visible(gt_det), progress=False)
    assert np.mean(np.linalg.norm(paper.joints - gt["joints"], axis=-1)) < 0.01
    d_est = res.bone_rot[..., :, 1]
    d_true = gt["bone_rot"][..., :, 1]
    ang = np.degrees(np.arccos(np.clip(np.sum(d_est * d_true, -1), -1, 1)))
    assert np.max(ang) < 0.5, np.max(ang)
    assert res.method == "hg3d" and np.all(res.valid)


def test_ours8_calibrates_every_imu_and_beats_a_fixed_identity_offset(cap8, gt_det):
    """Ours8 calibrates all 8 sensors (4.4); with the truth for the seen bones, its limb
    orientations are far better than eq. 8 with R^W = I (no calibration)."""
    rec = Reconstructor(cap8.rig, _config("ours8"), fps=cap8.fps)
    res = rec.run(cap8, detections=gt_det, progress=False)
    gt = cap8.groundtruth
    assert rec.calib is not None and len(rec.calib.sites) == 8
    ang = rotation_angle_deg(res.bone_rot, gt["bone_rot"])
    # the true offsets (up to 30 degrees) against the estimate after the sequence
    off_err = rotation_angle_deg(rec.calib.R_W, gt["imu_offsets"][[cap8.rig.sites.index(s)
                                                                    for s in rec.calib.sites]])
    off_true = rotation_angle_deg(np.eye(3), gt["imu_offsets"])
    assert np.median(off_err) < 0.5 * np.median(off_true), (off_err, off_true)
    last = slice(cap8.n_frames // 2, None)
    arm = [sk.LIMB_BONES.index(b) for b in ("l_forearm", "r_forearm")]
    assert np.mean(ang[last][:, arm]) < 8.0, np.mean(ang[last][:, arm], 0)


def test_ours_uses_only_the_wrist_and_ankle_imus_of_an_8_imu_capture(cap8, gt_det):
    rec = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    assert rec.imu_sites == ("l_wrist", "r_wrist", "l_ankle", "r_ankle")
    res = rec.run(cap8, detections=gt_det, progress=False)
    report = evaluate(cap8.groundtruth, res)
    assert report["position_cm"]["visible"]["mean"] < 1.0  # noise-free detections
    assert report["frames"] == cap8.n_frames
    # the stage times are recorded per frame
    assert np.all(np.isfinite(res.stage_ms["orient_net"]))


def test_reconstructor_rejects_bad_input(cap8, tmp_path):
    with pytest.raises(InputError, match="unknown method"):
        ReconstructorConfig(method="magic")
    with pytest.raises(InputError, match="orientation network not found"):
        Reconstructor(cap8.rig, _config("ours", orient_net=str(tmp_path / "none.onnx")))
    rec = Reconstructor(cap8.rig, _config("ours8"), fps=cap8.fps)
    f = frame_from_capture(cap8, 0, detect_capture(cap8, GroundTruthDetector(),
                                                   progress=False).frame(0))
    f.imu_quat_wxyz = f.imu_quat_wxyz[:3]
    with pytest.raises(InputError, match="imu_quat_wxyz"):
        rec.step(f)


def test_result_file_errors_are_one_line(tmp_path, cap8, gt_det):
    with pytest.raises(InputError, match="not found"):
        load_result(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="not an egovip result"):
        load_result(tmp_path / "other.npz")
    res = Reconstructor(cap8.rig, _config("ours8"), fps=cap8.fps).run(
        cap8, detections=gt_det, progress=False)
    res.joints = res.joints[:, :5]
    with pytest.raises(InputError, match="'joints' has shape"):
        load_result(save_result(res, tmp_path / "bad.npz"))


# ----------------------------------------------------------------------------- evaluation
class _Fake:
    def __init__(self, joints, bone_rot, fps=30.0):
        self.joints, self.bone_rot, self.fps = joints, bone_rot, fps
        self.latency_ms = np.ones(len(joints))
        self.method = "fake"


def test_evaluation_oracles(cap8):
    gt = cap8.groundtruth
    perfect = summarize(frame_errors(gt, _Fake(gt["joints"], gt["bone_rot"])))
    assert perfect["position_cm"]["total"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert perfect["orientation_deg"]["total"]["mean"] == pytest.approx(0.0, abs=1e-4)
    # every joint 2 cm off along x, every bone turned 90 degrees about its own y axis
    shifted = gt["joints"] + np.array([0.02, 0.0, 0.0])
    Ry90 = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    r = summarize(frame_errors(gt, _Fake(shifted, gt["bone_rot"] @ Ry90)))
    for k in ("total", "visible"):
        assert r["position_cm"][k]["mean"] == pytest.approx(2.0, abs=1e-9)
        assert r["orientation_deg"][k]["mean"] == pytest.approx(90.0, abs=1e-6)
    # a missing frame is counted, not averaged
    J = gt["joints"].copy()
    J[0] = np.nan
    m = summarize(frame_errors(gt, _Fake(J, gt["bone_rot"])))
    assert m["position_cm"]["total"]["missing"] == sk.K
    # classes follow DESIGN.md: torso always visible; visible in either view wins
    vis = np.full((1, 2, sk.K), 2)
    vis[0, 0, sk.J["l_wrist"]] = 1
    vis[0, 1, sk.J["l_wrist"]] = 0
    vis[0, 0, sk.J["r_wrist"]] = 1
    cls = joint_classes(vis)[0]
    assert cls[sk.J["l_wrist"]] == 0 and cls[sk.J["r_wrist"]] == 1 and cls[sk.J["l_ankle"]] == 2
    assert np.all(cls[[sk.J[n] for n in sk.TORSO_JOINTS]] == 0)
    with pytest.raises(InputError, match="do not match"):
        frame_errors(gt, _Fake(gt["joints"][:5], gt["bone_rot"][:5]))


def test_cli_reconstruct_and_eval_json(cap8, gt_det, tmp_path, capsys):
    from egovip.cli import main
    from egovip.vision.detector import save_detections

    det = save_detections(tmp_path / "det.npz", detect_capture(
        cap8, GroundTruthDetector(GroundTruthNoise(px_sigma=1.0, depth_sigma_m=0.01, seed=1)),
        progress=False))
    out = tmp_path / "res.npz"
    from egovip.stream import PoseReceiver

    with PoseReceiver("udp://127.0.0.1:0") as rx:  # streamed while reconstructing
        assert main(["reconstruct", str(cap8.path), "--out", str(out), "--method", "ours8",
                     "--detections", str(det), "--no-shape", "--stream", rx.url_bound]) == 0
        rx.wait(cap8.n_frames, timeout=10)
        assert rx.stats.received == cap8.n_frames and rx.stats.lost == 0
        last = rx.latest()
    np.testing.assert_allclose(last.to_arrays().joints, load_result(out).joints[-1], atol=1e-5)
    capsys.readouterr()
    assert main(["eval", str(cap8.path), str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["method"] == "ours8" and report["frames"] == cap8.n_frames
    assert set(report["position_cm"]) == {"total", "visible", "occluded", "outside"}
    assert set(report["per_joint_cm"]) == set(sk.JOINTS)
    assert set(report["per_bone_deg"]) == set(sk.LIMB_BONES)
    same = evaluate(cap8.groundtruth, load_result(out))
    assert report["position_cm"]["total"]["mean"] == pytest.approx(same["position_cm"]["total"]["mean"])
    assert 0 < report["position_cm"]["visible"]["mean"] < 3.0
    # a bad method name, a missing capture: one line, exit 2
    assert main(["reconstruct", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "egovip: error:" in capsys.readouterr().err
    # --ignore-detections: 'none' uses every joint; an unknown joint is a one-line error
    every = tmp_path / "every.npz"
    assert main(["reconstruct", str(cap8.path), "--out", str(every), "--method", "ours8",
                 "--detections", str(det), "--no-shape", "--ignore-detections", "none"]) == 0
    assert load_result(every).config["reconstructor"]["ignore_detections"] == []
    assert load_result(out).config["reconstructor"]["ignore_detections"] == ["l_ankle", "r_ankle"]
    capsys.readouterr()
    assert main(["reconstruct", str(cap8.path), "--out", str(every), "--method", "ours8",
                 "--detections", str(det), "--ignore-detections", "l_ankle,l_foot"]) == 2
    err = capsys.readouterr().err
    assert "'l_foot'" in err and len(err.strip().splitlines()) == 1
    assert main(["reconstruct", str(cap8.path), "--out", str(every), "--method", "hg3d",
                 "--detections", str(det), "--ignore-detections", "none"]) == 2
    assert "hg3d" in capsys.readouterr().err
    assert main(["reconstruct", str(cap8.path), "--out", str(every), "--method", "ours8",
                 "--detections", str(det), "--ignore-detections", " , "]) == 2
    assert "joint names" in capsys.readouterr().err
    assert load_result(every).config["reconstructor"]["ignore_detections"] == []  # kept
    # --balance-weight: saved with the result; out of [0, 1] a one-line error, nothing written
    assert load_result(out).config["reconstructor"]["balance"]["weight"] == 0.35
    off = tmp_path / "off.npz"
    assert main(["reconstruct", str(cap8.path), "--out", str(off), "--method", "ours",
                 "--detections", str(det), "--no-shape", "--balance-weight", "0"]) == 0
    assert load_result(off).config["reconstructor"]["balance"]["weight"] == 0.0
    capsys.readouterr()
    bad = tmp_path / "bad.npz"

    def rejected(flag: str, cases) -> None:  # each a one-line error naming the flag, no file
        for method, value in cases:
            assert main(["reconstruct", str(cap8.path), "--out", str(bad), "--detections",
                         str(det), "--method", method, flag, value]) == 2
            err = capsys.readouterr().err
            assert flag in err and len(err.strip().splitlines()) == 1, (flag, method, value)
            assert not bad.exists()

    rejected("--balance-weight", (("ours", "1.5"), ("ours", "nan"), ("ours8", "0.5")))
    # --out-of-view-band: saved with the result; for ours only, >= 0
    from egovip.fusion.out_of_view import OutOfViewConfig

    assert load_result(out).config["reconstructor"]["out_of_view"]["edge_band_deg"] == (
        OutOfViewConfig().edge_band_deg)
    assert main(["reconstruct", str(cap8.path), "--out", str(off), "--method", "ours",
                 "--detections", str(det), "--no-shape", "--out-of-view-band", "0"]) == 0
    assert load_result(off).config["reconstructor"]["out_of_view"]["edge_band_deg"] == 0.0
    raised = load_result(out).arm_raise_deg  # per frame and arm, what the step turned
    assert raised.shape == (load_result(out).n_frames, 2)
    assert ((raised >= 0) & (raised <= 60)).all() and not load_result(off).arm_raise_deg.any()
    capsys.readouterr()
    rejected("--out-of-view-band", (("ours", "-1"), ("ours", "inf"), ("ours8", "20")))
    # --no-wrist-track: saved with the result; for ours only
    assert load_result(out).config["reconstructor"]["wrist_track"]["enabled"] is True
    assert main(["reconstruct", str(cap8.path), "--out", str(off), "--method", "ours",
                 "--detections", str(det), "--no-shape", "--no-wrist-track"]) == 0
    assert load_result(off).config["reconstructor"]["wrist_track"]["enabled"] is False
    # --no-arm-fusion: saved with the result, moves the seen arms back; for ours only
    assert load_result(out).config["reconstructor"]["arm_fusion"]["enabled"] is True
    fused = tmp_path / "fused.npz"
    assert main(["reconstruct", str(cap8.path), "--out", str(fused), "--method", "ours",
                 "--detections", str(det), "--no-shape"]) == 0
    assert main(["reconstruct", str(cap8.path), "--out", str(off), "--method", "ours",
                 "--detections", str(det), "--no-shape", "--no-arm-fusion"]) == 0
    a, b = load_result(fused), load_result(off)
    assert b.config["reconstructor"]["arm_fusion"]["enabled"] is False
    wrists = [sk.J["l_wrist"], sk.J["r_wrist"]]
    seen = a.joint_observed[:, wrists]
    assert seen.any()
    moved = np.linalg.norm(a.joints[:, wrists] - b.joints[:, wrists], axis=-1) > 1e-6
    assert moved[seen].mean() > 0.75  # the fusion moves most seen wrists (0.87; the gate, the rest)
    # --thigh-mirror: saved with the result, changes the thighs only
    assert load_result(fused).config["reconstructor"]["orient_mirror_thighs"] is False
    assert main(["reconstruct", str(cap8.path), "--out", str(off), "--method", "ours",
                 "--detections", str(det), "--no-shape", "--thigh-mirror"]) == 0
    c = load_result(off)
    assert c.config["reconstructor"]["orient_mirror_thighs"] is True
    thighs = [sk.LIMB_BONES.index("l_thigh"), sk.LIMB_BONES.index("r_thigh")]
    assert np.abs(c.bone_rot[:, thighs] - a.bone_rot[:, thighs]).max() > 1e-4
    # both flags are for ours only: ours8 refuses each in one line and writes nothing
    for flag in ("--no-wrist-track", "--no-arm-fusion", "--thigh-mirror"):
        capsys.readouterr()
        assert main(["reconstruct", str(cap8.path), "--out", str(bad), "--detections",
                     str(det), "--method", "ours8", flag]) == 2
        err = capsys.readouterr().err
        assert flag in err and len(err.strip().splitlines()) == 1, flag
        assert not bad.exists()


def test_the_shipped_orientation_network_exists():
    assert default_orient_path().is_file(), "ship egovip/weights/orient_net.onnx (egovip train orient)"
    assert default_orient_path(body_cues=False).is_file(), "ship weights/orient_net_paper.onnx"
    from egovip.fusion.orient_net import OrientationNetwork

    assert OrientationNetwork.from_file(default_orient_path()).body_cues
    assert not OrientationNetwork.from_file(default_orient_path(body_cues=False)).body_cues


def test_leg_lengths_from_the_floor_recover_a_wrong_scale(cap8):
    """The true joints and leg rotations of a walk, leg lengths 25 % too long: the floor
    contact brings them back within 3 %; with the floor off they stay."""
    from egovip.pipeline import FloorConfig, LegLengthFromFloor

    gt = cap8.groundtruth
    true = gt["bone_lengths"]
    wrong = true.copy()
    legs = [sk.B[b] for b in ("l_thigh", "r_thigh", "l_lower_leg", "r_lower_leg")]
    wrong[legs] *= 1.25
    est = LegLengthFromFloor(FloorConfig(leg_prior_weight=0.0))  # the floor's length alone
    for t in range(cap8.n_frames):
        out = est.step(gt["joints"][t], np.ones(sk.K, bool), gt["bone_rot"][t], np.ones(8, bool), wrong)
    np.testing.assert_allclose(out[legs], true[legs], rtol=0.03)
    assert est.hip_shift_m == 0.0
    off = LegLengthFromFloor(FloorConfig(floor_z=None))
    assert np.array_equal(off.step(gt["joints"][0], np.ones(sk.K, bool), gt["bone_rot"][0],
                                   np.ones(8, bool), wrong), wrong)


def test_floor_and_prior_leg_lengths_mix_and_the_hips_move_to_keep_the_foot_down(cap8):
    """``FloorConfig.leg_prior_weight``: true leg lengths with hips 3 cm too high (a detector
    bias) -> with the prior's full weight the lengths stay and the moved hips end where they
    end without the bias (the floor and the lengths fix their height); with a share w the
    scale is (1 - w) s_floor + w and the hip move keeps the lower foot on the floor; a
    weight outside [0, 1] is refused."""
    from egovip.pipeline import FloorConfig, LegLengthFromFloor

    gt = cap8.groundtruth
    true = gt["bone_lengths"]
    legs = [sk.B[b] for b in ("l_thigh", "r_thigh", "l_lower_leg", "r_lower_leg")]
    hips = [sk.J["l_hip"], sk.J["r_hip"]]
    ones = np.ones(sk.K, bool), np.ones(8, bool)
    res = {}
    for w, bias in ((0.0, 0.03), (0.28, 0.03), (1.0, 0.03), (1.0, 0.0)):
        est = LegLengthFromFloor(FloorConfig(leg_prior_weight=w))
        for t in range(cap8.n_frames):
            J = gt["joints"][t].copy()
            J[hips, 2] += bias
            out = est.step(J, ones[0], gt["bone_rot"][t], ones[1], true)
        res[w if bias else "unbiased"] = (est.floor_scale, est.scale, est.hip_shift_m, out)
    s_floor = res[0.0][0]
    assert s_floor > 1.02  # the high hips make the floor ask for longer legs
    assert res[0.0][2] == 0.0 and res[0.0][1] == s_floor
    assert res[1.0][1] == 1.0  # the prior's (here true) lengths
    np.testing.assert_allclose(res[1.0][3][legs], true[legs], rtol=1e-12)
    # the hips' bias taken out: biased hips + their move = unbiased hips + theirs (a walk's
    # stance ankle is not exactly at ankle_height_m, so neither move is 0 or -3 cm alone)
    assert 0.03 + res[1.0][2] == pytest.approx(res["unbiased"][2], abs=0.003)
    assert res[1.0][2] < -0.015
    drop = est._drop  # the last run's, the same frames
    f, sc, shift, out = res[0.28]
    assert f == pytest.approx(s_floor) and sc == pytest.approx(0.72 * s_floor + 0.28)  # w 0.28
    np.testing.assert_allclose(out[legs], true[legs] * sc, rtol=1e-12)
    # the lower foot stays where the floor scale put it: hip + shift - scale * drop
    assert shift == pytest.approx((sc - s_floor) * drop) and -0.03 < shift < 0
    # the prior's share from given prior lengths: legs 25 % too long in the multi-view
    # lengths, the true ones as the prior's, its full weight -> the true lengths
    wrong = true.copy()
    wrong[legs] *= 1.25
    est = LegLengthFromFloor(FloorConfig(leg_prior_weight=1.0))
    for t in range(cap8.n_frames):
        out = est.step(gt["joints"][t], ones[0], gt["bone_rot"][t], ones[1], wrong, true)
    np.testing.assert_allclose(out[legs], true[legs], rtol=1e-12)
    with pytest.raises(InputError, match="leg_prior_weight"):
        FloorConfig(leg_prior_weight=1.5)


def test_hidden_elbow_and_knee_follow_the_seen_tip_and_the_lower_bone(cap8):
    """A seen wrist / ankle and the true forearm / lower-leg rotation place the unseen elbow
    / knee exactly; a joint that was seen, or a chain whose tip was not, is left alone."""
    from egovip.fusion.orient_data import LOWER_LIMB_IDX
    from egovip.pipeline import infer_hidden_middle_joints

    gt = cap8.groundtruth
    t = 10
    J_true = gt["joints"][t]
    R_low = gt["bone_rot"][t][LOWER_LIMB_IDX]
    lengths = gt["bone_lengths"]
    valid = np.ones(sk.K, bool)
    hidden = [sk.J["l_elbow"], sk.J["r_knee"]]
    valid[hidden] = False
    valid[sk.J["r_wrist"]] = valid[sk.J["r_elbow"]] = False  # no tip: stays unseen
    J_in = np.where(valid[:, None], J_true, np.nan)
    J, ok = infer_hidden_middle_joints(J_in, valid, R_low, lengths)
    np.testing.assert_allclose(J[hidden], J_true[hidden], atol=1e-9)
    assert ok[hidden].all() and not ok[sk.J["r_elbow"]] and np.isnan(J[sk.J["r_elbow"]]).all()
    np.testing.assert_array_equal(J[valid], J_in[valid])
    assert not np.shares_memory(J, J_in)


def test_stature_cue_pulls_hips_that_are_too_near_back(cap8, gt_det):
    """Hip detections 8 % too near the cameras (the depth bias of a network that regresses
    to the mean body): the headset height's spine length moves the hips back, in the
    multi-view step and through the leg prior of the floor's hip move (measured: 4.15 cm
    without the cue, 0.41 with it; 0.96 with the cue and without the floor's move)."""
    from egovip.pipeline import StatureConfig

    det = dataclasses.replace(gt_det, depth=gt_det.depth.copy(), p_head=gt_det.p_head.copy())
    hips = [sk.J["l_hip"], sk.J["r_hip"]]
    for c, view in enumerate(("left", "right")):
        centre = cap8.rig.camera(view).T_head_cam[:3, 3]
        det.depth[:, c, hips] *= 0.92
        det.p_head[:, c, hips] = centre + 0.92 * (det.p_head[:, c, hips] - centre)
    err = {}
    for on in (True, False):
        res = Reconstructor(cap8.rig, _config("ours", stature=StatureConfig(enabled=on)),
                            fps=cap8.fps).run(cap8, detections=det, progress=False)
        late = slice(40, None)  # once the cue has 30 frames
        err[on] = np.linalg.norm(res.joints[late][:, hips] - cap8.groundtruth["joints"][late][:, hips],
                                 axis=-1).mean()
    assert err[True] < 0.5 * err[False] and err[True] < 0.01, err


def test_online_detector_gets_the_same_wearer_scale_as_egovip_detect(cap8):
    """The Reconstructor running the shipped detector on the images gives every frame the
    stature cue ``detect_capture`` gives it (one rule, egovip.vision.depth_scale): the same
    ranges, with the wearer-scale factors applied."""
    from egovip.pipeline import default_detector_path
    from egovip.vision.detector import Detector

    det = Detector.from_file(default_detector_path("ours"))
    assert det.depth_scale is not None  # the shipped card carries it
    T = 12
    sub = dataclasses.replace(cap8, meta={**cap8.meta, "frames": T}, t=cap8.t[:T],
                              T_world_head=cap8.T_world_head[:T])
    offline = detect_capture(sub, det, progress=False)
    rec = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    for i in range(T):
        rec.step(frame_from_capture(cap8, i))
        d = rec.report.detection
        np.testing.assert_allclose(d.depth, offline.depth[i], rtol=1e-6)
        np.testing.assert_allclose(d.depth_factor, offline.depth_factor[i], rtol=1e-9)
    assert np.abs(offline.depth_factor - 1).max() > 0.01
    plain = detect_capture(sub, det, progress=False, floor_z=None)
    np.testing.assert_allclose(offline.depth, plain.depth * offline.depth_factor, rtol=1e-6)


def test_body_cue_network_gets_the_headset_and_hip_cues_online(cap8, gt_det, tmp_path):
    """A network trained with body cues (77 features) gets, every frame, the headset velocity in
    the root frame, its drop below the running standing height and the fused hips' height over
    that height; online == offline; without a floor it is refused."""
    import torch

    from egovip.fusion.orient_net import OrientNetConfig, OrientTransformer, export_onnx
    from egovip.pipeline import FloorConfig
    from egovip.vision.depth_scale import WearerHeight

    torch.manual_seed(0)
    model = OrientTransformer(OrientNetConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32,
                                              body_cues=True))
    path = str(export_onnx(model, tmp_path / "cues.onnx", metadata={"fps": cap8.fps}))
    with pytest.raises(InputError, match="floor"):
        Reconstructor(cap8.rig, _config("ours", orient_net=path, floor=FloorConfig(floor_z=None)))
    # A floor above the headset is a clear error, not infinite features.
    wrong = Reconstructor(cap8.rig, _config("ours", orient_net=path,
                                             floor=FloorConfig(floor_z=5.0)), fps=cap8.fps)
    with pytest.raises(InputError, match="floor"):
        wrong.step(frame_from_capture(cap8, 0, gt_det.frame(0)))
    # Without a floor and without an explicit network, the shipped 72-feature one is used.
    no_floor = Reconstructor(cap8.rig, _config("ours", floor=FloorConfig(floor_z=None)))
    assert not no_floor._orient.body_cues and no_floor.features.n_features == 72
    # the features as each frame makes them (the refeatured window would bypass step)
    rec = Reconstructor(cap8.rig, _config("ours", orient_net=path, orient_refeature=False),
                        fps=cap8.fps)
    seen_x, roots, hips = [], [], []
    step = rec._orient.step

    def spy(x, R_root):
        seen_x.append(np.array(x))
        roots.append(np.array(R_root))
        return step(x, R_root)

    rec._orient.step = spy
    offline = rec.run(cap8, detections=gt_det, progress=False,
                      on_frame=lambda i, s, r: hips.append(
                          r.multiview.joints_world[[sk.J["l_hip"], sk.J["r_hip"]], 2].mean()))
    x = np.stack(seen_x)
    assert x.shape == (cap8.n_frames, 77)
    p = cap8.T_world_head[:, :3, 3]
    v = np.diff(p, axis=0) * cap8.fps
    np.testing.assert_allclose(x[1:, 72:75], np.einsum("tji,tj->ti", np.stack(roots)[1:], v),
                               atol=1e-6)
    H = np.array(WearerHeight().series(p[:, 2]))
    np.testing.assert_allclose(x[:, 75], p[:, 2] - H, atol=1e-9)
    np.testing.assert_allclose(x[:, 76], np.array(hips) / H, atol=1e-9)
    online = Reconstructor(cap8.rig, _config("ours", orient_net=path, orient_refeature=False),
                           fps=cap8.fps)
    for i in range(cap8.n_frames):
        state = online.step(frame_from_capture(cap8, i, gt_det.frame(i)))
        np.testing.assert_array_equal(state.bone_rot, offline.bone_rot[i])


def test_a_saved_calibration_warm_starts_the_next_capture(cap8, gt_det, tmp_path, capsys):
    from egovip.cli import main

    true_rw = np.asarray(cap8.groundtruth["imu_offsets"])
    cold = Reconstructor(cap8.rig, _config("ours8"), fps=cap8.fps)
    first_cold = []
    cold.run(cap8, detections=gt_det, progress=False,
             on_frame=lambda i, s, r: first_cold.append(r.imu.R_W) if i == 0 else None)
    path = cold.save_calibration(tmp_path / "calib.npz")
    end = cold.calib.R_W
    warm = Reconstructor(cap8.rig, _config("ours8", calibration=str(path)), fps=cap8.fps)
    np.testing.assert_array_equal(warm.calib.R_W, end)  # reset() loaded it
    first_warm = []
    warm.run(cap8, detections=gt_det, progress=False,
             on_frame=lambda i, s, r: first_warm.append(r.imu.R_W) if i == 0 else None)
    err_cold = rotation_angle_deg(first_cold[0], true_rw).mean()
    err_warm = rotation_angle_deg(first_warm[0], true_rw).mean()
    assert err_warm < 0.5 * err_cold, (err_warm, err_cold)
    with pytest.raises(InputError, match="no IMU calibration"):
        Reconstructor(cap8.rig, _config("hg3d", calibration=str(path)))
    # The command line writes and reads the same file; hg3d has nothing to save.
    det_path = tmp_path / "det.npz"
    from egovip.vision.detector import save_detections

    save_detections(det_path, gt_det)
    out = tmp_path / "r.npz"
    assert main(["reconstruct", str(cap8.path), "--out", str(out), "--method", "ours8",
                 "--detections", str(det_path), "--no-shape", "--calibration-in", str(path),
                 "--calibration-out", str(tmp_path / "calib2.npz")]) == 0
    assert (tmp_path / "calib2.npz").is_file()
    assert main(["reconstruct", str(cap8.path), "--out", str(out), "--method", "hg3d",
                 "--detections", str(det_path), "--no-shape", "--calibration-out",
                 str(tmp_path / "x.npz")]) == 2
    assert "no IMU calibration" in capsys.readouterr().err


def test_two_calibration_passes_equal_a_warm_start_from_the_first_pass(cap8, gt_det, tmp_path):
    """``calibration_passes=2`` (offline) is a run started from the calibration a first run
    over the same capture learnt, frame by frame; its first frames' offsets are the learnt
    ones, nearer the truth than a cold start's."""
    cold = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    true_rw = np.asarray(cap8.groundtruth["imu_offsets"])[cold._imu_idx]  # the 4 sensors used
    first_cold = []
    cold.run(cap8, detections=gt_det, progress=False,
             on_frame=lambda i, s, r: first_cold.append(r.imu.R_W) if i == 0 else None)
    path = cold.save_calibration(tmp_path / "calib.npz")
    warm = Reconstructor(cap8.rig, _config("ours", calibration=str(path)), fps=cap8.fps)
    ref = warm.run(cap8, detections=gt_det, progress=False)
    two = Reconstructor(cap8.rig, _config("ours", calibration_passes=2), fps=cap8.fps)
    first_two = []
    res = two.run(cap8, detections=gt_det, progress=False,
                  on_frame=lambda i, s, r: first_two.append(r.imu.R_W) if i == 0 else None)
    np.testing.assert_array_equal(res.joints, ref.joints)
    np.testing.assert_array_equal(res.bone_rot, ref.bone_rot)
    assert res.config["reconstructor"]["calibration_passes"] == 2
    err_cold = rotation_angle_deg(first_cold[0], true_rw).mean()
    err_two = rotation_angle_deg(first_two[0], true_rw).mean()
    assert err_two < 0.5 * err_cold, (err_two, err_cold)
    with pytest.raises(InputError, match="calibration-passes"):
        _config("ours", calibration_passes=0)
    with pytest.raises(InputError, match="orient_hold_frames"):
        _config("ours", orient_hold_frames=-1)
    with pytest.raises(InputError, match="no IMU calibration to learn"):
        Reconstructor(cap8.rig, _config("hg3d", calibration_passes=2))
    # The command line: the flags reach the saved configuration; hg3d and dip refuse.
    from egovip.cli import main
    from egovip.vision.detector import save_detections

    det_path = tmp_path / "det.npz"
    save_detections(det_path, gt_det)
    out = tmp_path / "two.npz"
    base = ["reconstruct", str(cap8.path), "--out", str(out), "--detections", str(det_path),
            "--no-shape"]
    assert main(base + ["--calibration-passes", "2", "--orient-mirror"]) == 0
    cfg = load_result(out).config["reconstructor"]
    assert cfg["calibration_passes"] == 2 and cfg["orient_mirror"] is True
    for method in ("hg3d", "dip"):
        assert main(base + ["--method", method, "--calibration-passes", "2"]) == 2


def test_visual_hold_reaches_the_network_when_the_detector_flickers(cap8, gt_det):
    """``orient_hold_frames`` is the feature builder's hold; with elbows the detector loses for
    single frames the held run's upper bones differ from the unheld run's."""
    import copy

    held = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps)
    plain = Reconstructor(cap8.rig, _config("ours", orient_hold_frames=0), fps=cap8.fps)
    assert held.features.hold_frames == ReconstructorConfig().orient_hold_frames == 2
    assert plain.features.hold_frames == 0
    flicker = copy.deepcopy(gt_det)
    elbows = [sk.J["l_elbow"], sk.J["r_elbow"]]
    flicker.visible[1::4, :, elbows] = False  # every 4th frame, both views
    a = held.run(cap8, detections=flicker, progress=False)
    b = plain.run(cap8, detections=flicker, progress=False)
    upper_arms = [sk.LIMB_BONES.index("l_upper_arm"), sk.LIMB_BONES.index("r_upper_arm")]
    assert np.abs(a.bone_rot[:, upper_arms] - b.bone_rot[:, upper_arms]).max() > 1e-3


def test_ignored_detections_count_as_unseen_everywhere(cap8, gt_det):
    """``ignore_detections`` (default: the ankles) is the same run as detections whose
    ignored joints were never reported visible: they reach neither the multi-view step,
    the calibration, the network nor the body fit, and forward kinematics places them."""
    ankles = [sk.J["l_ankle"], sk.J["r_ankle"]]
    gt_det = _all_visible(gt_det)  # every joint reported seen (the walk hides its feet)
    hidden = dataclasses.replace(gt_det, visible=gt_det.visible.copy())
    hidden.visible[:, :, ankles] = False
    for method in ("ours", "ours8"):
        default = Reconstructor(cap8.rig, _config(method), fps=cap8.fps).run(
            cap8, detections=gt_det, progress=False)
        oracle = Reconstructor(cap8.rig, _config(method, ignore_detections=()),
                               fps=cap8.fps).run(cap8, detections=hidden, progress=False)
        used = Reconstructor(cap8.rig, _config(method, ignore_detections=()),
                             fps=cap8.fps).run(cap8, detections=gt_det, progress=False)
        np.testing.assert_array_equal(default.joints, oracle.joints)
        assert not default.joint_observed[:, ankles].any()
        assert used.joint_observed[:, ankles].any()
        assert not np.array_equal(used.joints, default.joints)
        # the raw detections are kept in the result as the detector gave them
        np.testing.assert_array_equal(default.det_visible, gt_det.visible)
    # hg3d (the paper's visual baseline) uses every joint whatever the setting
    a = Reconstructor(cap8.rig, _config("hg3d"), fps=cap8.fps).run(
        cap8, detections=gt_det, progress=False)
    b = Reconstructor(cap8.rig, _config("hg3d", ignore_detections=()), fps=cap8.fps).run(
        cap8, detections=gt_det, progress=False)
    np.testing.assert_array_equal(a.joints, b.joints)


def test_ignore_detections_rejects_bad_joint_names():
    assert ReconstructorConfig(ignore_detections=["l_knee"]).ignore_detections == ("l_knee",)
    with pytest.raises(InputError, match=r"unknown joint.*'l_foot'"):
        ReconstructorConfig(ignore_detections=("l_foot",))
    with pytest.raises(InputError, match="torso joints"):
        ReconstructorConfig(ignore_detections=("l_hip",))
    for bad in ("l_ankle", 5, (3,)):
        with pytest.raises(InputError, match="tuple of joint names"):
            ReconstructorConfig(ignore_detections=bad)


def test_bench_refuses_a_missing_orientation_network_before_timing(tmp_path, capsys):
    from egovip.cli import main

    missing = tmp_path / "none.onnx"
    assert main(["bench", "--only", "pipeline", "--orient-net", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.onnx" in err[0] and "not found" in err[0]


def test_the_floors_hip_move_reaches_the_output_not_the_multiview_step(cap8, gt_det):
    """With ``leg_prior_weight`` > 0 the body fit gets the hips moved by ``hip_shift_m``,
    while the multi-view step's hips (and so the floor scale measured on them) stay those
    of the run without the move: the move is not fed back into the next frame's fusion."""
    from egovip.pipeline import FloorConfig

    hips = [sk.J["l_hip"], sk.J["r_hip"]]
    runs = {}
    for w in (0.0, 0.28):
        rec = Reconstructor(cap8.rig, _config("ours8", floor=FloorConfig(leg_prior_weight=w)),
                            fps=cap8.fps)
        rec.reset()
        mv, out, shift = [], [], []
        for i in range(cap8.n_frames):
            state = rec.step(frame_from_capture(cap8, i, gt_det.frame(i)))
            mv.append(rec.report.multiview.joints_world[hips])
            out.append(state.joints_world[hips])
            shift.append(rec.legs.hip_shift_m)
        runs[w] = np.array(mv), np.array(out), np.array(shift)
    np.testing.assert_allclose(runs[0.28][0], runs[0.0][0], atol=1e-9)
    moved = np.abs(runs[0.28][2]) > 1e-4
    assert moved.sum() > cap8.n_frames // 2 and not np.any(runs[0.0][2])
    dz = runs[0.28][1][..., 2] - runs[0.28][0][..., 2]  # output hips minus fused hips
    np.testing.assert_allclose(dz[moved], np.repeat(runs[0.28][2][moved, None], 2, 1), atol=2e-3)


# -- the quiet-standing balance prior (BalanceConfig) ----------------------------------------
def _standing_state(knee_seen: bool = False):
    """A body standing upright facing +y, legs straight down under the hips, arms hanging:
    the BodyFit state with the knees and ankles placed by forward kinematics."""
    from egovip.fusion.body_fit import BodyFit

    J = np.full((13, 3), np.nan)
    J[sk.J["neck"]] = (0.0, 0.0, 1.45)
    for s, x in (("l", -1.0), ("r", 1.0)):
        J[sk.J[f"{s}_shoulder"]] = (0.18 * x, 0.0, 1.42)
        J[sk.J[f"{s}_elbow"]] = (0.20 * x, 0.0, 1.15)
        J[sk.J[f"{s}_wrist"]] = (0.20 * x, 0.0, 0.91)
        J[sk.J[f"{s}_hip"]] = (0.10 * x, 0.0, 0.90)
    valid = np.isfinite(J[:, 0])
    lengths = sk.DEFAULT_BONE_LENGTHS.copy()
    if knee_seen:
        J[sk.J["l_knee"]] = J[sk.J["l_hip"]] - (0, 0, lengths[sk.B["l_thigh"]])
        valid = np.isfinite(J[:, 0])
    down = np.broadcast_to([0.0, 0.0, -1.0], (8, 3))
    rot = sk.frame_from_direction(down, np.broadcast_to(sk.FORWARD, (8, 3)))
    state = BodyFit().step(J, valid, rot, np.ones(8, bool), lengths)
    return state, lengths


def test_balance_prior_pulls_a_standing_bodys_ankles_toward_the_prior_offset():
    """Quiet standing (still ankle sensors): the thighs turn about the hips so that the
    mid-ankle point moves ``weight`` of the way from its offset to ``ankle_offset_m`` (here
    from 0, ankles under an upright body, to -4.9 cm), ramped in; lengths, lower legs and
    hips stay; a moving sensor or a seen knee leaves the body as it is."""
    from egovip.pipeline import BalanceConfig, QuietStandingBalance, upper_body_com

    cfg = BalanceConfig()
    still_R, still_acc = np.tile(np.eye(3), (2, 1, 1)), np.tile([0.0, 0.0, 9.81], (2, 1))
    ref, lengths = _standing_state()
    offset0 = float((ref.joints_world[[11, 12]].mean(0) - upper_body_com(ref.joints_world))[1])
    assert abs(offset0) < 1e-9  # the arms hang at the shoulders' depth: all at y = 0
    bal = QuietStandingBalance(cfg, fps=30.0)
    for t in range(60):
        state, _ = _standing_state()
        bal.step(state, still_R, still_acc, lengths)
        if t < cfg.still_frames - 1:
            np.testing.assert_array_equal(state.joints_world, ref.joints_world)
    shift = cfg.weight * (cfg.ankle_offset_m - offset0)
    assert bal.standing and bal.shift_m == pytest.approx(shift, abs=1e-6)
    J = state.joints_world
    for s in "lr":
        hip, knee, ankle = (sk.J[f"{s}_{n}"] for n in ("hip", "knee", "ankle"))
        l_th = lengths[sk.B[f"{s}_thigh"]]
        phi = bal.shift_m / l_th
        np.testing.assert_allclose(J[hip], ref.joints_world[hip])
        np.testing.assert_allclose(J[knee] - J[hip], l_th * np.array([0, np.sin(phi), -np.cos(phi)]),
                                   atol=1e-12)
        np.testing.assert_allclose(J[ankle] - J[knee], ref.joints_world[ankle] - ref.joints_world[knee],
                                   atol=1e-12)
        R = state.bone_rot[sk.LIMB_BONES.index(f"{s}_thigh")]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R[:, 1], (J[knee] - J[hip]) / l_th, atol=1e-12)
        np.testing.assert_array_equal(state.bone_rot_all[sk.B[f"{s}_thigh"]], R)
    # the ankles moved back by the shift (the arms did not move, so the CoM stays)
    assert float(J[[11, 12]].mean(0)[1]) == pytest.approx(l_th * np.sin(phi), abs=1e-12)
    assert bal.shift_m < -0.01

    # sensors turning at 3 rad/s: never standing, nothing moves
    bal = QuietStandingBalance(cfg, fps=30.0)
    for t in range(30):
        state, _ = _standing_state()
        turn = np.tile(sk.frame_from_direction(np.array([0.0, np.sin(0.1 * t), -np.cos(0.1 * t)]),
                                               sk.FORWARD), (2, 1, 1))
        bal.step(state, turn, still_acc, lengths)
        np.testing.assert_array_equal(state.joints_world, ref.joints_world)
    assert not bal.standing
    # a knee the cameras saw: its measured position stays, so does the other leg
    bal = QuietStandingBalance(cfg, fps=30.0)
    for _ in range(30):
        seen, _ = _standing_state(knee_seen=True)
        before = seen.joints_world.copy()
        bal.step(seen, still_R, still_acc, lengths)
        np.testing.assert_array_equal(seen.joints_world, before)
    with pytest.raises(InputError, match=r"BalanceConfig\.weight"):
        BalanceConfig(weight=1.5)
    for bad_field in ({"rate_max": 0.0}, {"acc_tol": float("nan")}, {"ankle_offset_m": float("inf")},
                      {"max_turn_deg": -1.0}, {"still_frames": 0}, {"ramp": 0.0}):
        with pytest.raises(InputError, match=r"BalanceConfig\." + next(iter(bad_field))):
            BalanceConfig(**bad_field)


# -- the wrist IMUs over the detector's arm gaps (WristTrackConfig) -----------------------------


def test_wrist_imus_bridge_the_arms_a_detector_loses_in_a_punch(tmp_path):
    """The built-in straight punches, detections from the ground truth, but both arm joints
    dropped whenever the wrist is outside the field of view (what the shipped detector does
    on the comparison clips' punch, docs/results.md). The wrist IMUs bring the lost arms
    closer than the orientation network alone, with the online calibration and with the
    true one; frames before the first gap are the same either way."""
    from egovip import capture
    from egovip.fusion.wrist_track import WristTrackConfig
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    out = tmp_path / "punch"
    synthesize(load_any("punch"), out, SynthConfig(seconds=3.0, seed=4, imus=4, lod="low",
                                                   image_format="jpg"))
    cap = capture.load(out)
    gt = cap.groundtruth
    det = detect_capture(cap, GroundTruthDetector(), progress=False)
    outside = (np.asarray(gt["visibility"]) == 2).all(axis=1)  # (T, 13), in both views
    hide = np.zeros(det.visible.shape[::2], bool)  # (T, 13)
    for elbow, wrist in ((sk.J["l_elbow"], sk.J["l_wrist"]), (sk.J["r_elbow"], sk.J["r_wrist"])):
        hide[outside[:, wrist], elbow] = hide[outside[:, wrist], wrist] = True
    assert hide.any(axis=0).sum() == 4 and hide.sum() >= 30  # both arms leave the view
    vis = det.visible & ~hide[:, None, :]
    det = Detections(det.px, det.depth, det.conf, vis, det.p_head, det.latency_ms, "gaps")
    errors = {}
    for on in (True, False):
        rec = Reconstructor(cap.rig, _config("ours", wrist_track=WristTrackConfig(enabled=on)),
                            fps=cap.fps)
        res = rec.run(cap, detections=det, progress=False)
        errors[on] = np.linalg.norm(res.joints - gt["joints"], axis=-1)
        if on:
            first = int(np.flatnonzero(hide.any(axis=1))[0])
            joints_on = res.joints[:first]
        else:
            np.testing.assert_array_equal(res.joints[:first], joints_on)
        weight = res.arm_imu_weight  # (T, 2), saved with the result
        if on:
            # never where the wrist was detected; in most of the frames it was dropped
            wrists = [sk.J["l_wrist"], sk.J["r_wrist"]]
            assert np.all(weight[res.joint_observed[:, wrists]] == 0)
            lost_arm = hide[:, wrists]
            assert (weight[lost_arm] > 0).mean() > 0.5 and np.all((weight >= 0) & (weight < 1))
            back = load_result(save_result(res, tmp_path / "r.npz"))
            np.testing.assert_array_equal(back.arm_imu_weight, weight)
            # egovip eval reports where it acted and the arm joints' error there
            arm = evaluate(gt, back)["arm_imu"]
            assert arm["arm_frames_fraction"] == pytest.approx((weight > 0).mean())
            err_cm = np.linalg.norm(res.joints - gt["joints"], axis=-1) * 100
            bridged = np.concatenate([err_cm[weight[:, 0] > 0][:, [sk.J["l_elbow"], sk.J["l_wrist"]]],
                                      err_cm[weight[:, 1] > 0][:, [sk.J["r_elbow"], sk.J["r_wrist"]]]])
            assert arm["arm_joints_cm_bridged"]["mean"] == pytest.approx(bridged.mean())
            assert arm["arm_joints_cm_bridged"]["count"] == bridged.size
        else:
            assert np.all(weight == 0)
    lost_on, lost_off = errors[True][hide].mean(), errors[False][hide].mean()
    assert lost_on < 0.92 * lost_off, (lost_on, lost_off)  # measured 12.5 against 19.2 cm
    assert errors[True].mean() < errors[False].mean()
    # the arms left the view, and the network's undetected wrists near its edge are what the
    # cameras contradict (WristTrackConfig.edge_std_m): without that rule the track counts less
    rec = Reconstructor(cap.rig, _config("ours", wrist_track=WristTrackConfig(edge_std_m=0.0)),
                        fps=cap.fps)
    res = rec.run(cap, detections=det, progress=False)
    lost_plain = np.linalg.norm(res.joints - gt["joints"], axis=-1)[hide].mean()
    assert lost_on < 0.85 * lost_plain < lost_off, (lost_on, lost_plain, lost_off)  # 16.6 cm


def test_seen_wrists_fused_with_the_forearm_imu_bring_the_arms_closer(tmp_path):
    """The built-in wave, detections from the ground truth with 2 px / 2 cm of noise: with the
    least-squares arm fusion (ArmFusionConfig) the elbows the detector does not have but
    whose wrist it has, placed by the orientation network's upper arm, come closer (measured
    5.78 -> 4.62 cm), and the arms and the whole body with them; so do the seen arm joints.
    The first frames, before the calibration has any visual pair, are where a fusion with
    fixed stds went wrong (the IMU forearm 20-30 degrees off): the calibration-dependent std
    and the chi-square gate keep them out."""
    from egovip import capture
    from egovip.fusion.arm_fusion import ArmFusionConfig
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    out = tmp_path / "wave"
    synthesize(load_any("wave"), out, SynthConfig(seconds=2.5, seed=4, imus=4, lod="low",
                                                  image_format="jpg"))
    cap = capture.load(out)
    gt = np.asarray(cap.groundtruth["joints"])
    det = detect_capture(cap, GroundTruthDetector(GroundTruthNoise(px_sigma=2.0, depth_sigma_m=0.02,
                                                                   seed=1)), progress=False)
    arms = [sk.J[n] for n in ("l_elbow", "r_elbow", "l_wrist", "r_wrist")]
    err, seen = {}, None
    for on in (True, False):
        res = Reconstructor(cap.rig, _config("ours", arm_fusion=ArmFusionConfig(enabled=on)),
                            fps=cap.fps).run(cap, detections=det, progress=False)
        err[on] = np.linalg.norm(res.joints - gt, axis=-1)
        if seen is None:
            seen = res.joint_observed
        np.testing.assert_array_equal(res.joint_observed, seen)  # the same joints seen
    lone = np.zeros_like(seen)  # elbows unseen whose wrist is seen
    for e, w in ((sk.J["l_elbow"], sk.J["l_wrist"]), (sk.J["r_elbow"], sk.J["r_wrist"])):
        lone[:, e] = seen[:, w] & ~seen[:, e]
    assert lone.sum() >= 20
    assert err[True][lone].mean() < 0.85 * err[False][lone].mean()
    assert err[True][:, arms].mean() < 0.9 * err[False][:, arms].mean()
    assert err[True].mean() < err[False].mean()
    seen_arms = seen[:, arms]  # measured: 1.95 against 2.16 cm
    assert err[True][:, arms][seen_arms].mean() < 0.95 * err[False][:, arms][seen_arms].mean()


def test_refeatured_window_equals_the_ring_buffer_when_the_calibration_holds(cap8, gt_det):
    """``orient_refeature`` recomputes the window's IMU features with this frame's R^W. With
    an R^W that never changes (the true offsets held fixed) that is the window each frame
    made, so the output is the same; with the online calibration, which moves, it is not."""
    from egovip.fusion.imu_calib import ImuCalibration

    class _Fixed(ImuCalibration):
        @property
        def R_W(self):
            return self.fixed

    truth = np.asarray(cap8.groundtruth["imu_offsets"])
    out = {}
    for fixed in (True, False):
        for rf in (True, False):
            rec = Reconstructor(cap8.rig, _config("ours", orient_refeature=rf), fps=cap8.fps)
            if fixed:
                rec.calib.__class__ = _Fixed
                rec.calib.fixed = truth[rec._imu_idx]
            out[fixed, rf] = rec.run(cap8, detections=gt_det, progress=False).joints
    np.testing.assert_allclose(out[True, True], out[True, False], atol=1e-5)
    assert np.abs(out[False, True] - out[False, False]).max() > 1e-3


def test_orientation_window_load_refuses_bad_windows():
    from egovip.fusion.orient_net import OrientationNetwork

    net = OrientationNetwork.from_file(default_orient_path())
    F = net.n_features
    for bad in (np.zeros((0, F)), np.zeros((net.window + 1, F)), np.zeros((3, F - 1)),
                np.full((3, F), np.nan)):
        with pytest.raises(InputError, match="load_window") as e:
            net.load_window(bad)
        assert "\n" not in str(e.value)
    x = np.random.default_rng(0).normal(size=(net.window, F)).astype(np.float32)
    net.reset()
    for row in x:
        net.push(row)
    a = net.predict(np.eye(3))
    net.load_window(x)
    np.testing.assert_allclose(net.predict(np.eye(3)), a, atol=1e-6)


def test_result_keeps_the_calibration_and_eval_scores_it(tmp_path, cap8, gt_det):
    """The result file keeps the IMU calibration's R^W per frame (``imu_R_W``,
    ``imu_sites``), and ``egovip eval`` scores it against the capture's true offsets:
    an oracle with the true offsets turned by 5 degrees about the world x axis is 5 degrees
    off in total and in tilt, one turned about the vertical 5 in total and 0 in tilt; a
    method without IMUs has none; a bad shape or a site the capture lacks is a one-line
    error."""
    res = Reconstructor(cap8.rig, _config("ours"), fps=cap8.fps).run(
        cap8, detections=gt_det, progress=False)
    back = load_result(save_result(res, tmp_path / "ours.npz"))
    T = res.n_frames
    assert back.imu_sites == res.imu_sites and len(back.imu_sites) == 4
    np.testing.assert_array_equal(back.imu_R_W, res.imu_R_W)
    gt = cap8.groundtruth
    sites = list(cap8.imu.sites)
    rep = evaluate(gt, back, imu_sites=sites)["imu_offset_deg"]
    assert set(rep) == set(back.imu_sites)
    truth = np.asarray(gt["imu_offsets"])[[sites.index(s) for s in back.imu_sites]]
    for axis, want_tilt in (([1.0, 0, 0], 5.0), ([0, 0, 1.0], 0.0)):
        turn = rotvec_to_matrix(np.radians(5.0) * np.array(axis))
        back.imu_R_W = np.tile(turn @ truth, (T, 1, 1, 1))
        rep = evaluate(gt, back, imu_sites=sites)["imu_offset_deg"]
        for s in back.imu_sites:
            assert rep[s]["total"]["mean"] == pytest.approx(5.0, abs=1e-6)
            assert rep[s]["tilt"]["mean"] == pytest.approx(want_tilt, abs=1e-4)
            assert rep[s]["last_frame_mean"] == pytest.approx(5.0, abs=1e-6)
    assert "IMU offsets against the truth" in format_report(evaluate(gt, back, imu_sites=sites))
    assert "imu_offset_deg" not in evaluate(gt, back)  # without the capture's site order
    hg = Reconstructor(cap8.rig, _config("hg3d"), fps=cap8.fps).run(
        cap8, detections=gt_det, progress=False)
    assert hg.imu_R_W is None and "imu_offset_deg" not in evaluate(gt, hg, imu_sites=sites)
    back.imu_sites = ("l_wrist", "r_wrist", "l_ankle", "l_hand")
    with pytest.raises(InputError, match="not in the capture"):
        evaluate(gt, back, imu_sites=sites)
    res.imu_R_W = res.imu_R_W[:, :3]
    with pytest.raises(InputError, match="'imu_R_W' has shape") as e:
        load_result(save_result(res, tmp_path / "bad_imu.npz"))
    assert "\n" not in str(e.value)
