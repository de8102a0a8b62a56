"""The wrist IMUs over the detector's arm gaps (egovip.fusion.wrist_track)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from egovip.errors import InputError
from egovip.fusion.wrist_track import WristTrackConfig, WristTracker
from egovip.geometry import rotvec_to_matrix

FPS = 30.0
L_UP, L_FORE = 0.30, 0.26
SHOULDER = np.array([[-0.18, 0.0, 1.40], [0.18, 0.0, 1.40]])


@dataclass
class _Mount:
    offset_frac: float = 0.85
    radial_offset_m: float = 0.03
    radial_dir_bone: tuple = (1.0, 0.0, 0.0)


def _rot(theta: float, psi: float) -> np.ndarray:
    """A bone rotation whose +y axis points forward-up by ``theta`` and turned by ``psi``."""
    return rotvec_to_matrix(np.array([0.0, 0.0, psi])) @ rotvec_to_matrix(np.array([theta, 0, 0]))


def _arm(t: float, side: int):
    """A straight punch: the upper arm rises from 60 deg below the horizontal to it, the
    elbow opens from 70 to 5 deg (0.4 s), and back; the other arm mirrored and late."""
    s = 0.5 - 0.5 * math.cos(2 * math.pi * (t / 0.8 + 0.3 * side))
    R_up = _rot(math.radians(-60 + 60 * s), 0.2 * (1 - 2 * side))
    R_fore = _rot(math.radians(-60 + 60 * s + 70 - 65 * s), 0.2 * (1 - 2 * side))
    elbow = SHOULDER[side] + L_UP * R_up[:, 1]
    wrist = elbow + L_FORE * R_fore[:, 1]
    return R_up, R_fore, elbow, wrist


def _sensor(t: float, side: int, mount: _Mount) -> np.ndarray:
    _, R_fore, _, wrist = _arm(t, side)
    rad = np.asarray(mount.radial_dir_bone) * mount.radial_offset_m
    return wrist - (1 - mount.offset_frac) * L_FORE * R_fore[:, 1] + R_fore @ rad


def _acc(t: float, side: int, mount: _Mount) -> np.ndarray:
    h = 1e-3
    return (_sensor(t + h, side, mount) - 2 * _sensor(t, side, mount)
            + _sensor(t - h, side, mount)) / (h * h)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def _run(config: WristTrackConfig, frames: int, seen, elbow_seen=lambda k: False,
         acc_bias=None, net_error_deg: float = 40.0, in_view=None):
    """Feed the punch; the "network" has each upper arm ``net_error_deg`` off (about a fixed
    axis). ``in_view(k, P)``: the cameras' (inside, margin) of the points P in frame k.
    Returns per frame: (upper-arm direction error of the output, of the network, weight) per
    side."""
    acc_bias = np.zeros(3) if acc_bias is None else acc_bias
    mounts = [_Mount(), _Mount(radial_dir_bone=(-1.0, 0.0, 0.0))]
    tr = WristTracker(config, mounts, FPS)
    wrong = rotvec_to_matrix(np.array([math.radians(net_error_deg), 0.0, 0.0]))
    rows = []
    for k in range(frames):
        t = k / FPS
        arms = [_arm(t, s) for s in (0, 1)]
        R_up = np.stack([a[0] for a in arms])
        R_fore = np.stack([a[1] for a in arms])
        wrist = np.stack([a[3] for a in arms])
        a_world = np.stack([_acc(t, s, m) for s, m in enumerate(mounts)]) - acc_bias
        ws = np.array([seen(k)] * 2)
        es = np.array([elbow_seen(k)] * 2)
        net = np.einsum("ij,sjk->sik", wrong, R_up)
        view = None if in_view is None else (lambda P, k=k: in_view(k, P))
        out = tr.step(a_world, R_fore, wrist, ws, es, SHOULDER, np.full(2, L_FORE),
                      np.full(2, L_UP), net, in_view=view)
        rows.append([(_angle_deg(out[s][:, 1], R_up[s][:, 1]),
                      _angle_deg(net[s][:, 1], R_up[s][:, 1]), tr.weight[s]) for s in (0, 1)])
    return np.array(rows)  # (frames, 2, 3)


def _blend_angle(w: float, err_deg: float) -> float:
    """The angle from the truth of normalize((1 - w) d_net + w d_true), d_net err_deg off."""
    e = math.radians(err_deg)
    return math.degrees(math.atan2((1 - w) * math.sin(e), w + (1 - w) * math.cos(e)))


def test_a_gap_is_bridged_by_the_imu_the_upper_arm_turns_to_the_true_elbow():
    """45 seen frames, then a 12-frame gap: the filter's elbow is the true one, so each output
    upper arm is the blend of the network's (40 deg off) and the truth, by its weight."""
    cfg = WristTrackConfig()
    rows = _run(cfg, 57, seen=lambda k: k < 45)
    gap = rows[45:]
    assert np.all(gap[:, :, 2] > 0.1) and np.all(np.diff(gap[:, 0, 2]) < 0)  # fades with time
    for err, net, w in gap.reshape(-1, 3):
        assert net > 35.0
        assert err == pytest.approx(_blend_angle(w, net), abs=0.2)
    assert np.all(rows[:45, :, 2] == 0)  # seen frames: the network's own (the body fit's
    np.testing.assert_array_equal(rows[:45, :, 0], rows[:45, :, 1])  # eq. 14 uses the detections)


