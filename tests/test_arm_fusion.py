"""Seen arms fused with the forearm IMU (egovip.fusion.arm_fusion)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egovip.errors import InputError
from egovip.fusion.arm_fusion import ArmFusionConfig, fuse_seen_arm
from egovip.geometry import rotvec_to_matrix

L_UP, L_FORE = 0.30, 0.26
SHOULDER = np.array([0.18, 0.0, 1.40])


def _arm(up_rotvec=(0.3, 0.1, 0.2), fore_rotvec=(1.1, 0.0, 0.3)):
    """True upper-arm rotation, forearm direction, elbow and wrist."""
    R_up = rotvec_to_matrix(np.array(up_rotvec, float))
    d_fore = rotvec_to_matrix(np.array(fore_rotvec, float))[:, 1]
    elbow = SHOULDER + L_UP * R_up[:, 1]
    return R_up, d_fore, elbow, elbow + L_FORE * d_fore


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_exact_inputs_are_left_where_they_are():
    cfg = ArmFusionConfig()
    R_up, d, e, w = _arm()
    for seen in (True, False):
        e2, w2, U = fuse_seen_arm(cfg, SHOULDER, e, w, seen, R_up, d, L_UP, L_FORE)
        np.testing.assert_allclose(e2, e, atol=1e-12)
        np.testing.assert_allclose(w2, w, atol=1e-12)
        np.testing.assert_allclose(U, R_up, atol=1e-12)


def test_both_seen_is_the_least_squares_solution():
    """Against the weighted least squares solved as a whitened linear system (an oracle)."""
    cfg = ArmFusionConfig()
    rng = np.random.default_rng(0)
    a, b, c = cfg.seen_elbow_std_m, cfg.seen_wrist_std_m, cfg.forearm_std(40)
    for _ in range(5):
        R_up, d, e, w = _arm(rng.normal(0, 0.5, 3), rng.normal(0, 1.0, 3))
        e_obs, w_obs = e + rng.normal(0, 0.02, 3), w + rng.normal(0, 0.02, 3)
        got_e, got_w, U = fuse_seen_arm(cfg, SHOULDER, e_obs, w_obs, True, R_up, d, L_UP, L_FORE,
                                        calib_samples=40)
        # unknowns x = (e', w'); rows: (e' - e)/a, (w' - w)/b, (w' - e' - l d)/c per axis
        I, Z = np.eye(3), np.zeros((3, 3))
        A = np.block([[I / a, Z], [Z, I / b], [-I / c, I / c]])
        y = np.concatenate([e_obs / a, w_obs / b, L_FORE * d / c])
        x = np.linalg.lstsq(A, y, rcond=None)[0]
        np.testing.assert_allclose(got_e, x[:3], atol=1e-12)
        np.testing.assert_allclose(got_w, x[3:], atol=1e-12)
        np.testing.assert_allclose(U, R_up)  # a seen elbow moves itself, not the upper arm


def test_fused_errors_have_the_predicted_std():
    """Gaussian errors of exactly the configured stds: the fused elbow's and wrist's per-axis
    std is ``sqrt(s_e^2 (s_w^2 + s_f^2) / S)`` and ``sqrt(s_w^2 (s_e^2 + s_f^2) / S)``, below
    the inputs' own (measured over 20,000 draws, within 3 %)."""
    cfg = ArmFusionConfig(gate_chi2=1e6)  # no gate: a Gaussian's tails are not outliers
    n_calib = 60
    a, b, c = cfg.seen_elbow_std_m, cfg.seen_wrist_std_m, cfg.forearm_std(n_calib)
    S = a * a + b * b + c * c
    rng = np.random.default_rng(1)
    R_up, d, e, w = _arm()
    n = 20000
    de, dw = rng.normal(0, a, (n, 3)), rng.normal(0, b, (n, 3))
    f_err = rng.normal(0, c, (n, 3))
    out_e, out_w = [], []
    for k in range(n):
        f = L_FORE * d + f_err[k]
        l_meas = float(np.linalg.norm(f))
        e2, w2, _ = fuse_seen_arm(cfg, SHOULDER, e + de[k], w + dw[k], True, R_up, f / l_meas,
                                  L_UP, l_meas, calib_samples=n_calib)
        out_e.append(e2)
        out_w.append(w2)
    std_e = np.sqrt(np.mean((np.array(out_e) - e) ** 2))
    std_w = np.sqrt(np.mean((np.array(out_w) - w) ** 2))
    assert std_e == pytest.approx(math.sqrt(a * a * (b * b + c * c) / S), rel=0.03)
    assert std_w == pytest.approx(math.sqrt(b * b * (a * a + c * c) / S), rel=0.03)
    assert std_e < 0.8 * a and std_w < 0.8 * b


