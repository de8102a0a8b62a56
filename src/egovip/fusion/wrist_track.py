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
  the world acceleration grows with the acceleration itself (an error in the sensor's
  orientation turns it, and the simulator's 0.3 s smoothing of the acceleration, docs/imu.md,
  or a real sensor's band limit, loses more of a fast one). The bias state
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
position std (at least what it measured of its own drift, below) and ``s_net`` =
``net_std_m``: the longer the gap and the faster the arm, the less it counts. Where the
cameras contradict the network and not the track (the network's wrist in a field of view
near its edge, where nothing of the body would hide it, the track's outside every view;
``edge_std_m``, session 24) ``s_net`` is ``edge_std_m`` instead.

**Its own drift.** An open-loop copy of the track (a "shadow") runs for ``drift_horizon``
frames from a seen frame and is then compared with the wrist seen; so is the track itself at
the end of a gap that long. The running mean of the squared error per frame of age squared
is the drift ``c^2`` (m^2 per frame^2 and axis), the running mean of the squared one-frame
innovation ``e0^2``; in a gap of ``n`` frames ``s^2 = max(P_00, e0^2 + c^2 n^2)``. A
calibration that has not converged yet (its ``R^W`` a few degrees off turns the true
acceleration, an error no bias state absorbs) shows up as drift and lowers the weight.

A gap longer than ``max_gap`` ends the track; it restarts at the next seen wrist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from egovip.errors import InputError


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
    """The network's own elbow error (m per axis) in ``w = s_net^2 / (s_net^2 + s^2)``: its
    per-axis RMS over the frames the tracker acts on (elbow and wrist unseen, a live track)
    on the validation captures, 3.58 cm (``benchmarks/wrist_track_stats.py``)."""
    max_gap: int = 20
    """Frames a gap may last before the track ends."""
    min_seen: int = 5
    """Seen frames a track needs before it may place an arm."""
    drift_horizon: int = 8
    """Frames of the open-loop shadow track that measures the filter's own drift."""
    drift_prior_m: float = 0.01
    """The drift (m per frame and axis) assumed before the first measurement of it."""
    drift_rate: float = 0.3
    """Weight of a new drift sample in its running mean."""
    edge_std_m: float = 0.3
    """The network's elbow std (m per axis) in place of ``net_std_m`` where the cameras
    contradict the network and not the track: the network's undetected wrist lies in a
    field of view, less than ``edge_band_deg`` from its edge, and the track's wrist outside
    every view (0: off). Chosen on three validation sets (docs/pipeline.md)."""
    edge_band_deg: float = 30.0
    """The band of ``edge_std_m`` (degrees inside a field of view's edge)."""

    def __post_init__(self) -> None:
        for name in ("meas_std_m", "acc_std_min", "bias_std0", "vel_std0", "net_std_m",
                     "drift_prior_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(f"WristTrackConfig.{name}", f"must be a positive number, got {v!r}")
        for name in ("acc_std_frac", "bias_walk", "edge_std_m", "edge_band_deg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise InputError(f"WristTrackConfig.{name}", f"must be a number >= 0, got {v!r}")
        if not (isinstance(self.drift_rate, int | float) and 0 < self.drift_rate <= 1):
            raise InputError("WristTrackConfig.drift_rate", f"must be in (0, 1], got {self.drift_rate!r}")
        for name in ("max_gap", "min_seen", "drift_horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"WristTrackConfig.{name}", f"must be an integer >= 1, got {v!r}")


def turn_toward(R: list, d_from: list, d_to: list) -> list:
    """``R`` (3 x 3 nested lists) turned by the smallest rotation taking the unit ``d_from``
    to the unit ``d_to``: ``geometry.rotation_between(d_from, d_to) @ R`` in scalars
    (Rodrigues; tested equal). The vectorised one costs about 120 us a call, which a frame
    with both arms in a gap would pay twice inside the 5 ms budget."""
    ax = (d_from[1] * d_to[2] - d_from[2] * d_to[1], d_from[2] * d_to[0] - d_from[0] * d_to[2],
          d_from[0] * d_to[1] - d_from[1] * d_to[0])
    s = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
    if s < 1e-9:
        return R  # parallel (antiparallel cannot come from a blend with w < 1)
    c = d_from[0] * d_to[0] + d_from[1] * d_to[1] + d_from[2] * d_to[2]
    x, y, z = ax[0] / s, ax[1] / s, ax[2] / s
    t = 1.0 - c
    T = ((c + t * x * x, t * x * y - s * z, t * x * z + s * y),
         (t * x * y + s * z, c + t * y * y, t * y * z - s * x),
         (t * x * z - s * y, t * y * z + s * x, c + t * z * z))
    return [[sum(T[r][k] * R[k][col] for k in range(3)) for col in range(3)] for r in range(3)]


class WristTracker:
    """The two wrists' filters of :class:`WristTrackConfig` (``reset()``, ``step()``).

    Args:
        config: the settings.
        mounts: the two wrist sensors' ``ImuMount`` (l, r): their lever arm.
        fps: frame rate.

    The filter runs on Python floats (the 3 x 3 covariance as its six entries): numpy's
    per-call overhead on 3-vectors would cost several times the arithmetic.
    """

    def __init__(self, config: WristTrackConfig, mounts, fps: float) -> None:
        if len(mounts) != 2:
            raise InputError("WristTracker mounts", f"needs the two wrist sensors, got {len(mounts)}")
        self.config = config
        self.dt = 1.0 / float(fps)
        self._frac = [float(m.offset_frac) for m in mounts]
        self._radial = [[float(v) * float(m.radial_offset_m) for v in m.radial_dir_bone]
                        for m in mounts]
        self.reset()

    def reset(self) -> None:
        """Forget both tracks."""
        #: per wrist: [p, v, b] (three 3-lists) or None without a track
        self._x: list[list[list[float]] | None] = [None, None]
        #: per wrist: the shared covariance (P00, P01, P02, P11, P12, P22)
        self._P: list[list[float] | None] = [None, None]
        self._a_prev: list[list[float] | None] = [None, None]
        self._gap = [0, 0]
        self._seen = [0, 0]
        #: per wrist: an open-loop copy of the track ([p, v, b]) and its age in frames
        self._shadow: list[list[list[float]] | None] = [None, None]
        self._shadow_age = [0, 0]
        #: per wrist: the running mean of the squared drift (m^2 per frame^2 and axis)
        self.drift2 = [self.config.drift_prior_m ** 2] * 2
        #: per wrist: the running mean of the squared one-frame innovation (m^2 per axis)
        self.innov2 = [self.config.meas_std_m ** 2] * 2
        #: the share of the filter's elbow in each upper arm of the last frame (0: none)
        self.weight = [0.0, 0.0]
        #: where ``weight`` > 0: the filter's position std ``s`` (m per axis) and its sensor
        #: position (3,) in the world that frame (for diagnostics:
        #: benchmarks/wrist_track_stats.py), else None
        self.sigma: list[float | None] = [None, None]
        self.sensor_pos: list[list[float] | None] = [None, None]
        #: where ``weight`` > 0: the track's elbow's distance from the shoulder minus the upper
        #: arm's length (m; 0 for a track that fits the arm), and whether ``edge_std_m`` set it
        self.reach_m: list[float | None] = [None, None]
        self.edge = [False, False]

    def _propagate(self, x: list[list[float]], a0: list[float], a1: list[float]) -> None:
        """The state mean one frame on (in place)."""
        dt = self.dt
        h = 0.5 * dt * dt
        p, v, b = x
        for k in range(3):
            p[k] += v[k] * dt + b[k] * h + (a0[k] / 3.0 + a1[k] / 6.0) * dt * dt
            v[k] += b[k] * dt + 0.5 * (a0[k] + a1[k]) * dt

    def _drift_sample(self, i: int, p: list[float], z: list[float], age: int) -> None:
        """An open-loop position ``p`` ``age`` frames old met the measurement ``z``."""
        e2 = ((z[0] - p[0]) ** 2 + (z[1] - p[1]) ** 2 + (z[2] - p[2]) ** 2) / 3.0
        r = self.config.drift_rate
        self.drift2[i] = (1.0 - r) * self.drift2[i] + r * e2 / (age * age)

    def _predict(self, i: int, a1: list[float]) -> None:
        cfg, dt = self.config, self.dt
        x, (p00, p01, p02, p11, p12, p22) = self._x[i], self._P[i]
        a0 = self._a_prev[i] if self._a_prev[i] is not None else a1
        self._propagate(x, a0, a1)
        if self._shadow[i] is not None:
            self._propagate(self._shadow[i], a0, a1)
            self._shadow_age[i] += 1
        h = 0.5 * dt * dt
        # P <- F P F^T + s_a^2 G G^T (+ bias walk), F = [[1, dt, h], [0, 1, dt], [0, 0, 1]]
        n00 = p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
        n01 = p01 + h * p12 + dt * p11 + dt * dt * p12 + dt * h * p22 + dt * p02
        n02 = p02 + dt * p12 + h * p22
        n11 = p11 + 2 * dt * p12 + dt * dt * p22
        n12 = p12 + dt * p22
        s_a = max(cfg.acc_std_min, cfg.acc_std_frac * math.sqrt(sum(c * c for c in a1)))
        q = s_a * s_a
        self._P[i] = [n00 + q * h * h, n01 + q * h * dt, n02, n11 + q * dt * dt, n12,
                      p22 + cfg.bias_walk ** 2 * dt]

    def _update(self, i: int, z: list[float]) -> None:
        r = self.config.meas_std_m ** 2
        p00, p01, p02, p11, p12, p22 = self._P[i]
        S = p00 + r
        k0, k1, k2 = p00 / S, p01 / S, p02 / S
        p, v, b = self._x[i]
        for k in range(3):
            e = z[k] - p[k]
            p[k] += k0 * e
            v[k] += k1 * e
            b[k] += k2 * e
        self._P[i] = [p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02, p11 - k1 * p01,
                      p12 - k1 * p02, p22 - k2 * p02]

    def step(self, a_world: np.ndarray, R_forearm: np.ndarray, wrist: np.ndarray,
             wrist_seen: np.ndarray, elbow_seen: np.ndarray, shoulder: np.ndarray,
             l_forearm: np.ndarray, l_upper_arm: np.ndarray, R_upper_arm: np.ndarray,
             in_view=None) -> np.ndarray:
        """One frame for both wrists (l, r).

        a_world (2, 3) the sensors' world acceleration (m/s^2, gravity removed); R_forearm
        (2, 3, 3) the forearms' IMU rotations; wrist (2, 3) the multi-view wrists (used where
        ``wrist_seen``); elbow_seen (2,); shoulder (2, 3); l_forearm, l_upper_arm (2,) bone
        lengths; R_upper_arm (2, 3, 3) the network's upper arms; in_view, for
        ``edge_std_m``: a function of points (N, 3) giving (inside (N,), margin (N,) in
        degrees), ``ArmOutOfView.in_view`` for this frame. Returns the upper arms (a new
        array), turned where a gap is bridged (``self.weight``)."""
        cfg = self.config
        out = np.array(R_upper_arm, dtype=float)
        self.weight = [0.0, 0.0]
        self.sigma = [None, None]
        self.sensor_pos = [None, None]
        self.reach_m = [None, None]
        self.edge = [False, False]
        acc = np.asarray(a_world, float).tolist()
        Rf = np.asarray(R_forearm, float).tolist()
        wr = np.asarray(wrist, float).tolist()
        sh = np.asarray(shoulder, float).tolist()
        for i in range(2):
            a1 = acc[i]
            if not all(math.isfinite(c) for c in a1):
                self._x[i] = self._P[i] = self._a_prev[i] = self._shadow[i] = None  # no track
                continue
            R = Rf[i]
            lf = float(l_forearm[i])
            d_f = [R[0][1], R[1][1], R[2][1]]  # R @ (0, 1, 0), the bone axis
            rad = self._radial[i]
            lever = [-(1.0 - self._frac[i]) * lf * d_f[k]
                     + R[k][0] * rad[0] + R[k][1] * rad[1] + R[k][2] * rad[2] for k in range(3)]
            if self._x[i] is not None:
                self._predict(i, a1)
            self._a_prev[i] = a1
            if wrist_seen[i] and all(math.isfinite(c) for c in wr[i]):
                z = [wr[i][k] + lever[k] for k in range(3)]
                if self._x[i] is None:
                    self._x[i] = [z, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
                    self._P[i] = [cfg.meas_std_m ** 2, 0.0, 0.0, cfg.vel_std0 ** 2, 0.0,
                                  cfg.bias_std0 ** 2]
                    self._seen[i] = 0
                else:
                    if self._gap[i] >= cfg.drift_horizon:  # a bridged gap ends: its drift
                        self._drift_sample(i, self._x[i][0], z, self._gap[i])
                        self._shadow[i] = None  # (the same sample)
                    p = self._x[i][0]
                    e2 = ((z[0] - p[0]) ** 2 + (z[1] - p[1]) ** 2 + (z[2] - p[2]) ** 2) / 3.0
                    if self._gap[i] == 0:
                        r = cfg.drift_rate
                        self.innov2[i] = (1.0 - r) * self.innov2[i] + r * e2
                    self._update(i, z)
                shadow = self._shadow[i]
                if shadow is not None and self._shadow_age[i] >= cfg.drift_horizon:
                    self._drift_sample(i, shadow[0], z, self._shadow_age[i])
                    shadow = None
                if shadow is None and self._seen[i] >= cfg.min_seen:
                    self._shadow[i] = [list(r) for r in self._x[i]]
                    self._shadow_age[i] = 0
                self._gap[i] = 0
                self._seen[i] += 1
                continue
            if self._x[i] is None:
                continue
            self._gap[i] += 1
            if self._shadow[i] is not None and self._shadow_age[i] > cfg.max_gap:
                self._shadow[i] = None
            if self._gap[i] > cfg.max_gap:
                self._x[i] = self._P[i] = self._shadow[i] = None
                continue
            if (elbow_seen[i] or self._seen[i] < cfg.min_seen or float(l_upper_arm[i]) <= 0
                    or not all(math.isfinite(c) for c in sh[i])):
                continue
            s2 = max(self._P[i][0], self.innov2[i] + self.drift2[i] * self._gap[i] ** 2)
            p = self._x[i][0]
            s_net, edge = cfg.net_std_m, False
            U = out[i].tolist()
            d0 = [U[0][1], U[1][1], U[2][1]]
            if cfg.edge_std_m > 0 and in_view is not None:
                lu = float(l_upper_arm[i])
                pts = np.array([[sh[i][k] + lu * d0[k] + lf * d_f[k] for k in range(3)],
                                [p[k] - lever[k] for k in range(3)]])
                inside, margin = in_view(pts)
                if inside[0] and margin[0] < cfg.edge_band_deg and not inside[1]:
                    s_net, edge = cfg.edge_std_m, True
            w = s_net ** 2 / (s_net ** 2 + s2)
            # the elbow l_f behind the wrist (p - lever) along the forearm, from the shoulder
            d_to = [p[k] - lever[k] - lf * d_f[k] - sh[i][k] for k in range(3)]
            n = math.sqrt(d_to[0] ** 2 + d_to[1] ** 2 + d_to[2] ** 2)
            if n < 1e-6:
                continue
            dn = [(1.0 - w) * d0[k] + w * d_to[k] / n for k in range(3)]
            nn = math.sqrt(dn[0] ** 2 + dn[1] ** 2 + dn[2] ** 2)
            if nn < 1e-6:
                continue
            out[i] = turn_toward(U, d0, [c / nn for c in dn])
            self.weight[i] = w
            self.sigma[i] = math.sqrt(s2)
            self.sensor_pos[i] = list(p)
            self.reach_m[i] = n - float(l_upper_arm[i])
            self.edge[i] = edge
        return out
