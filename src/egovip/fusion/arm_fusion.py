"""Seen arms fused with the forearm IMU (egovip addition; docs/pipeline.md).

Paper 4.6 keeps every joint the multi-view step (4.3) has and fills in the rest by forward
kinematics; eq. 14 turns a seen bone toward its visual direction, but leaves the joints where
the detector put them. Where the wrist is seen, that throws away one measurement: the
forearm's calibrated IMU (eq. 8) says which way the forearm points, and the bone-length
estimate how long it is. Two estimates of one vector, the detections' ``w - e`` (elbow ``e``,
wrist ``w``) and the IMU's ``l_f d_f``, disagree by

    r = (w - e) - l_f d_f.

With independent isotropic errors of std ``s_e``, ``s_w`` (the two joints) and ``s_f`` (the
IMU's forearm vector), the least-squares positions

    argmin |e' - e|^2 / s_e^2 + |w' - w|^2 / s_w^2 + |w' - e' - l_f d_f|^2 / s_f^2

are, with ``S = s_e^2 + s_w^2 + s_f^2``,

    e' = e + (s_e^2 / S) r,        w' = w - (s_w^2 / S) r,

so the disagreement shrinks to ``(s_f^2 / S) r``, each joint taking the share of it that its own
variance bears. ``s_f`` falls as the sensor's calibration (4.4) takes visual pairs: before the
first one its ``R^W`` is the prior and the gravity pair. A disagreement beyond the stds
(``|r|^2 / S`` over a chi-square bound) leaves both as they are. Two cases, each with the
stds measured on the validation captures (``benchmarks/arm_fusion_stats.py``):

* **elbow and wrist seen**: ``e`` and ``w`` are the multi-view joints;
* **wrist seen, elbow not**: ``e`` is the elbow forward kinematics puts at the end of the
  orientation network's upper arm (4.5), a worse estimate (larger ``s_e``); its share of the
  correction turns the upper arm (the smallest rotation about the shoulder) instead of
  moving a joint.

A seen elbow without its wrist has no second estimate (the wrist is forward kinematics from
it), and an arm with neither is the wrist tracker's (``fusion.wrist_track``).

Everything is in Python floats: on two 3-vectors numpy's per-call overhead would cost several
times the arithmetic (as in ``fusion.wrist_track``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from egovip.errors import InputError
from egovip.fusion.wrist_track import turn_toward


@dataclass
class ArmFusionConfig:
    """:func:`fuse_seen_arm`'s stds (m per axis; ``ReconstructorConfig.arm_fusion``,
    ``ours``). Measured on the validation captures with the fusion off, as the per-axis RMS
    error of each estimate over the arm-frames of its case (``benchmarks/arm_fusion_stats.py
    build/compare_val``; docs/pipeline.md)."""

    enabled: bool = True
    """False: the seen joints as the multi-view step gives them (the paper)."""
    seen_elbow_std_m: float = 0.020
    """A seen elbow's error, when its wrist is seen too (2.02 cm)."""
    seen_wrist_std_m: float = 0.019
    """A seen wrist's error, when its elbow is seen too (1.88 cm)."""
    net_elbow_std_m: float = 0.031
    """The forward-kinematics elbow (the network's upper arm) when only the wrist is seen
    (3.09 cm)."""
    lone_wrist_std_m: float = 0.026
    """A seen wrist's error when its elbow is not seen (2.62 cm)."""
    forearm_std0_m: float = 0.025
    """The IMU's forearm vector ``l_f d_f`` against the true one before the sensor's
    calibration (4.4) has a visual pair: its ``R^W`` is the prior and the gravity pair
    (2.54 cm over 175 arm-frames). With ``n`` pairs taken the std is
    ``forearm_std_inf_m + (forearm_std0_m - forearm_std_inf_m) exp(-n / forearm_tau)``."""
    forearm_std_inf_m: float = 0.006
    """... and once it has converged (0.68 cm with 60 pairs or more)."""
    forearm_tau: float = 30.0
    """... and how fast it gets there, in visual pairs (the measured 2.3 / 2.0 / 1.5 / 1.1 cm
    with 1-4 / 5-14 / 15-29 / 30-59 pairs; the model gives 2.4 / 2.0 / 1.5 / 1.0)."""
    gate_chi2: float = 11.34
    """No fusion where the disagreement is beyond what the stds allow,
    ``|r|^2 / S > gate_chi2`` (the 99 % point of chi-square with 3 degrees of freedom): one of
    the estimates is an outlier (a wrong detection, a calibration far from its prior)."""

    def __post_init__(self) -> None:
        for name in ("seen_elbow_std_m", "seen_wrist_std_m", "net_elbow_std_m",
                     "lone_wrist_std_m", "forearm_std0_m", "forearm_std_inf_m", "forearm_tau",
                     "gate_chi2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)
                                           and v > 0):
                raise InputError(f"ArmFusionConfig.{name}", f"must be a positive number, got {v!r}")

    def forearm_std(self, calib_samples: int) -> float:
        """The IMU forearm vector's std (m per axis) after ``calib_samples`` visual pairs."""
        lo, hi = self.forearm_std_inf_m, self.forearm_std0_m
        return lo + (hi - lo) * math.exp(-max(calib_samples, 0) / self.forearm_tau)

    def variances(self, elbow_seen: bool, calib_samples: int) -> tuple[float, float, float]:
        """``(s_e^2, s_w^2, s_f^2)`` for the case and the calibration's state."""
        a, b = ((self.seen_elbow_std_m, self.seen_wrist_std_m) if elbow_seen
                else (self.net_elbow_std_m, self.lone_wrist_std_m))
        c = self.forearm_std(calib_samples)
        return a * a, b * b, c * c

    def shares(self, elbow_seen: bool, calib_samples: int = 10**9) -> tuple[float, float]:
        """``(s_e^2 / S, s_w^2 / S)``: the elbow's and the wrist's shares of ``r`` (default:
        a converged calibration)."""
        a2, b2, c2 = self.variances(elbow_seen, calib_samples)
        S = a2 + b2 + c2
        return a2 / S, b2 / S


