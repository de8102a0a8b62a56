"""Visual-inertial wrist tracking over detector gaps (egovip addition; docs/pipeline.md).

When the detector loses an arm (it left the field of view, or the detector missed it), the
orientation network of paper 4.5 guesses the upper arm from the last 20 frames of IMU data.
It guesses badly for fast arm extensions: a straight punch leaves the view with the elbow
opening from 60 to 4 degrees while the network keeps it near 50 (docs/results.md). For a
short gap the wrist IMU knows better. Its specific force, turned to the world by the
calibrated sensor orientation (eq. 8, ``R^W R^I``) with gravity added back, is the sensor's
acceleration; a filter that tracked the wrist while the cameras saw it knows where the wrist
was and how fast it moved. Integrated over a few frames, that places the wrist, and with the
forearm's IMU direction and length, the elbow.

Per wrist, :class:`WristTracker` runs a Kalman filter with the state (position, velocity,
acceleration bias) of the IMU in the world frame:

* **predict** (every frame; a0, a1 the accelerations of the previous and this frame, linear
  in between, dt = 1 / fps)::

      p += v dt + (a0 / 3 + a1 / 6) dt^2 + b dt^2 / 2
      v += (a0 + a1) / 2 dt + b dt
      b += random walk (``bias_walk``)

  with white acceleration noise of std ``max(acc_std_min, acc_std_frac |a1|)``: the error of
  the world acceleration grows with the acceleration itself (the sensor's orientation error
  and the 0.3 s smoothing of a real accelerometer's band both scale with it). The bias state
  takes up the gravity that an orientation error of a few degrees leaks (9.81 sin 5 deg =
  0.86 m/s^2), which the frames with a seen wrist make observable.
* **update** (frames where the multi-view step has the wrist): the sensor position is the
  wrist plus the mount's lever arm, ``- (1 - offset_frac) l_f d_f + R_forearm r``
  (``ImuMount``), with isotropic noise ``meas_std_m``.

The three axes share one 3 x 3 covariance (F, H, Q and R are the same for every axis), so a
step is a handful of 3 x 3 products.

In a gap (the wrist not seen, its elbow not seen, at most ``max_gap`` frames, after at least
``min_seen`` seen frames) the wrist estimate is ``p - lever``, the elbow ``l_f`` behind it
along the forearm's IMU direction, and the network's upper arm is turned toward that elbow
(the smallest rotation) by the share ``w = s_net^2 / (s_net^2 + s^2)``, ``s`` the filter's
position std and ``s_net`` = ``net_std_m``: the longer the gap and the faster the arm, the
less it counts. A gap longer than ``max_gap`` ends the track; it restarts at the next seen
wrist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from egovip.errors import InputError

#: Unit direction of a bone in its own frame (skeleton space: +y toward the tip).
_BONE_AXIS = np.array([0.0, 1.0, 0.0])


@dataclass
class WristTrackConfig:
    """:class:`WristTracker`'s settings (``ReconstructorConfig.wrist_track``; ``ours``).

    The defaults were chosen on the validation captures (docs/results.md)."""

    enabled: bool = True
    """False: the orientation network's upper arms as they are (the paper)."""
    meas_std_m: float = 0.06
    """Std of a seen wrist's position (the multi-view step's wrists are 2-7 cm off)."""
    acc_std_min: float = 1.0
    """Floor of the white acceleration noise std (m/s^2)."""
    acc_std_frac: float = 0.1
    """The acceleration noise std as a share of the measured acceleration's norm."""
    bias_std0: float = 1.0
    """Prior std of the acceleration bias (m/s^2) when a track starts."""
    bias_walk: float = 0.1
    """Random walk of the bias (m/s^2 per sqrt(s))."""
    vel_std0: float = 1.0
    """Prior std of the velocity (m/s) when a track starts."""
    net_std_m: float = 0.035
    """The weight of the network's own elbow: ``w = s_net^2 / (s_net^2 + s^2)``."""
    max_gap: int = 20
    """Frames a gap may last before the track ends."""
    min_seen: int = 5
    """Seen frames a track needs before it may place an arm."""

    def __post_init__(self) -> None:
        for name in ("meas_std_m", "acc_std_min", "bias_std0", "vel_std0", "net_std_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(f"WristTrackConfig.{name}", f"must be a positive number, got {v!r}")
        for name in ("acc_std_frac", "bias_walk"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise InputError(f"WristTrackConfig.{name}", f"must be a number >= 0, got {v!r}")
        for name in ("max_gap", "min_seen"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"WristTrackConfig.{name}", f"must be an integer >= 1, got {v!r}")


def _turn_toward(R: np.ndarray, d_from: np.ndarray, d_to: np.ndarray) -> np.ndarray:
    """``R`` turned by the smallest rotation taking the unit ``d_from`` to the unit ``d_to``."""
    axis = np.cross(d_from, d_to)
    s = float(np.linalg.norm(axis))
    c = float(d_from @ d_to)
    if s < 1e-9:
        return R  # parallel (antiparallel cannot come from a blend with w < 1)
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    turn = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    return turn @ R


class WristTracker:
    """The two wrists' filters of :class:`WristTrackConfig` (``reset()``, ``step()``).

    Args:
        config: the settings.
        mounts: the two wrist sensors' ``ImuMount`` (l, r): their lever arm.
        fps: frame rate.
    """

    def __init__(self, config: WristTrackConfig, mounts, fps: float) -> None:
        if len(mounts) != 2:
            raise InputError("WristTracker mounts", f"needs the two wrist sensors, got {len(mounts)}")
        self.config = config
        self.dt = 1.0 / float(fps)
        self._frac = np.array([float(m.offset_frac) for m in mounts])
        self._radial = np.stack([np.asarray(m.radial_dir_bone, float) * float(m.radial_offset_m)
                                 for m in mounts])
        dt = self.dt
        self._F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        self._G = np.array([0.5 * dt * dt, dt, 0.0])
        self.reset()

    def reset(self) -> None:
        """Forget both tracks."""
        #: per wrist: state (3 rows p, v, b; 3 axes) or None without a track
        self._x: list[np.ndarray | None] = [None, None]
        self._P: list[np.ndarray | None] = [None, None]
        self._a_prev: list[np.ndarray | None] = [None, None]
        self._gap = [0, 0]
        self._seen = [0, 0]
        #: the share of the filter's elbow in each upper arm of the last frame (0: none)
        self.weight = np.zeros(2)

    def _lever(self, i: int, R_forearm: np.ndarray, l_forearm: float) -> np.ndarray:
        """Wrist -> sensor, world frame."""
        d_f = R_forearm @ _BONE_AXIS
        return -(1.0 - self._frac[i]) * l_forearm * d_f + R_forearm @ self._radial[i]

    def step(self, a_world: np.ndarray, R_forearm: np.ndarray, wrist: np.ndarray,
             wrist_seen: np.ndarray, elbow_seen: np.ndarray, shoulder: np.ndarray,
             l_forearm: np.ndarray, l_upper_arm: np.ndarray, R_upper_arm: np.ndarray
             ) -> np.ndarray:
        """One frame for both wrists (l, r).

        a_world (2, 3) the sensors' world acceleration (m/s^2, gravity removed); R_forearm
        (2, 3, 3) the forearms' IMU rotations; wrist (2, 3) the multi-view wrists (used where
        ``wrist_seen``); elbow_seen (2,); shoulder (2, 3); l_forearm, l_upper_arm (2,) bone
        lengths; R_upper_arm (2, 3, 3) the network's upper arms. Returns the upper arms, turned
        where a gap is bridged (``self.weight``)."""
        cfg = self.config
        out = np.array(R_upper_arm, dtype=float)
        self.weight = np.zeros(2)
        for i in range(2):
            a1 = np.asarray(a_world[i], float)
            if not np.isfinite(a1).all():
                self._x[i] = None  # no acceleration: no track
                self._a_prev[i] = None
                continue
            lever = self._lever(i, R_forearm[i], float(l_forearm[i]))
            x, P = self._x[i], self._P[i]
            if x is not None:
                a0 = self._a_prev[i] if self._a_prev[i] is not None else a1
                dt = self.dt
                x = self._F @ x
                x[0] += (a0 / 3.0 + a1 / 6.0) * dt * dt
                x[1] += 0.5 * (a0 + a1) * dt
                s_a = max(cfg.acc_std_min, cfg.acc_std_frac * float(np.linalg.norm(a1)))
                P = self._F @ P @ self._F.T + s_a * s_a * np.outer(self._G, self._G)
                P[2, 2] += cfg.bias_walk ** 2 * dt
            self._a_prev[i] = a1
            if wrist_seen[i] and np.isfinite(wrist[i]).all():
                z = np.asarray(wrist[i], float) + lever
                if x is None:
                    x = np.zeros((3, 3))
                    x[0] = z
                    P = np.diag([cfg.meas_std_m ** 2, cfg.vel_std0 ** 2, cfg.bias_std0 ** 2])
                    self._seen[i] = 0
                else:
                    S = P[0, 0] + cfg.meas_std_m ** 2
                    K = P[:, 0] / S
                    x = x + np.outer(K, z - x[0])
                    P = P - np.outer(K, P[0])
                self._gap[i] = 0
                self._seen[i] += 1
            elif x is not None:
                self._gap[i] += 1
                if self._gap[i] > cfg.max_gap:
                    x, P = None, None
                elif (not elbow_seen[i] and self._seen[i] >= cfg.min_seen
                      and np.isfinite(shoulder[i]).all()):
                    s2 = float(P[0, 0])
                    w = cfg.net_std_m ** 2 / (cfg.net_std_m ** 2 + s2)
                    d_f = R_forearm[i] @ _BONE_AXIS
                    elbow = x[0] - lever - float(l_forearm[i]) * d_f
                    d_to = elbow - shoulder[i]
                    n = float(np.linalg.norm(d_to))
                    if n > 1e-6 and float(l_upper_arm[i]) > 0:
                        d0 = out[i] @ _BONE_AXIS
                        dn = (1.0 - w) * d0 + w * d_to / n
                        nn = float(np.linalg.norm(dn))
                        if nn > 1e-6:
                            out[i] = _turn_toward(out[i], d0, dn / nn)
                            self.weight[i] = w
            self._x[i], self._P[i] = x, P
        return out