def test_a_lone_wrist_turns_the_network_upper_arm_toward_the_true_elbow():
    """The elbow unseen, the network's upper arm 10 degrees off, the wrist and the IMU exact:
    the upper arm turns about the shoulder by the elbow's share of the disagreement (the
    elbow stays an upper arm's length away), and the wrist moves by its own share."""
    cfg = ArmFusionConfig()
    ce, cw = cfg.shares(elbow_seen=False)
    R_up, d, _, w = _arm()
    axis = np.cross(R_up[:, 1], [0.0, 0.0, 1.0])
    R_net = rotvec_to_matrix(math.radians(10.0) * axis / np.linalg.norm(axis)) @ R_up
    e_net = SHOULDER + L_UP * R_net[:, 1]
    e2, w2, U = fuse_seen_arm(cfg, SHOULDER, np.full(3, np.nan), w, False, R_net, d, L_UP, L_FORE)
    U = np.asarray(U)
    np.testing.assert_allclose(U @ U.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(U) == pytest.approx(1.0)
    assert np.linalg.norm(np.asarray(e2) - SHOULDER) == pytest.approx(L_UP)
    np.testing.assert_allclose(e2, SHOULDER + L_UP * U[:, 1], atol=1e-12)
    before = _angle_deg(R_net[:, 1], R_up[:, 1])
    after = _angle_deg(U[:, 1], R_up[:, 1])
    assert before == pytest.approx(10.0)
    # small angles: the elbow moves ce of the chord, so the arm closes about ce of the angle
    assert after == pytest.approx((1 - ce) * before, abs=0.15)
    r = w - e_net - L_FORE * d
    np.testing.assert_allclose(w2, w - cw * r, atol=1e-12)
    assert cw < ce < 0.6  # the measured stds: the network elbow is the worst estimate


def test_shares_follow_the_stds_and_the_calibration():
    cfg = ArmFusionConfig(seen_elbow_std_m=0.03, seen_wrist_std_m=0.01, forearm_std_inf_m=0.01,
                          forearm_std0_m=0.05, forearm_tau=10.0)
    ce, cw = cfg.shares(elbow_seen=True)  # converged: s_f = forearm_std_inf_m
    assert ce == pytest.approx(9 / 11) and cw == pytest.approx(1 / 11)
    assert cfg.forearm_std(0) == pytest.approx(0.05)
    assert cfg.forearm_std(10) == pytest.approx(0.01 + 0.04 / math.e)
    stds = [cfg.forearm_std(n) for n in range(0, 200, 5)]
    assert np.all(np.diff(stds) < 0) and stds[-1] == pytest.approx(0.01)
    # an unconverged calibration counts for less: the joints take a smaller share of r
    assert sum(cfg.shares(True, calib_samples=0)) < sum(cfg.shares(True, calib_samples=100))


def test_a_disagreement_beyond_the_stds_moves_nothing():
    """An IMU forearm 40 degrees off (a calibration far from its prior, or a wrong detection):
    18 cm from the seen one, past the chi-square gate in either case at any calibration
    state; 6 degrees off is fused."""
    cfg = ArmFusionConfig()
    R_up, d, e, w = _arm()
    axis = np.cross(d, [0.0, 0.0, 1.0])
    d_off = rotvec_to_matrix(math.radians(40.0) * axis / np.linalg.norm(axis)) @ d
    for n in (0, 1000):
        for seen in (True, False):
            e2, w2, U = fuse_seen_arm(cfg, SHOULDER, e, w, seen, R_up, d_off, L_UP, L_FORE, n)
            np.testing.assert_allclose(w2, w)
            np.testing.assert_allclose(U, R_up)
            if seen:
                np.testing.assert_allclose(e2, e)
    d_near = rotvec_to_matrix(math.radians(6.0) * axis / np.linalg.norm(axis)) @ d
    _, w2, _ = fuse_seen_arm(cfg, SHOULDER, e, w, True, R_up, d_near, L_UP, L_FORE, 0)
    assert np.linalg.norm(np.asarray(w2) - w) > 0.005


@pytest.mark.parametrize("kw", [{"seen_elbow_std_m": 0.0}, {"lone_wrist_std_m": -0.01},
                                {"net_elbow_std_m": float("nan")}, {"forearm_std0_m": True},
                                {"forearm_tau": 0}, {"gate_chi2": -1.0}])
def test_bad_settings_are_refused_in_one_line(kw):
    with pytest.raises(InputError, match="ArmFusionConfig") as e:
        ArmFusionConfig(**kw)
    assert "\n" not in str(e.value)
