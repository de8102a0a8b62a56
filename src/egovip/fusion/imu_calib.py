"""Online IMU rotation offset calibration (paper 4.4: eq. 8-10, algorithm 1, figure 8).

A sensor on a lower bone reports ``R^I_t = R_global_sensor(t)``. With its nominal wear pose
``R^SI = R_bone_sensor`` (figure 8a) and the unknown IMU rotation offset ``R^W`` (figure 8b),
in egovip's bone frames (docs/conventions.md, where the paper's ``R^S_0`` is the identity):

    R_world_bone(t) = R^W R^I_t (R^SI)^-1                          (eq. 8)
    d^I_t = R^I_t (R^SI)^-1 d(R_0),   d(R_0) = (0, 1, 0)             (eq. 9, the bone's y axis)
    R^W = argmin_R sum_t || d^V_t - R d^I_t ||^2                     (eq. 10, Wahba)

``d^V_t`` is the visual direction of the same bone (base to tip joint of the fused joints,
paper 4.3) when the cameras see it. :class:`ImuOffsetCalibrator` keeps the samples
``x = (d^I, d^V)`` (6-vectors) in k = 200 clusters by algorithm 1:

    c = nearest(x)
    if dist(x, c) < nndist(c_min):  c <- average(x, c)      (count-weighted running mean)
    else:                           remove c_min, push x, find the new c_min

where ``c_min`` is the cluster with the smallest nearest-neighbour distance (one end of the
closest pair: the one with the smaller count, so less is thrown away). While fewer than k
clusters exist the else branch only pushes. After every sample R^W is the Wahba solution
(``geometry.wahba``) over the cluster pairs weighted by their counts. The nearest-neighbour
search is brute force over the (k, 6) array with a maintained (k, k) distance matrix
(``nn="brute"``), or a ``scipy.spatial.cKDTree`` rebuilt after every change
(``nn="kdtree"``); for k = 200 brute force is faster (docs/fusion.md gives the numbers).

Additions (documented, each can be switched off for the paper's exact algorithm):

* ``prior_weight``: three pseudo-pairs ``(R_prior e_i, e_i)`` of that total weight join the
  Wahba sum, so R^W starts at the nominal mount (identity) and stays defined while the
  samples are still (nearly) collinear, when eq. 10 alone leaves the twist about the common
  direction free. 0 gives the paper's estimate.
* gating in :class:`ImuCalibration`: a visual direction is used only when both joints were
  estimated from detections this frame (not filled in by forward kinematics), the measured
  bone is not much shorter or longer than its estimated length (a foreshortened or wrong
  detection) and the detector's confidence is high enough.
* ``decay``: every update multiplies the cluster counts by it, so old samples fade (a
  sensor that slips on its strap is re-learnt); 1 is algorithm 1.
* pairs that are not visual directions, each in ``ImuCalibConfig`` with its reasons and each
  0 to switch off: gravity (the mean specific force, with a still start, zero-velocity
  intervals and gait-cycle closures for the lower legs), the hinge axis and the stride
  direction for the leg sensors' heading, and the seen wrist's acceleration for the wrists
  (docs/pipeline.md measures each).

The lower-bone orientation of eq. 8 is available every frame whether or not the bone is
seen, and the heading reset ``R^H`` (the rotation about the world up axis contained in R^W,
paper 4.5) comes from ``egovip.sim.imu.heading_reset``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from egovip import skeleton as sk
from egovip.errors import InputError, require_file
from egovip.geometry import quat_wxyz_to_matrix, wahba_from_matrix
from egovip.sim.imu import GRAVITY_WORLD, heading_reset

_G = float(-GRAVITY_WORLD[2])  # m/s^2

log = logging.getLogger(__name__)

#: The world's up axis (the gravity pair's world direction).
_UP = np.array([0.0, 0.0, 1.0])

#: Format tag of a saved calibration (``ImuCalibration.save``).
CALIB_FORMAT = "egovip-imu-calibration/1"

#: d(R_0): the bone direction in its own rest frame (eq. 9), the bone's y axis.
BONE_AXIS = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class ImuCalibConfig:
    """Settings of the online IMU offset calibration (paper 4.4; docs/fusion.md)."""

    k: int = 200
    """Number of clusters kept (paper: 200)."""
    nn: str = "brute"
    """Nearest-neighbour search: ``brute`` (array + distance matrix) or ``kdtree``."""
    prior_weight: float = 1.0
    """Total weight of the pseudo-pairs that pull R^W toward the nominal mount (0: off)."""
    decay: float = 1.0
    """Cluster counts are multiplied by this at every sample (1: no forgetting)."""
    min_bone_m: float = 0.10
    """Visual directions of bones measured shorter than this are not used."""
    length_tol: float = 0.25
    """... nor those whose measured length differs from the expected by more than this
    fraction (when the expected bone lengths are given)."""
    min_conf: float = 0.0
    """... nor those whose joints' detector confidence is lower than this (when given)."""
    gravity_weight: float = 0.5
    """egovip addition (0: the paper's algorithm alone). The accelerometer sees gravity: over
    time the mean of ``R^I acc`` (the specific force in the sensor's global frame) is
    ``(R^W)^T (0, 0, 9.81)``, so it fixes the tilt of R^W without any camera. It enters eq. 10
    as one more pair (mean direction, world up) weighted ``gravity_weight`` x max(1, 50 x
    ``prior_weight``, visual and hinge weight), so it outweighs the prior: before a bone is
    ever seen (legs hidden by the torso) its offset is corrected up to a heading (yaw) error,
    which a hanging limb's direction does not feel."""
    gravity_min_samples: int = 15
    """Accelerometer samples averaged before the gravity pair is used."""
    still_gravity_min_samples: int = 30
    """The same for the ``still_bones`` sensors (the lower legs): a walking shin's running
    mean is as far off in its first second as the prior is (its velocity change over the
    time), so it waits longer; a still start's weighted samples count toward it."""
    still_weight: float = 15.0
    """egovip addition (0: off): extra count of a sample taken while the sensor is still
    (``still_frames`` frames in a row turning slower than ``still_rate_rad_s`` with a specific
    force within ``still_acc_m_s2`` of g): its specific force is gravity itself, not a sample
    of a mean that converges to it, so it counts ``1 + still_weight`` times in the mean and
    toward ``gravity_min_samples``, at first (``still_fade_samples``). A still start fixes the
    tilt from the first frames. Needs the frame rate (``ImuCalibration(..., fps=)``; the
    Reconstructor passes it; without it no sample counts as still)."""
    still_rate_rad_s: float = 1.0
    """Turn rate below which a sensor may be still (from consecutive orientations)."""
    still_acc_m_s2: float = 1.0
    """Largest ``| |f| - g |`` of a still sensor's specific force."""
    still_frames: int = 1
    """Frames in a row both tests must pass."""
    still_fade_samples: int = 60
    """Plain samples after which the still samples count like any other: a sample that
    passes the tests may still carry a horizontal acceleration (2 m/s^2 sideways changes
    ``|f|`` by 0.2 but its direction by 12 degrees), a bias that the plain mean, unbiased over
    time, does not have once it is long enough."""
    zupt_min_samples: int = 30
    """egovip addition (0: off, as before session 21): zero-velocity intervals. Between two
    instants at which a sensor is at rest the world acceleration integrates to zero, so the
    sum of ``R^I acc`` from the first such instant to the last is ``(R^W)^T g T`` exactly,
    whatever the motion in between (the zero-velocity update of foot-mounted inertial
    navigation). Once that interval holds this many samples the gravity pair is its
    direction instead of the running mean, whose bias is the velocity change since the first
    sample over the time (a walk's swinging ankle: 3 m/s after 3 s is 6 degrees). Only the
    ``still_bones`` sensors have such instants (a planted foot's sensor is at rest in the
    world; a still wrist may be moving with the body). An instant is the still start's test
    (``still_rate_rad_s``, ``still_acc_m_s2``) passed ``zupt_frames`` frames in a row: its
    single frame also passes now and then in mid-swing, where a shin turning slowly with
    ``|f|`` near g moves at metres a second (up to 5.7 m/s on the comparison captures; 0.8
    with 3 frames in a row). The interval must be long (30 samples, 1 s at 30 fps) because
    an endpoint's velocity error is divided by it: ``atan(dv / (g T))``, 0.8 m/s over 1 s is
    4.7 degrees."""
    zupt_frames: int = 3
    """Frames in a row a ``still_bones`` sensor must pass the stillness test for a
    zero-velocity instant (the same test as the still start's, one count of frames)."""
    still_bones: tuple[str, ...] = ("l_lower_leg", "r_lower_leg")
    """Bones whose sensors get the stillness weight: the lower leg of a planted foot is
    quasi-static; a thigh moves with the pelvis through the stance, and an arm slow at the end
    of a swing is not still either."""
    hinge_weight: float = 0.05
    """egovip addition (0: off): a weak per-frame pair for the heading of leg sensors, whose
    bones the cameras rarely see. The knee and hip flex about an axis close to the pelvis's
    left-right axis, so the bone's x axis (``R^I (R^SI)^-1 e_x``) is paired with the root's
    x axis, both projected on the horizontal plane (the sensor's by the gravity direction), so
    it carries heading only. Weighted ``hinge_weight`` per frame, it settles the yaw that
    gravity leaves open; seen samples (weight 1 each) override it."""
    hinge_bones: tuple[str, ...] = ("l_thigh", "r_thigh", "l_lower_leg", "r_lower_leg")
    """Bones that get the hinge pair."""
    cycle_match_deg: float = 10.0
    """egovip addition (0: off): gait-cycle closures for the gravity pair of the
    ``cycle_bones`` sensors, which a run never holds still (no zero-velocity instant). A
    shin that is back at the orientation it had one cycle earlier, and was so
    ``cycle_lag_s`` before as well (the same phase of the swing, not its way back), moves as
    it did then: periodic gait repeats the sensor's velocity with its orientation. Between
    two such instants the world acceleration integrates to zero, as between two instants at
    rest, so the sum of ``R^I acc`` over the interval is gravity. At each frame the best
    match in the last ``cycle_min_s`` to ``cycle_max_s`` is taken if both angles are under
    this; the intervals' sums join the zero-velocity intervals' once they hold
    ``cycle_min_samples``. Needs the frame rate."""
    cycle_lag_s: float = 0.1
    """The second orientation compared, this long before each instant."""
    cycle_min_s: float = 0.4
    """Shortest interval of a closure (shorter: the shin has not gone round its cycle)."""
    cycle_max_s: float = 2.0
    """Longest interval searched for a closure."""
    cycle_min_samples: int = 30
    """Samples the closures must hold before their sum is the gravity pair."""
    cycle_bones: tuple[str, ...] = ("l_lower_leg", "r_lower_leg")
    """Bones whose sensors get gait-cycle closures. Not the forearms: a forearm back at an
    earlier orientation need not move as it did then (the upper arm and the body are free),
    and with them the arm-gesture validation set was 3.99 -> 4.22 cm (docs/pipeline.md)."""
    cycle_acc_tol: float = 0.0
    """If > 0, a closure also needs the specific force in the sensor frame at both compared
    instants to match within this (m/s^2): the same swing, not a larger or smaller one."""
    acc_pair_weight: float = 3.0
    """egovip addition (0: off): acceleration pairs for the sensors of ``acc_pair_bones``,
    whose bone tip the cameras see. Where the tip joint is seen at ``t - 2h``, ``t - h`` and
    ``t`` (``h = acc_pair_frames``), its second difference plus gravity's share,
    ``p(t) - 2 p(t - h) + p(t - 2h) + g_up dt^2 h^2``, is the world image of the sensor's
    specific force summed with the triangular weights ``w_k = h - abs(k - (t - h))``,
    ``dt^2 sum_k w_k R^I f_k``: one vector pair of eq. 10 (both in metres) of this weight. Its
    horizontal part carries the heading that direction pairs of a forearm held in a few
    directions leave loose."""
    acc_pair_frames: int = 8
    """``h`` of the acceleration pair's second difference (frames)."""
    acc_pair_bones: tuple[str, ...] = ("l_forearm", "r_forearm")
    """Bones whose sensors get acceleration pairs (their tip joints must be seen)."""
    stride_weight: float = 3.0
    """egovip addition (0: off): the heading pair of a stride. Between two zero-velocity
    instants of a ``still_bones`` sensor (``zupt_frames``) its velocity is zero at both
    ends, so its displacement is the double integral of ``R^I acc`` minus the interval's own
    mean (the sensor's global-frame gravity, as for ``zupt_min_samples``), whatever the
    tilt of ``R^W``: ``d^I = dt^2 (m N (N + 1) / 2 - sum_i i f_i)`` over the N samples
    ``f_i``, ``m`` their mean. A planted foot's sensor moves one stride between two stances;
    the body moves the same way, and the fused neck (always seen) is where the world frame
    measures it. The two horizontal directions, ``d^I`` (projected by the gravity
    direction) and the neck's displacement over the same interval, are one axis pair of
    this weight: heading only, like the hinge pair, but from where the foot went rather
    than how the pelvis faces. Needs the frame rate and the fused neck."""
    stride_min_m: float = 0.2
    """Horizontal displacement the sensor and the neck must each have moved in the interval
    for its stride pair (a weight shift or a step on the spot gives no direction)."""
    stride_max_s: float = 2.0
    """Longest interval (s) that gives a stride pair: a longer one is not one step."""
    stride_max_angle_deg: float = 60.0
    """A stride pair whose two directions, with the current ``R^W``, are further apart than
    this is left out (a step across the body's path, a turn on the spot)."""

    def __post_init__(self) -> None:
        if self.k < 2:
            raise InputError("ImuCalibConfig", f"k must be at least 2, got {self.k}")
        for name in ("still_bones", "hinge_bones", "cycle_bones", "acc_pair_bones"):
            unknown = [b for b in getattr(self, name) if b not in sk.B]
            if isinstance(getattr(self, name), str) or unknown:
                raise InputError(f"ImuCalibConfig.{name}",
                                 f"must be bone names ({', '.join(sk.BONES)}), got "
                                 f"{getattr(self, name)!r}")
        if self.nn not in ("brute", "kdtree"):
            raise InputError("ImuCalibConfig", f"nn must be 'brute' or 'kdtree', got {self.nn!r}")
        if not 0.0 < self.decay <= 1.0:
            raise InputError("ImuCalibConfig", f"decay must be in (0, 1], got {self.decay}")
        for name in ("still_weight", "still_rate_rad_s", "still_acc_m_s2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)
                                           and v >= 0):
                raise InputError(f"ImuCalibConfig.{name}", f"must be a number >= 0, got {v!r}")
        for name in ("zupt_min_samples", "cycle_min_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError(f"ImuCalibConfig.{name}", f"must be an integer >= 0, got {v!r}")
        if self.cycle_match_deg > 0 and not self.cycle_min_s < self.cycle_max_s:
            raise InputError("ImuCalibConfig.cycle_min_s",
                             f"must be less than cycle_max_s ({self.cycle_max_s}), "
                             f"got {self.cycle_min_s}")
        for name in ("stride_weight", "stride_min_m", "stride_max_s", "stride_max_angle_deg",
                     "cycle_match_deg", "cycle_lag_s", "cycle_min_s", "cycle_max_s",
                     "cycle_acc_tol", "acc_pair_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)
                                           and v >= 0):
                raise InputError(f"ImuCalibConfig.{name}", f"must be a number >= 0, got {v!r}")
        for name in ("still_frames", "still_fade_samples", "zupt_frames", "acc_pair_frames",
                     "gravity_min_samples", "still_gravity_min_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"ImuCalibConfig.{name}", f"must be an integer >= 1, got {v!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _finite_or_none(p) -> np.ndarray | None:
    if p is None:
        return None
    p = np.array(p, dtype=float)
    return p if p.shape == (3,) and np.all(np.isfinite(p)) else None


def inertial_direction(R_I: np.ndarray, R_bone_sensor: np.ndarray) -> np.ndarray:
    """Eq. 9: ``d^I = R^I (R^SI)^-1 d(R_0)`` for (..., 3, 3) and (..., 3, 3) -> (..., 3)."""
    return np.einsum("...ij,...kj,k->...i", R_I, R_bone_sensor, BONE_AXIS)


def bone_rotation_from_imu(
    R_W: np.ndarray, R_I: np.ndarray, R_bone_sensor: np.ndarray
) -> np.ndarray:
    """Eq. 8 in egovip's bone frames: ``R_world_bone = R^W R^I (R^SI)^-1`` (..., 3, 3)."""
    return R_W @ R_I @ np.swapaxes(R_bone_sensor, -1, -2)


class ImuOffsetCalibrator:
    """Algorithm 1 for one sensor: online k-means of (d^I, d^V) pairs and R^W by eq. 10.

    ``update(d_I, d_V)`` with unit 3-vectors (the sensor's inertial bone direction in its
    global frame, eq. 9, and the visual one in the world); ``R_W`` is the current offset.
    """

    def __init__(self, config: ImuCalibConfig | None = None,
                 R_prior: np.ndarray | None = None, *, k: int | None = None) -> None:
        self.config = config or ImuCalibConfig()
        if k is not None:
            self.config = dataclasses.replace(self.config, k=k)
        self.R_prior = np.eye(3) if R_prior is None else np.asarray(R_prior, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget every sample; R^W returns to the prior."""
        k = self.config.k
        self._x = np.zeros((k, 6))
        self._w = np.zeros(k)
        self._n = 0
        self._D = np.full((k, k), np.inf)  # squared distances between clusters (brute force)
        self._tree: cKDTree | None = None
        self._R_W = self.R_prior.copy()
        self._H = np.zeros((3, 3))
        self.n_samples = 0
        self.n_merged = 0
        self._g_sum = np.zeros(3)
        self._g_n = 0
        self._gs_sum = np.zeros(3)  # the still samples' part (ImuCalibConfig.still_weight)
        self._gs_n = 0
        self._z_open = np.zeros(3)  # sum of R^I acc since the last zero-velocity instant
        self._z_open_n = -1  # samples in it; -1: no instant yet (this capture or since a load)
        self._z_closed = np.zeros(3)  # sum over the closed intervals (zupt_min_samples)
        self._z_closed_n = 0
        self._c_sum = np.zeros(3)  # sum over the gait-cycle closures (cycle_match_deg)
        self._c_n = 0
        self._z_open1 = np.zeros(3)  # sum of i f_i over the open interval (stride_weight)
        self._z_ref0: np.ndarray | None = None  # the world reference at its first instant
        self.n_strides = 0  # stride pairs used
        self._B_hinge = np.zeros((3, 3))  # the weak pairs: hinge axes, strides, accelerations
        self._hinge_w = 0.0
        self._dirty = False
        self._H_stale = False  # _H is the clusters' Wahba matrix (none yet: zero)
        self._spread: float | None = None

    # -- state ----------------------------------------------------------------------------
    _ARRAYS = ("_x", "_w", "_D", "_R_W", "_H", "_g_sum", "_B_hinge", "_gs_sum", "_z_closed",
               "_c_sum")
    _SCALARS = ("_n", "_g_n", "_hinge_w", "n_samples", "n_merged", "_gs_n", "_z_closed_n",
                "_c_n")
    #: state added after files were written: a file without it starts them afresh
    _OPTIONAL: ClassVar[dict] = {"_gs_sum": (0.0, 0.0, 0.0), "_gs_n": 0,
                                 "_z_closed": (0.0, 0.0, 0.0), "_z_closed_n": 0,
                                 "_c_sum": (0.0, 0.0, 0.0), "_c_n": 0}

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything algorithm 1 has learnt (clusters, gravity and hinge sums, the offset), as
        arrays: ``load_state_dict`` continues where this left off. Not kept: the open
        zero-velocity interval (``zupt_min_samples``), which a later capture cannot continue:
        the motion between the two is not seen, so its velocity change is unknown."""
        if self._dirty:
            self._solve()
        out = {k.lstrip("_"): np.array(getattr(self, k)) for k in self._ARRAYS}
        out.update({k.lstrip("_"): np.array(getattr(self, k)) for k in self._SCALARS})
        return out

    def load_state_dict(self, state: dict, source: str = "calibration state") -> None:
        k = self.config.k
        shapes = {"_x": (k, 6), "_w": (k,), "_D": (k, k), "_R_W": (3, 3), "_H": (3, 3),
                  "_g_sum": (3,), "_B_hinge": (3, 3), "_gs_sum": (3,), "_z_closed": (3,),
                  "_c_sum": (3,)}
        state = {**{a.lstrip("_"): v for a, v in self._OPTIONAL.items()}, **state}
        try:
            arrays = {a: np.array(state[a.lstrip("_")], dtype=float) for a in self._ARRAYS}
            scalars = {a: np.asarray(state[a.lstrip("_")]).item() for a in self._SCALARS}
        except KeyError as e:
            raise InputError(source, f"missing array {e.args[0]!r}") from None
        for a, shape in shapes.items():
            if arrays[a].shape != shape:
                raise InputError(source, f"array {a.lstrip('_')!r} must be {shape} (k = {k}), "
                                 f"got {arrays[a].shape}")
        for a, v in arrays.items():  # the distance matrix holds inf for unused clusters
            if np.isnan(v).any() or (a != "_D" and not np.isfinite(v).all()):
                raise InputError(source, f"array {a.lstrip('_')!r} has non-finite values")
        if not all(np.isfinite(float(v)) for v in scalars.values()):
            raise InputError(source, "non-finite counts or weights")
        if not 0 <= int(scalars["_n"]) <= k:
            raise InputError(source, f"cluster count {scalars['_n']} is not in [0, {k}]")
        for a, v in arrays.items():
            setattr(self, a, v)
        for a in ("_n", "_g_n", "_gs_n", "n_samples", "n_merged", "_z_closed_n", "_c_n"):
            setattr(self, a, int(scalars[a]))
        self._z_open, self._z_open_n = np.zeros(3), -1  # the next interval starts afresh
        self._z_open1, self._z_ref0 = np.zeros(3), None
        self._hinge_w = float(scalars["_hinge_w"])
        n = self._n
        self._tree = cKDTree(self._x[:n]) if self.config.nn == "kdtree" and n else None
        self._dirty = False
        self._H_stale = True  # recompute the clusters' matrix from the loaded clusters

    @property
    def R_W(self) -> np.ndarray:
        """The current IMU rotation offset (3, 3)."""
        if self._dirty:
            self._solve()
        return self._R_W.copy()

    @property
    def n_clusters(self) -> int:
        return self._n

    @property
    def clusters(self) -> np.ndarray:
        """(n, 6) cluster centres (d^I, d^V)."""
        return self._x[: self._n].copy()

    @property
    def counts(self) -> np.ndarray:
        """(n,) cluster weights (sample counts, decayed when ``decay`` < 1)."""
        return self._w[: self._n].copy()

    @property
    def spread(self) -> float:
        """How well the samples constrain R^W: the second over the first singular value of
        the Wahba matrix (0 for collinear samples, 1/2 for directions spread in a plane
        or more)."""
        H = self._clusters_matrix()
        if self._spread is None:  # cached until the clusters change
            sv = np.linalg.svd(H, compute_uv=False)
            self._spread = float(sv[1] / sv[0]) if sv[0] > 0 else 0.0
        return self._spread

    def _clusters_matrix(self) -> np.ndarray:
        """The clusters' part of the Wahba matrix, ``sum_i w_i d^V_i d^I_i^T``, recomputed
        only when the clusters have changed."""
        if self._H_stale:
            n = self._n
            w = self._w[:n]
            self._H = (self._x[:n, 3:] * w[:, None]).T @ self._x[:n, :3]
            self._H_stale = False
            self._spread = None
        return self._H

    # -- nearest neighbours -----------------------------------------------------------------
    def _nearest(self, x: np.ndarray) -> tuple[int, float]:
        n = self._n
        if self.config.nn == "kdtree":
            d, i = self._tree.query(x)
            return int(i), float(d) ** 2
        diff = self._x[:n] - x
        d2 = np.einsum("ij,ij->i", diff, diff)
        i = int(np.argmin(d2))
        return i, float(d2[i])

    def _closest_pair(self) -> tuple[int, float]:
        """c_min (the pair member with the smaller count) and nndist(c_min)^2."""
        n = self._n
        if n < 2:
            return -1, np.inf
        if self.config.nn == "kdtree":
            d, i = self._tree.query(self._x[:n], k=2)
            a = int(np.argmin(d[:, 1]))
            b = int(i[a, 1])
            d2 = float(d[a, 1]) ** 2
        else:
            flat = int(np.argmin(self._D[:n, :n]))
            a, b = divmod(flat, n)
            d2 = float(self._D[a, b])
        return (a if self._w[a] <= self._w[b] else b), d2

    def _set(self, i: int, x: np.ndarray) -> None:
        """Write cluster i and refresh the search structure."""
        self._x[i] = x
        n = self._n
        if self.config.nn == "kdtree":
            self._tree = cKDTree(self._x[:n])
            return
        diff = self._x[:n] - x
        d2 = np.einsum("ij,ij->i", diff, diff)
        d2[i] = np.inf
        self._D[i, :n] = d2
        self._D[:n, i] = d2

    # -- algorithm 1 ------------------------------------------------------------------------
    def update(self, d_I: np.ndarray, d_V: np.ndarray) -> bool:
        """Add one (d^I, d^V) sample (algorithm 1) and re-solve R^W (eq. 10). Returns True
        when the sample was merged into a cluster, False when it was pushed."""
        x = np.concatenate([d_I, d_V]).astype(float)
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            raise InputError("ImuOffsetCalibrator",
                             f"d_I and d_V must be finite 3-vectors, got {x.tolist()}")
        cfg = self.config
        if cfg.decay < 1.0:
            self._w[: self._n] *= cfg.decay
        merged = False
        if self._n < cfg.k:  # filling the tree: push
            self._n += 1
            self._w[self._n - 1] = 1.0
            self._set(self._n - 1, x)
        else:
            c, d2 = self._nearest(x)
            c_min, nn2 = self._closest_pair()
            if d2 < nn2:  # merge into the nearest cluster: count-weighted average
                w = self._w[c]
                self._w[c] = w + 1.0
                self._set(c, (w * self._x[c] + x) / (w + 1.0))
                merged = True
            else:  # remove c_min, push x (in its slot)
                self._w[c_min] = 1.0
                self._set(c_min, x)
        self.n_samples += 1
        self.n_merged += merged
        self._H_stale = True
        self._dirty = True  # R^W is re-solved when next read
        return merged

    def add_gravity(self, f_global: np.ndarray, still: bool = False,
                    zero_velocity: bool | None = None, ref_world: np.ndarray | None = None,
                    dt: float | None = None) -> None:
        """Add one accelerometer sample: the specific force in the sensor's global frame,
        ``R^I acc`` (m/s^2); its running mean is the pair of ``gravity_weight``. A ``still``
        sample also goes into the still samples' sum (``gravity_direction``); a
        ``zero_velocity`` one (default: ``still``) ends a zero-velocity interval
        (``zupt_min_samples``) and, with ``ref_world`` (this frame's world position of a
        body point, the fused neck) and the sample period ``dt``, may give a stride pair
        (``stride_weight``)."""
        zero_velocity = still if zero_velocity is None else zero_velocity
        f = np.asarray(f_global, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise InputError("ImuOffsetCalibrator", f"acceleration must be a finite 3-vector, got {f}")
        if self.config.gravity_weight <= 0:
            return
        self._g_sum += f
        self._g_n += 1
        if still:
            self._gs_sum += f
            self._gs_n += 1
        if self.config.zupt_min_samples > 0:
            if self._z_open_n >= 0:  # inside an interval
                self._z_open += f
                self._z_open_n += 1
                self._z_open1 += self._z_open_n * f
                if zero_velocity:  # closes it: v(now) - v(last instant) = 0
                    if self.config.stride_weight > 0:
                        self._stride_pair(ref_world, dt)
                    self._z_closed = self._z_closed + self._z_open
                    self._z_closed_n += self._z_open_n
                    self._z_open, self._z_open_n = np.zeros(3), 0  # and starts the next
                    self._z_open1 = np.zeros(3)
                    self._z_ref0 = _finite_or_none(ref_world)
                    self._dirty = True
            elif zero_velocity:  # the first instant: an interval starts here
                self._z_open, self._z_open_n = np.zeros(3), 0
                self._z_open1 = np.zeros(3)
                self._z_ref0 = _finite_or_none(ref_world)
        if self._gravity_count() >= self.config.gravity_min_samples:
            self._dirty = True

    def add_vector_pair(self, x_I: np.ndarray, x_W: np.ndarray, weight: float) -> None:
        """Add a weighted pair of vectors (sensor global frame, world; not unit) to eq. 10
        (``acc_pair_weight``)."""
        self._B_hinge += weight * np.outer(x_W, x_I)
        self._hinge_w += weight * float(np.linalg.norm(x_I) * np.linalg.norm(x_W))
        self._dirty = True

    def add_cycle(self, f_sum: np.ndarray, n: int) -> None:
        """Add a gait-cycle closure (``cycle_match_deg``): the sum of ``R^I acc`` over an
        interval of ``n`` samples whose ends move alike."""
        f_sum = np.asarray(f_sum, dtype=float)
        if n <= 0 or f_sum.shape != (3,) or not np.all(np.isfinite(f_sum)):
            return
        self._c_sum = self._c_sum + f_sum
        self._c_n += int(n)
        self._dirty = True

    def stride_displacement(self, dt: float) -> np.ndarray | None:
        """The open interval's displacement in the sensor's global frame (m), were it to close
        now at rest: ``dt^2 (m N (N + 1) / 2 - sum_i i f_i)`` (``stride_weight``)."""
        N = self._z_open_n
        if N < 2:
            return None
        m = self._z_open / N
        return dt * dt * (m * (N * (N + 1) / 2.0) - self._z_open1)

    def _stride_pair(self, ref_world: np.ndarray | None, dt: float | None) -> None:
        """The closing interval's stride pair (``stride_weight``), if it is one."""
        cfg = self.config
        ref1 = _finite_or_none(ref_world)
        N = self._z_open_n
        if ref1 is None or self._z_ref0 is None or not dt or N * dt > cfg.stride_max_s:
            return
        d_I = self.stride_displacement(dt)
        if d_I is None:
            return
        u = self._z_open / np.linalg.norm(self._z_open)  # this interval's up
        h_I = d_I - np.dot(d_I, u) * u
        h_W = ref1 - self._z_ref0
        h_W[2] = 0.0
        n_I, n_W = np.linalg.norm(h_I), np.linalg.norm(h_W)
        if n_I < cfg.stride_min_m or n_W < cfg.stride_min_m:
            return
        h_I, h_W = h_I / n_I, h_W / n_W
        c = float(np.dot(self.R_W @ h_I, h_W))
        if c < math.cos(math.radians(cfg.stride_max_angle_deg)):
            return
        self.add_axis_pair(h_I, h_W, cfg.stride_weight)
        self.n_strides += 1

    def _still_share(self) -> float:
        """The still samples' extra weight now: ``still_weight``, fading linearly to 0 as
        the plain mean reaches ``still_fade_samples`` samples."""
        cfg = self.config
        if cfg.still_weight <= 0 or not self._gs_n:
            return 0.0
        return cfg.still_weight * max(0.0, 1.0 - self._g_n / cfg.still_fade_samples)

    def _gravity_count(self) -> float:
        return self._g_n + self._still_share() * self._gs_n

    def add_axis_pair(self, a_I: np.ndarray, a_W: np.ndarray, weight: float) -> None:
        """Add a weighted pair of unit axes (sensor global frame, world) to eq. 10 (the
        hinge prior, ``ImuCalibConfig.hinge_weight``)."""
        g = self.gravity_direction
        if g is not None:  # heading only: both axes in their horizontal planes
            a_I = a_I - np.dot(a_I, g) * g
            a_W = np.array([a_W[0], a_W[1], 0.0])
            n_I, n_W = np.linalg.norm(a_I), np.linalg.norm(a_W)
            if n_I < 0.3 or n_W < 0.3:  # the axis is near vertical: no heading information
                return
            a_I, a_W = a_I / n_I, a_W / n_W
        self._B_hinge += weight * np.outer(a_W, a_I)
        self._hinge_w += weight
        self._dirty = True

    @property
    def gravity_direction(self) -> np.ndarray | None:
        """The mean specific-force direction in the sensor's global frame (None before
        ``gravity_min_samples``). The still samples (``still_weight``) count ``1 +
        still_weight`` times at first; their extra weight fades out as the plain mean, which
        converges to gravity over any bounded motion, gathers ``still_fade_samples``. Once a
        zero-velocity interval of ``zupt_min_samples`` is closed, or the gait-cycle closures
        hold ``cycle_min_samples``, the direction of their summed specific force instead."""
        zm, cm = self.config.zupt_min_samples, self.config.cycle_min_samples
        S = np.zeros(3)
        if zm > 0 and self._z_closed_n >= zm:
            S = S + self._z_closed
        if self._c_n >= max(cm, 1):  # gait-cycle closures (cycle_match_deg)
            S = S + self._c_sum
        n = np.linalg.norm(S)
        if n > 0:
            return S / n
        if self._gravity_count() < self.config.gravity_min_samples:
            return None
        g = self._g_sum + self._still_share() * self._gs_sum
        n = np.linalg.norm(g)
        return g / n if n > 0 else None

    def _solve(self) -> None:
        self._accept(wahba_from_matrix(self._wahba_matrix()))

    def _accept(self, R_W: np.ndarray) -> None:
        """Take eq. 10's solution of the current ``_wahba_matrix()``."""
        self._R_W = R_W
        self._dirty = False

    def _wahba_matrix(self) -> np.ndarray:
        """Eq. 10 over the cluster pairs (weights = counts), plus the prior pseudo-pairs and
        the gravity pair. The Wahba matrix is a sum of weighted outer products
        ``w d^V d^I^T``: the clusters' part ``_H`` is recomputed only when the clusters have
        changed (gravity and hinge samples arrive every frame, cluster changes do not); the
        prior pairs ``(R_prior e_i, e_i)`` with weight ``prior_weight / 3`` each add up to
        ``prior_weight / 3 R_prior``."""
        n = self._n
        B = self._clusters_matrix() + self._B_hinge
        pw = self.config.prior_weight
        if pw > 0:
            B = B + (pw / 3.0) * self.R_prior
        g = self.gravity_direction if self.config.gravity_weight > 0 else None
        if g is not None:
            w_g = self.config.gravity_weight * max(
                1.0, 50.0 * pw, float(self._w[:n].sum()) + self._hinge_w)
            B = B + w_g * np.outer(_UP, g)
        return B


# ----------------------------------------------------------------------------- all sensors
@dataclass
class ImuCalibResult:
    """One frame of the IMU calibration, S sensors.

    Attributes:
        sites: the S IMU sites; ``bones`` the bone each is on.
        R_W: (S, 3, 3) current IMU rotation offsets.
        R_H: (S, 3, 3) heading resets (paper 4.5), the yaw part of R_W (computed when first
            read: the pipeline uses the full R_W, docs/orient_net.md).
        R_world_bone: (S, 3, 3) the bone rotations of eq. 8 (whether or not the bone is seen).
        d_I: (S, 3) inertial bone directions, eq. 9 (each sensor's global frame).
        d_V: (S, 3) visual bone directions in the world (NaN where not available).
        used: (S,) a sample was added this frame.
        n_clusters, n_samples: (S,) algorithm 1's state.
        spread: (S,) the conditioning of eq. 10 (see ``ImuOffsetCalibrator.spread``).
        elapsed_ms: time spent in :meth:`ImuCalibration.step`.
        R_I: (S, 3, 3) the reported orientations of this frame as matrices.
    """

    sites: tuple[str, ...]
    bones: tuple[str, ...]
    R_W: np.ndarray
    R_world_bone: np.ndarray
    d_I: np.ndarray
    d_V: np.ndarray
    used: np.ndarray
    n_clusters: np.ndarray
    n_samples: np.ndarray
    spread: np.ndarray
    elapsed_ms: float = 0.0
    R_I: np.ndarray | None = None

    @functools.cached_property
    def R_H(self) -> np.ndarray:
        return heading_reset(self.R_W)


class StillnessTest:
    """Which of S sensors have been still for ``frames`` frames in a row: turning slower than
    ``rate_max`` rad/s (the angle between consecutive reported orientations ``R^I``, times the
    frame rate) with a specific force whose norm is within ``acc_tol`` m/s^2 of g. The first
    frame (no turn rate yet) and a missing or non-finite acceleration count as not still.

    Used by the calibration's still start (``ImuCalibConfig.still_*``) and by the pipeline's
    quiet-standing prior (``BalanceConfig``, all ankle sensors still)."""

    def __init__(self, fps: float, rate_max: float, acc_tol: float, frames: int) -> None:
        if isinstance(fps, bool) or not (isinstance(fps, int | float) and math.isfinite(fps)
                                         and fps > 0):
            raise InputError("StillnessTest fps", f"must be a positive number, got {fps!r}")
        self.fps = float(fps)
        self.rate_max, self.acc_tol, self.frames = float(rate_max), float(acc_tol), int(frames)
        self.reset()

    def reset(self) -> None:
        self._R_prev: np.ndarray | None = None  # the last frame's R^I
        self._run: np.ndarray | None = None  # frames in a row each sensor passed

    def step(self, R_I: np.ndarray, acc: np.ndarray | None) -> np.ndarray:
        """(S, 3, 3) orientations and (S, 3) specific forces (or None) -> (S,) still."""
        R_I = np.array(R_I, dtype=float)
        if self._run is None or len(self._run) != len(R_I):
            self._run = np.zeros(len(R_I), int)
        if self._R_prev is None or acc is None:
            ok = np.zeros(len(R_I), bool)
        else:
            c = (np.einsum("sij,sij->s", self._R_prev, R_I) - 1.0) / 2.0  # cos of the turn
            with np.errstate(invalid="ignore"):
                rate = np.arccos(np.clip(c, -1.0, 1.0)) * self.fps
                f = np.linalg.norm(np.asarray(acc, dtype=float), axis=-1)
                ok = (rate < self.rate_max) & (np.abs(f - _G) < self.acc_tol)
        self._R_prev = R_I
        self._run = np.where(ok, self._run + 1, 0)
        return self._run >= self.frames

    @property
    def run(self) -> np.ndarray:
        """(S,) frames in a row each sensor has passed, up to the last ``step``."""
        return np.zeros(0, int) if self._run is None else self._run.copy()


class CycleClosure:
    """Gait-cycle closures of S sensors (``ImuCalibConfig.cycle_match_deg``): at each frame,
    for every sensor, the earlier frame ``t0`` in the last ``min_frames`` to ``max_frames``
    whose reported orientation is closest to this frame's, judged by the larger of two
    angles: ``R^I(t0)`` against ``R^I(t)`` and ``R^I(t0 - lag)`` against ``R^I(t - lag)``.
    If that is under ``match_deg``, the specific-force sum over ``(t0, t]`` and its length
    are returned for that sensor. The history is the last ``max_frames + lag + 1``
    orientations and running sums, in buffers of twice that length allocated once."""

    def __init__(self, fps: float, match_deg: float, lag_s: float, min_s: float,
                 max_s: float, acc_tol: float = 0.0) -> None:
        self.acc_tol = float(acc_tol)
        self.fps = float(fps)
        self.lag = max(1, round(lag_s * fps))
        self.min_frames = max(1, round(min_s * fps))
        self.max_frames = max(self.min_frames + 1, round(max_s * fps))
        self.cos_half = math.cos(math.radians(match_deg) / 2.0)  # of the half angle
        self.reset()

    def reset(self) -> None:
        self._n = 0  # frames in the buffers (preallocated at the first step)
        self._R = self._C = self._A = None

    def step(self, R_I: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, 3, 3) orientations, (S, 3) specific forces (same frame as ``R_I``) ->
        ((S, 3) interval sums, (S,) interval lengths, 0 where no closure)."""
        R_I = np.asarray(R_I, dtype=float)
        f = np.asarray(f, dtype=float)
        S = len(R_I)
        keep = self.max_frames + self.lag + 1
        if self._R is None or self._R.shape[1] != S:
            cap = 2 * keep  # the last `keep` frames move to the front when it is full
            self._R, self._C, self._A = (np.zeros((cap, S, 3, 3)), np.zeros((cap, S, 3)),
                                         np.zeros((cap, S, 3)))
            self._n = 0
        if self._n == len(self._R):
            for buf in (self._R, self._C, self._A):
                buf[:keep - 1] = buf[self._n - keep + 1:self._n]
            self._n = keep - 1
        t = self._n
        self._R[t] = R_I
        self._C[t] = f if t == 0 else self._C[t - 1] + f
        if self.acc_tol > 0:  # the sensor-frame force, only for cycle_acc_tol's test
            self._A[t] = np.einsum("sji,sj->si", R_I, f)
        self._n += 1
        sums, n = np.zeros((S, 3)), np.zeros(S, int)
        base = max(0, self._n - keep)
        lo, hi = max(base + self.lag, t - self.max_frames), t - self.min_frames
        if hi < lo:
            return sums, n
        R = self._R
        # the rotation angle from the trace: cos(a / 2)^2 = (1 + tr(A^T B)) / 4
        c0 = np.einsum("ksij,sij->ks", R[lo:hi + 1], R[t])
        cl = np.einsum("ksij,sij->ks", R[lo - self.lag:hi + 1 - self.lag], R[t - self.lag])
        worst = np.minimum(c0, cl)
        k = np.argmax(worst, axis=0)
        best = worst[k, np.arange(S)]
        ok = (1.0 + best) / 4.0 >= self.cos_half ** 2
        A = self._A
        for s in np.flatnonzero(ok):
            t0 = lo + int(k[s])
            if self.acc_tol > 0 and not (
                    np.linalg.norm(A[t0, s] - A[t, s]) <= self.acc_tol
                    and np.linalg.norm(A[t0 - self.lag, s] - A[t - self.lag, s]) <= self.acc_tol):
                continue
            sums[s] = self._C[t, s] - self._C[t0, s]
            n[s] = t - t0
        return sums, n


class ImuCalibration:
    """The calibration of every sensor of the rig (paper 4.4): one
    :class:`ImuOffsetCalibrator` per IMU, fed with visual directions from the fused joints.

    ``step(quat_wxyz, joints_world, joints_valid)`` once per frame; ``reset()`` between
    sequences.
    """

    def __init__(self, rig_imus: Sequence, config: ImuCalibConfig | None = None,
                 fps: float | None = None) -> None:
        self.config = config or ImuCalibConfig()
        if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float)
                                or not (math.isfinite(fps) and fps > 0)):
            raise InputError("ImuCalibration fps", f"must be a positive number, got {fps!r}")
        #: the frame rate for the stillness test (``ImuCalibConfig.still_weight``); None: no
        #: turn rates, so no sample counts as still
        self.fps = fps
        self.sites = tuple(m.site for m in rig_imus)
        if not self.sites:
            raise InputError("ImuCalibration", "the rig has no IMUs")
        self.bones = tuple(m.bone for m in rig_imus)
        self.R_bone_sensor = np.stack([np.asarray(m.R_bone_sensor, dtype=float) for m in rig_imus])
        b = np.array([sk.B[name] for name in self.bones])
        self._bone_idx = b
        self._base = sk.BONE_BASE[b]
        self._tip = sk.BONE_TIP[b]
        leg_cfg = dataclasses.replace(self.config,
                                      gravity_min_samples=self.config.still_gravity_min_samples)
        self.calibrators = [ImuOffsetCalibrator(leg_cfg if bn in self.config.still_bones
                                                else self.config) for bn in self.bones]
        self._hinge = np.array([bn in self.config.hinge_bones for bn in self.bones])
        self._still_ok = np.array([bn in self.config.still_bones for bn in self.bones])
        self._cycle_ok = np.array([bn in self.config.cycle_bones for bn in self.bones])
        self._acc_ok = np.array([bn in self.config.acc_pair_bones for bn in self.bones])
        self._acc_hist: list = []  # (tip positions (S, 3), tip seen (S,), R^I f (S, 3))
        # the sign of the rest bone's x axis along the root's (rest pose: limbs hang down)
        rest = sk.frame_from_direction(np.tile(-sk.UP, (len(b), 1)), sk.REST_TWIST_REF[b])
        self._hinge_sign = np.sign(rest[:, :, 0] @ sk.RIGHT)
        cfg = self.config
        # one stillness test serves the still start (still_frames in a row) and the
        # zero-velocity instants (zupt_frames in a row)
        self._stillness = (StillnessTest(fps, cfg.still_rate_rad_s, cfg.still_acc_m_s2, 1)
                           if fps is not None and self._still_ok.any()
                           and (cfg.still_weight > 0 or cfg.zupt_min_samples > 0) else None)
        self._cycles = (CycleClosure(fps, cfg.cycle_match_deg, cfg.cycle_lag_s,
                                     cfg.cycle_min_s, cfg.cycle_max_s, cfg.cycle_acc_tol)
                        if fps is not None and self._cycle_ok.any() and cfg.cycle_match_deg > 0
                        and cfg.gravity_weight > 0 else None)

    def reset(self) -> None:
        for c in self.calibrators:
            c.reset()
        if self._stillness is not None:
            self._stillness.reset()
        if self._cycles is not None:
            self._cycles.reset()
        self._acc_hist = []

    def _acc_pairs(self, joints_world, joints_valid, f_global) -> None:
        """``acc_pair_weight``: this frame's acceleration pairs."""
        cfg = self.config
        h = cfg.acc_pair_frames
        if joints_world is None or f_global is None or self.fps is None:
            self._acc_hist = []
            return
        J = np.asarray(joints_world, dtype=float)
        if J.shape != (sk.K, 3):
            raise InputError("joints_world", f"must be (13, 3), got {J.shape}")
        p = J[self._tip]
        seen = np.isfinite(p).all(-1) & self._acc_ok
        if joints_valid is not None:
            seen &= np.asarray(joints_valid, bool)[self._tip]
        self._acc_hist.append((p, seen, f_global))
        if len(self._acc_hist) > 2 * h + 1:
            del self._acc_hist[0]
        if len(self._acc_hist) < 2 * h + 1:
            return
        H = self._acc_hist
        ok = H[-1][1] & H[-1 - h][1] & H[0][1]
        if not ok.any():
            return
        dt = 1.0 / self.fps
        w = (h - np.abs(np.arange(1, 2 * h + 1) - h)).astype(float)  # samples t-2h+1 .. t
        F = np.stack([x[2] for x in H[1:]])  # (2h, S, 3)
        x_I = dt * dt * np.einsum("k,ksi->si", w, F)
        x_W = H[-1][0] - 2.0 * H[-1 - h][0] + H[0][0]
        x_W = x_W + np.array([0.0, 0.0, _G]) * dt * dt * w.sum()
        for i in np.flatnonzero(ok):
            self.calibrators[i].add_vector_pair(x_I[i], x_W[i], cfg.acc_pair_weight)

    def save(self, path: str | Path) -> Path:
        """Write what every sensor's calibration has learnt (``egovip reconstruct
        --calibration-out``): a later capture with the same sensors, worn the same way, starts
        from it instead of from nothing (``load``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"format": np.array(CALIB_FORMAT), "sites": np.array(self.sites),
                  "k": np.array(self.config.k)}
        for i, c in enumerate(self.calibrators):
            arrays.update({f"{i}/{k}": v for k, v in c.state_dict().items()})
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
        return path

    def load(self, path: str | Path) -> None:
        """Continue from a ``save`` file; its sites and k must be this rig's (one-line errors
        naming the file otherwise)."""
        path = require_file(path, "calibration file")
        try:
            data = dict(np.load(path, allow_pickle=False))
        except Exception as e:
            raise InputError(path, f"not a readable .npz file ({type(e).__name__})") from None
        if str(data.get("format", "")) != CALIB_FORMAT:
            raise InputError(path, f"not an egovip calibration file (format {CALIB_FORMAT!r})")
        sites = [str(v) for v in data.get("sites", [])]
        if sites != list(self.sites):
            raise InputError(path, f"was saved for IMU sites {sites}, this rig has "
                             f"{list(self.sites)}")
        if int(data.get("k", -1)) != self.config.k:
            raise InputError(path, f"was saved with k = {int(data.get('k', -1))}, this "
                             f"calibration has k = {self.config.k}")
        for i, c in enumerate(self.calibrators):
            pre = f"{i}/"
            c.load_state_dict({k[len(pre):]: v for k, v in data.items() if k.startswith(pre)},
                              f"{path} sensor {sites[i]}")

    @property
    def R_W(self) -> np.ndarray:
        """(S, 3, 3) current offsets (the sensors with new samples solved in one batch)."""
        dirty = [c for c in self.calibrators if c._dirty]
        if dirty:
            R = wahba_from_matrix(np.stack([c._wahba_matrix() for c in dirty]))
            for c, R_c in zip(dirty, R):
                c._accept(R_c)
        return np.stack([c._R_W for c in self.calibrators])

    def step(
        self,
        imu: np.ndarray,
        joints_world: np.ndarray | None = None,
        joints_valid: np.ndarray | None = None,
        joint_conf: np.ndarray | None = None,
        bone_lengths: np.ndarray | None = None,
        acc: np.ndarray | None = None,
        root_rot: np.ndarray | None = None,
    ) -> ImuCalibResult:
        """One frame: add visual samples where available, then eq. 8 for every sensor.

        Args:
            imu: (S, 4) reported orientations ``quat_wxyz`` or (S, 3, 3) matrices ``R^I_t``.
            joints_world: (13, 3) fused joints of this frame (paper 4.3), or None.
            joints_valid: (13,) joints estimated from detections this frame (joints filled
                in by forward kinematics must not be passed as valid: they come from the
                IMUs themselves). Default: every finite joint.
            joint_conf: (13,) detector confidence per joint (e.g. the best view's), optional.
            bone_lengths: (16,) expected bone lengths for the length gate, optional.
            acc: (S, 3) specific force in the sensor frames (m/s^2) for the gravity pair
                (``ImuCalibConfig.gravity_weight``), optional.
            root_rot: (3, 3) ``R_world_root`` of the fused torso for the hinge pair of the
                leg sensors (``ImuCalibConfig.hinge_weight``), optional.
        """
        t0 = time.perf_counter()
        S = len(self.sites)
        R_I = np.asarray(imu, dtype=float)
        if R_I.shape == (S, 4):
            R_I = quat_wxyz_to_matrix(R_I)
        if R_I.shape != (S, 3, 3) or not np.all(np.isfinite(R_I)):
            raise InputError("imu", f"expected finite ({S}, 4) quaternions or ({S}, 3, 3) "
                             f"rotations for sites {list(self.sites)}, got {np.shape(imu)}")
        d_I = inertial_direction(R_I, self.R_bone_sensor)
        if acc is not None:
            a = np.asarray(acc, dtype=float)
            if a.shape != (S, 3) or not np.all(np.isfinite(a)):
                raise InputError("acc", f"expected finite ({S}, 3) accelerations, got {a.shape}")
            f_global = np.einsum("sij,sj->si", R_I, a)
            cfg = self.config
            still = zero_v = np.zeros(S, bool)
            if self._stillness is not None:
                self._stillness.step(R_I, a)
                run = self._stillness.run  # frames in a row each sensor passed
                if cfg.still_weight > 0:
                    still = (run >= cfg.still_frames) & self._still_ok
                if cfg.zupt_min_samples > 0:
                    zero_v = (run >= cfg.zupt_frames) & self._still_ok
            ref = None  # the stride pair's world reference (stride_weight): the fused neck
            if cfg.stride_weight > 0 and joints_world is not None:
                nk = sk.J["neck"]
                J = np.asarray(joints_world, dtype=float)
                if J.shape == (sk.K, 3) and (joints_valid is None or bool(joints_valid[nk])):
                    ref = J[nk]
            dt = None if self.fps is None else 1.0 / self.fps
            for i, c in enumerate(self.calibrators):
                c.add_gravity(f_global[i], bool(still[i]), bool(zero_v[i]), ref, dt)
            if cfg.acc_pair_weight > 0 and self._acc_ok.any():
                self._acc_pairs(joints_world, joints_valid, f_global)
            if self._cycles is not None:  # gait-cycle closures (cycle_match_deg)
                idx = np.flatnonzero(self._cycle_ok)
                sums, n = self._cycles.step(R_I[idx], f_global[idx])
                for j in np.flatnonzero(n):
                    self.calibrators[idx[j]].add_cycle(sums[j], int(n[j]))
        else:
            if self._stillness is not None:
                self._stillness.step(R_I, None)  # keeps the turn rate to the next frame
            if self._cycles is not None:  # no sums across a frame without acceleration
                self._cycles.reset()
            self._acc_hist = []  # nor second differences (acc_pair_weight)
        hw = self.config.hinge_weight
        if root_rot is not None and hw > 0 and self._hinge.any():
            Rr = np.asarray(root_rot, dtype=float)
            if Rr.shape == (3, 3) and np.all(np.isfinite(Rr)):
                x_I = np.einsum("sij,skj,k->si", R_I, self.R_bone_sensor, np.array([1.0, 0, 0]))
                for i in np.flatnonzero(self._hinge):
                    self.calibrators[i].add_axis_pair(x_I[i], self._hinge_sign[i] * Rr[:, 0], hw)
        d_V = np.full((S, 3), np.nan)
        used = np.zeros(S, dtype=bool)
        if joints_world is not None:
            d_V, ok = self._visual_directions(joints_world, joints_valid, joint_conf, bone_lengths)
            for i in np.flatnonzero(ok):
                self.calibrators[i].update(d_I[i], d_V[i])
                used[i] = True
        R_W = self.R_W
        return ImuCalibResult(
            sites=self.sites, bones=self.bones, R_W=R_W,
            R_world_bone=bone_rotation_from_imu(R_W, R_I, self.R_bone_sensor),
            d_I=d_I, d_V=d_V, used=used,
            n_clusters=np.array([c.n_clusters for c in self.calibrators]),
            n_samples=np.array([c.n_samples for c in self.calibrators]),
            spread=np.array([c.spread for c in self.calibrators]),
            elapsed_ms=(time.perf_counter() - t0) * 1e3, R_I=R_I,
        )

    def _visual_directions(self, joints_world, joints_valid, joint_conf, bone_lengths):
        """Unit visual directions (S, 3) of the sensors' bones and which pass the gates."""
        cfg = self.config
        J = np.asarray(joints_world, dtype=float)
        if J.shape != (sk.K, 3):
            raise InputError("joints_world", f"must be (13, 3), got {J.shape}")
        finite = np.isfinite(J).all(-1)
        valid = finite if joints_valid is None else (np.asarray(joints_valid, bool) & finite)
        vec = J[self._tip] - J[self._base]
        with np.errstate(invalid="ignore"):
            length = np.linalg.norm(vec, axis=-1)
            ok = valid[self._tip] & valid[self._base] & (length >= cfg.min_bone_m)
            if bone_lengths is not None:
                expect = np.asarray(bone_lengths, dtype=float)[self._bone_idx]
                ok &= np.abs(length - expect) <= cfg.length_tol * expect
            if joint_conf is not None:
                conf = np.asarray(joint_conf, dtype=float)
                ok &= (conf[self._tip] >= cfg.min_conf) & (conf[self._base] >= cfg.min_conf)
            d_V = vec / length[:, None]
        return np.where(ok[:, None], d_V, np.nan), ok