def test_the_track_counts_more_where_the_cameras_contradict_the_network_and_not_it():
    """``edge_std_m``: in the gap the tracker asks the cameras about two points, the network's
    wrist (shoulder + its upper arm + the IMU forearm) and the track's. Where the network's is
    in view near the edge and the track's outside, the weight is ``edge_std_m``'s; in every
    other case, and with the option off, it is ``net_std_m``'s."""
    asked = []

    def view(inside, margin):
        def f(k, P):
            asked.append((k, np.array(P)))
            return np.array(inside), np.array(margin, float)
        return f

    base = _run(WristTrackConfig(edge_std_m=0.0), 57, seen=lambda k: k < 45)
    cases = {  # (network's wrist, track's wrist): inside, margin
        "contradicted": ([True, False], [12.0, -np.inf]),
        "network deep in view": ([True, False], [45.0, -np.inf]),
        "track in view too": ([True, True], [12.0, 5.0]),
        "network outside": ([False, False], [-np.inf, -np.inf]),
    }
    rows = {name: _run(WristTrackConfig(edge_std_m=0.3, edge_band_deg=30.0), 57,
                       seen=lambda k: k < 45, in_view=view(*c)) for name, c in cases.items()}
    gap = slice(45, 57)
    for name in ("network deep in view", "track in view too", "network outside"):
        np.testing.assert_allclose(rows[name][gap], base[gap], err_msg=name)
    w_base, w = base[gap, :, 2], rows["contradicted"][gap, :, 2]
    s2 = 0.035 ** 2 * (1 - w_base) / w_base  # the filter's variance, from w = n^2 / (n^2 + s^2)
    np.testing.assert_allclose(w, 0.09 / (0.09 + s2), rtol=1e-9)
    assert np.all(w > w_base + 0.3) and np.all(w > 0.9)
    assert np.all(rows["contradicted"][gap, :, 0] < base[gap, :, 0] - 10)  # nearer the truth
    assert np.all(rows["contradicted"][gap, :, 0] < 4.0)
    np.testing.assert_array_equal(rows["contradicted"][:45], base[:45])  # seen: not asked
    # the points asked about: the network's wrist and the track's (the true one, noise-free)
    wrong = rotvec_to_matrix(np.array([math.radians(40.0), 0.0, 0.0]))
    assert asked and all(k >= 45 for k, _ in asked)
    for k, P in asked[-4:]:
        t = k / FPS
        s = min(range(2), key=lambda s: np.linalg.norm(P[1] - _arm(t, s)[3]))
        R_up, R_fore, _, wrist = _arm(t, s)
        net_wrist = SHOULDER[s] + L_UP * (wrong @ R_up)[:, 1] + L_FORE * R_fore[:, 1]
        np.testing.assert_allclose(P[0], net_wrist, atol=1e-9)
        assert np.linalg.norm(P[1] - wrist) < 0.02


def test_the_bias_state_takes_up_the_gravity_an_orientation_error_leaks():
    """A 5 deg tilt error leaks 0.86 m/s^2; with the bias state the bridged elbow stays
    right, without it (bias prior ~0) the gap drifts."""
    leak = 9.81 * math.sin(math.radians(5.0)) * np.array([1.0, 0.0, 0.0])

    def bridged_error(cfg):
        rows = _run(cfg, 102, seen=lambda k: k < 90, acc_bias=leak, net_error_deg=0.0)
        w = rows[90:, :, 2]
        return rows[90:, :, 0] / np.maximum(w, 1e-9)  # the filter's own elbow error / weight

    with_bias = bridged_error(WristTrackConfig())
    without = bridged_error(WristTrackConfig(bias_std0=1e-6, bias_walk=0.0))
    assert with_bias.max() < 0.6 * without.max()
    assert without.max() > 2.0