def fuse_seen_arm(config: ArmFusionConfig, shoulder, elbow, wrist, elbow_seen: bool,
                  R_upper, d_forearm, l_upper: float, l_forearm: float,
                  calib_samples: int = 10**9):
    """One arm whose wrist is seen: the least-squares elbow and wrist of the module docstring.

    Args:
        config: the stds.
        shoulder, elbow, wrist: (3,) world positions; ``elbow`` is used only if ``elbow_seen``.
        elbow_seen: whether the multi-view step has the elbow.
        R_upper: (3, 3) the upper arm's rotation (the orientation network's); its y column is
            the bone direction.
        d_forearm: (3,) the forearm's unit IMU direction (eq. 8).
        l_upper, l_forearm: the bone lengths (m).
        calib_samples: the visual pairs the wrist sensor's calibration has taken (for the
            forearm's std; default: converged).

    Returns:
        ``(elbow, wrist, R_upper)``: 3-lists and a 3 x 3 nested list. With ``elbow_seen`` the
        elbow is the moved seen joint and ``R_upper`` comes back unchanged; without it, the
        elbow is the end of the turned upper arm (``l_upper`` from the shoulder). Beyond
        ``gate_chi2`` the inputs come back as they were (the elbow of the upper arm given).
    """
    s = [float(v) for v in shoulder]
    w = [float(v) for v in wrist]
    d = [float(v) for v in d_forearm]
    U = [[float(v) for v in row] for row in R_upper]
    if elbow_seen:
        e = [float(v) for v in elbow]
    else:
        e = [s[k] + l_upper * U[k][1] for k in range(3)]
    r = [w[k] - e[k] - l_forearm * d[k] for k in range(3)]
    a2, b2, c2 = config.variances(elbow_seen, calib_samples)
    S = a2 + b2 + c2
    if (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) > config.gate_chi2 * S:
        return e, w, U
    ce, cw = a2 / S, b2 / S
    w_new = [w[k] - cw * r[k] for k in range(3)]
    e_new = [e[k] + ce * r[k] for k in range(3)]
    if elbow_seen:
        return e_new, w_new, U
    u0 = [U[k][1] for k in range(3)]
    v = [e_new[k] - s[k] for k in range(3)]
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n < 1e-9:
        return e, w_new, U
    U = turn_toward(U, u0, [c / n for c in v])
    return [s[k] + l_upper * U[k][1] for k in range(3)], w_new, U
