"""ArmOutOfView: undetected arms estimated at the edge of the cameras' view are raised out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egovip import geometry as geo
from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.fusion.body_fit import BodyState
from egovip.fusion.out_of_view import ArmOutOfView, OutOfViewConfig
from egovip.rig.headset import default_rig

T_HEAD = geo.make_T(np.eye(3), np.array([0.0, 0.0, 1.6]))
L_UPPER, L_FORE = 0.28, 0.25


def _state(d_upper_l, d_fore_l=(-1.0, 0.0, -0.2)) -> BodyState:
    """A body under the headset (head frame = world axes): shoulders 20 cm below the eyes;
    the left arm along ``d_upper_l`` then ``d_fore_l``, the right arm hanging down."""
    J = np.full((sk.K, 3), np.nan)
    J[sk.J["neck"]] = (0.0, -0.05, 1.45)
    J[sk.J["l_shoulder"]] = (-0.18, -0.05, 1.40)
    J[sk.J["r_shoulder"]] = (0.18, -0.05, 1.40)
    J[sk.J["l_hip"]], J[sk.J["r_hip"]] = (-0.1, -0.05, 0.95), (0.1, -0.05, 0.95)
    up_l, fo_l = geo.normalize(np.array(d_upper_l, float)), geo.normalize(np.array(d_fore_l, float))
    J[sk.J["l_elbow"]] = J[sk.J["l_shoulder"]] + L_UPPER * up_l
    J[sk.J["l_wrist"]] = J[sk.J["l_elbow"]] + L_FORE * fo_l
    down = np.array([0.0, 0.0, -1.0])
    J[sk.J["r_elbow"]] = J[sk.J["r_shoulder"]] + L_UPPER * down
    J[sk.J["r_wrist"]] = J[sk.J["r_elbow"]] + L_FORE * down
    for n in ("l_knee", "r_knee", "l_ankle", "r_ankle"):
        J[sk.J[n]] = J[sk.J[n.replace("knee", "hip").replace("ankle", "hip")]] + (0, 0, -0.4)
    bone_rot = np.tile(np.eye(3), (8, 1, 1))
    e_y = np.array([0.0, 1.0, 0.0])
    bone_rot[sk.LIMB_BONES.index("l_upper_arm")] = geo.rotation_between(e_y, up_l)
    bone_rot[sk.LIMB_BONES.index("r_upper_arm")] = geo.rotation_between(e_y, down)
    bone_rot_all = np.tile(np.eye(3), (16, 1, 1))
    bone_rot_all[sk.LIMB_BONE_IDX] = bone_rot
    observed = np.zeros(sk.K, bool)
    observed[[sk.J[n] for n in sk.TORSO_JOINTS]] = True
    return BodyState(joints_world=J, bone_rot=bone_rot, bone_rot_all=bone_rot_all,
                     valid=np.ones(sk.K, bool), observed=observed, bone_valid=np.ones(8, bool),
                     corrected=np.zeros(8, bool), root_pos=J[[7, 8]].mean(0),
                     root_rot=np.eye(3), bone_lengths=sk.DEFAULT_BONE_LENGTHS.copy())


def _margins(cams, P):
    """Largest ``half_fov - angle`` (deg) over the views that hold each point; -inf: none."""
    out = np.full(len(P), -np.inf)
    for c in cams:
        T = T_HEAD @ c.T_head_cam
        p = (P - T[:3, 3]) @ T[:3, :3]
        m = np.degrees(c.half_fov - c.angle_from_axis(p))
        out = np.where(c.in_fov(p), np.maximum(out, m), out)
    return out


def test_an_arm_at_the_edge_of_the_view_is_raised_just_out_of_it():
    cams = default_rig().cameras
    st = _state((-1.0, 0.0, 0.6))  # raised sideways, the forearm out and a little down
    s, e, w = sk.J["l_shoulder"], sk.J["l_elbow"], sk.J["l_wrist"]
    before = st.joints_world.copy()
    m0 = _margins(cams, before[[e, w]])
    assert np.isfinite(m0).any() and m0.max() < 20.0  # the case: inside, near the edge
    oov = ArmOutOfView(OutOfViewConfig(), cams)
    oov.step(st, T_HEAD)
    J = st.joints_world
    # both joints now outside both views, the shoulder where it was, lengths and forearm kept
    assert np.all(_margins(cams, J[[e, w]]) == -np.inf)
    assert np.allclose(J[s], before[s])
    assert np.isclose(np.linalg.norm(J[e] - J[s]), L_UPPER)
    assert np.allclose(J[w] - J[e], before[w] - before[e])
    # the turn raises the arm in its vertical plane, by the smallest whole degree that works
    turn = oov.turn_deg[0]
    assert 1.0 <= turn <= 60.0 and oov.turn_deg[1] == 0.0
    u0, u1 = before[e] - before[s], J[e] - J[s]
    assert J[e, 2] > before[e, 2]
    assert abs(np.dot(np.cross(u0, [0, 0, 1.0]), u1)) < 1e-9  # stays in the vertical plane
    assert math.isclose(math.degrees(geo.angle_between(u0, u1)), turn, abs_tol=1e-6)
    R_less = geo.axis_angle(geo.normalize(np.cross(u0, [0, 0, 1.0])), math.radians(turn - 1))
    e_less = before[s] + R_less @ u0
    assert np.isfinite(_margins(cams, np.stack([e_less, e_less + before[w] - before[e]]))).any()
    # the upper arm's rotation turned with it; the right arm (hanging, deep in view) did not move
    ua = sk.LIMB_BONES.index("l_upper_arm")
    assert np.allclose(st.bone_rot[ua][:, 1], geo.normalize(u1))
    assert np.allclose(st.bone_rot_all[sk.LIMB_BONE_IDX[ua]], st.bone_rot[ua])
    r = [sk.J[n] for n in ("r_elbow", "r_wrist")]
    assert np.allclose(J[r], before[r])
    assert _margins(cams, before[r]).min() > 20.0


def test_arms_seen_deep_in_view_or_switched_off_are_left_alone():
    cams = default_rig().cameras
    e = sk.J["l_elbow"]
    for setup in ("observed", "off", "deep", "outside"):
        st = (_state((-0.5, 0.0, 1.0), (0.0, 0.0, 1.0)) if setup == "outside" else
              _state((-0.2, 0.3, -1.0)) if setup == "deep" else _state((-1.0, 0.0, 0.6)))
        m = _margins(cams, st.joints_world[[e, sk.J["l_wrist"]]])
        assert (m == -np.inf).all() if setup == "outside" else (
            m.max() > 20.0 if setup == "deep" else 0 < m.max() < 20.0), setup
        if setup == "observed":
            st.observed[e] = True  # the detector has the elbow: the arm is in view
        before = st.joints_world.copy()
        R_before = st.bone_rot.copy()
        band = 0.0 if setup == "off" else 20.0
        oov = ArmOutOfView(OutOfViewConfig(edge_band_deg=band), cams)
        oov.step(st, T_HEAD)
        assert np.array_equal(st.joints_world, before, equal_nan=True), setup
        assert np.array_equal(st.bone_rot, R_before) and not oov.turn_deg.any(), setup
    # a non-finite headset pose changes nothing
    st = _state((-1.0, 0.0, 0.6))
    before = st.joints_world.copy()
    ArmOutOfView(OutOfViewConfig(), cams).step(st, np.full((4, 4), np.nan))
    assert np.array_equal(st.joints_world, before, equal_nan=True)


def test_config_is_checked_in_one_line():
    for kw in ({"edge_band_deg": -1.0}, {"edge_band_deg": float("nan")}, {"max_turn_deg": 0},
               {"step_deg": 0.0}, {"step_deg": 90.0}, {"edge_band_deg": True}):
        with pytest.raises(InputError, match="OutOfViewConfig"):
            OutOfViewConfig(**kw)
    assert not OutOfViewConfig(edge_band_deg=0).enabled and OutOfViewConfig().enabled
    with pytest.raises(InputError, match="camera"):
        ArmOutOfView(OutOfViewConfig(), [])


def test_the_view_test_is_the_cameras_in_fov_with_and_without_a_cropped_image():
    """The fast path (angle alone where the half-angle circle lies in the image) and the
    projected one give FisheyeCamera.in_fov exactly, and the margin where inside."""
    cams = default_rig().cameras
    d = cams[0].to_dict()
    d["intrinsics"] = {**d["intrinsics"], "fx": 180.0, "fy": 180.0}  # the circle overflows
    cropped = type(cams[0]).from_dict(d)
    rng = np.random.default_rng(3)
    P = T_HEAD[:3, 3] + rng.normal(size=(4000, 3)) * 0.6
    for cam_set, fast in (((cams[0], cams[1]), [True, True]), ((cropped,), [False])):
        oov = ArmOutOfView(OutOfViewConfig(), cam_set)
        assert oov._angle_only == fast
        inside, margin = oov.in_view([T_HEAD @ c.T_head_cam for c in cam_set], P)
        want = np.zeros(len(P), bool)
        for c in cam_set:
            T = T_HEAD @ c.T_head_cam
            want |= c.in_fov((P - T[:3, 3]) @ T[:3, :3])
        assert np.array_equal(inside, want) and 0.2 < want.mean() < 0.95
        assert np.isfinite(margin[inside]).all() and (margin[~inside] == -np.inf).all()


def test_eval_reports_the_arms_the_step_raised():
    """``egovip eval``'s out-of-view line: the share of arm-frames raised, their mean turn, the
    elbow and wrist errors there and elsewhere, and how many of them were outside in truth."""
    from egovip.evaluate import FrameErrors, format_report, summarize

    T = 10
    pos = np.full((T, sk.K), 2.0)
    cls = np.zeros((T, sk.K), int)
    raise_deg = np.zeros((T, 2))
    raise_deg[[2, 3], 0] = (10.0, 20.0)  # the left arm raised in frames 2 and 3
    e, w = sk.J["l_elbow"], sk.J["l_wrist"]
    pos[2, e], pos[2, w], pos[3, e], pos[3, w] = 4.0, 6.0, 8.0, 10.0
    cls[2, [e, w]] = 2
    cls[3, e] = 2
    err = FrameErrors(position_cm=pos, joint_class=cls, orientation_deg=np.zeros((T, 8)),
                      bone_class=np.zeros((T, 8), int), jerk_est=np.zeros(T - 3),
                      jerk_gt=np.zeros(T - 3), latency_ms=np.full(T, 1.0), stage_ms={},
                      arm_raise_deg=raise_deg)
    rep = summarize(err)["arm_out_of_view"]
    assert rep["arm_frames_fraction"] == pytest.approx(2 / 20)
    assert rep["mean_turn_deg"] == pytest.approx(15.0)
    assert rep["arm_joints_cm_raised"]["mean"] == pytest.approx(7.0)
    assert rep["arm_joints_cm_raised"]["count"] == 4
    assert rep["arm_joints_cm_other"]["mean"] == pytest.approx(2.0)
    assert rep["raised_joints_outside_fraction"] == pytest.approx(3 / 4)
    assert "out-of-view step raised an arm in 10.0 %" in format_report(summarize(err))
    # a result without the array (older files, other methods) has no such entry
    err.arm_raise_deg = None
    assert "arm_out_of_view" not in summarize(err)