def test_the_tracker_keeps_out_of_seen_elbows_short_tracks_and_long_gaps():
    cfg = WristTrackConfig(max_gap=5, min_seen=10)
    # the elbow seen through the gap: the network's arm (eq. 14 has the elbow)
    rows = _run(cfg, 40, seen=lambda k: k < 30, elbow_seen=lambda k: True)
    assert np.all(rows[:, :, 2] == 0)
    np.testing.assert_array_equal(rows[:, :, 0], rows[:, :, 1])
    # too few seen frames before the gap
    rows = _run(cfg, 20, seen=lambda k: k < 8)
    assert np.all(rows[:, :, 2] == 0)
    # the gap outlasts max_gap: bridged for 5 frames, then the track ends, and a new one
    # needs min_seen frames again
    rows = _run(cfg, 60, seen=lambda k: k < 30 or 40 <= k < 45)
    assert np.all(rows[30:35, :, 2] > 0) and np.all(rows[35:, :, 2] == 0)


def test_a_nan_acceleration_ends_the_track_and_returns_the_network_arm():
    mounts = [_Mount(), _Mount()]
    tr = WristTracker(WristTrackConfig(min_seen=1), mounts, FPS)
    R = np.stack([np.eye(3)] * 2)
    wrist = SHOULDER - [0, 0, 0.5]
    L = np.full(2, 0.25)
    for _ in range(3):
        tr.step(np.zeros((2, 3)), R, wrist, np.ones(2, bool), np.zeros(2, bool), SHOULDER, L, L, R)
    acc = np.zeros((2, 3))
    acc[0] = np.nan
    out = tr.step(acc, R, wrist, np.zeros(2, bool), np.zeros(2, bool), SHOULDER, L, L, R)
    np.testing.assert_array_equal(out[0], R[0])
    assert tr.weight[0] == 0 and tr.weight[1] > 0
    tr.reset()
    out = tr.step(np.zeros((2, 3)), R, wrist, np.zeros(2, bool), np.zeros(2, bool), SHOULDER,
                  L, L, R)
    np.testing.assert_array_equal(out, R)  # reset() forgot both tracks


@pytest.mark.parametrize("kw", [{"meas_std_m": 0.0}, {"net_std_m": -1.0},
                                {"acc_std_frac": float("nan")}, {"max_gap": 0},
                                {"min_seen": True}, {"bias_walk": -0.1},
                                {"edge_std_m": -0.1}, {"edge_band_deg": float("inf")}])
def test_bad_settings_are_refused_in_one_line(kw):
    with pytest.raises(InputError, match="WristTrackConfig"):
        WristTrackConfig(**kw)


def test_the_tracker_needs_two_wrist_mounts():
    with pytest.raises(InputError, match="two wrist sensors"):
        WristTracker(WristTrackConfig(), [_Mount()], FPS)


def test_the_tracker_reports_its_sensor_estimate_and_std_where_it_acts():
    """``sigma`` and ``sensor_pos`` are set exactly where ``weight`` > 0; on the noise-free
    punch the tracked sensor stays within the std it reports (and within 2 cm)."""
    mounts = [_Mount(), _Mount(radial_dir_bone=(-1.0, 0.0, 0.0))]
    tr = WristTracker(WristTrackConfig(), mounts, FPS)
    acted = 0
    for k in range(57):
        t = k / FPS
        arms = [_arm(t, s) for s in (0, 1)]
        R_up = np.stack([a[0] for a in arms])
        tr.step(np.stack([_acc(t, s, m) for s, m in enumerate(mounts)]),
                np.stack([a[1] for a in arms]), np.stack([a[3] for a in arms]),
                np.array([k < 45] * 2), np.zeros(2, bool), SHOULDER, np.full(2, L_FORE),
                np.full(2, L_UP), R_up)
        for s in (0, 1):
            assert ((tr.sigma[s] is None) == (tr.weight[s] == 0) == (tr.sensor_pos[s] is None)
                    == (tr.reach_m[s] is None))
            assert not tr.edge[s]  # no cameras given
            if tr.sigma[s] is not None:
                acted += 1
                assert abs(tr.reach_m[s]) < 0.02  # the track's elbow fits the arm
                err = np.linalg.norm(np.asarray(tr.sensor_pos[s]) - _sensor(t, s, mounts[s]))
                assert err < min(2 * tr.sigma[s], 0.02), (k, s, err, tr.sigma[s])
    assert acted == 24  # both arms, all 12 gap frames


def test_the_scalar_turn_equals_geometry_rotation_between():
    """``turn_toward`` is ``geometry.rotation_between(d0, d1) @ R`` written in scalars."""
    from egovip.fusion.wrist_track import turn_toward
    from egovip.geometry import rotation_between

    rng = np.random.default_rng(3)
    for _ in range(50):
        R = rotvec_to_matrix(rng.normal(size=3))
        d0, d1 = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        got = np.array(turn_toward(R.tolist(), d0.tolist(), d1.tolist()))
        np.testing.assert_allclose(got, rotation_between(d0, d1) @ R, atol=1e-12)
        np.testing.assert_allclose(got @ R.T @ d0, d1, atol=1e-12)  # the turn takes d0 to d1
