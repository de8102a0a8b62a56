"""Input features, targets and training windows of the orientation network (paper 4.5, eq. 11-12).

Per frame t the network sees ``x_t = [r_t, w_t, a_t, v_t * d_t]`` (eq. 12, 72 values, in this
order, each block bone-major):

==========  =======  ===============================================================
slice       size     what
==========  =======  ===============================================================
``0:36``    4 x 9    ``R^N = R_root^T R_i`` of the 4 lower bones (eq. 11), row-major 3x3
``36:48``   4 x 3    angular velocity between ``R^N(t-1)`` and ``R^N(t)``, rad/s, root frame:
                     ``log(R^N(t) R^N(t-1)^T) * fps`` (0 at a sequence's first frame)
``48:60``   4 x 3    the lower bones' sensor acceleration, gravity removed, root frame, m/s^2
``60:72``   4 x 3    ``v * d^N`` of the 4 upper bones: the visual direction in the root frame
                     with v = 1 when seen, else v = 1e-3 and d = (1, 1, 1)
==========  =======  ===============================================================

Lower bones ``LOWER_BONES`` (l_forearm, r_forearm, l_lower_leg, r_lower_leg, the IMU sites
l_wrist, r_wrist, l_ankle, r_ankle), upper bones ``UPPER_BONES`` (l_upper_arm, r_upper_arm,
l_thigh, r_thigh): upper bone k and lower bone k are the same limb. The target ``y_t`` is the 4
upper-bone rotations in the root frame, row-major, 36 values; ``d(R) = R[:, 1]`` (eq. 2) sits at
indices 1, 4, 7 of each 9-block.

Frames (docs/conventions.md). Lower bones: eq. 8, ``R_world_bone = R^W R^I (R^SI)^-1``.
Acceleration: the paper's ``a^S = R^H a^I`` turns a gravity-free acceleration toward the world
by the heading part of the offset. egovip uses the full eq. 8 model instead:
``a_world = R^W R^I acc + g`` with ``acc`` the sensor-frame specific force of ``imu.npz`` and
``g = (0, 0, -9.81)``, i.e. the sensor's world orientation (the one eq. 8 trusts for the bone)
applied to its reading, plus gravity. With a pure-yaw ``R^W`` (a gravity-aligned AHRS) this is
exactly ``R^H`` times the free acceleration; with the simulator's tilted offsets it stays
gravity-free where ``R^H free_acc`` would leak up to ``9.81 sin(tilt)`` of gravity. An error in
the estimated ``R^W`` leaks gravity either way (the augmentation trains with it).

The root rotation ``R_root`` is ``skeleton.root_rotation`` of the (fused) torso joints. In
training it is computed from the true joints and perturbed; the targets are normalised with the
same perturbed root, so ``R_root_est @ y`` is the true world rotation: the network learns to
undo a wrong root from the inertial evidence, and the runtime de-normalisation (eq. 11
inverted) is consistent with the features.

Training-time visual directions (docs/orient_net.md): the true upper-bone direction plus angle
noise; seen when the bone's tip joint and its base joint are each visible in either view (the
stereo rule), minus random drop-out; optionally delayed by a frame or two.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from egovip import geometry as geo
from egovip import skeleton as sk
from egovip.errors import InputError, numeric_array, require_file

log = logging.getLogger(__name__)

#: Gravity in the world frame (z up), m/s^2.
GRAVITY_WORLD = np.array([0.0, 0.0, -9.81])

LOWER_BONES: tuple[str, ...] = ("l_forearm", "r_forearm", "l_lower_leg", "r_lower_leg")
UPPER_BONES: tuple[str, ...] = ("l_upper_arm", "r_upper_arm", "l_thigh", "r_thigh")
#: IMU site of each lower bone.
LOWER_SITES: tuple[str, ...] = ("l_wrist", "r_wrist", "l_ankle", "r_ankle")
#: Indices into ``skeleton.LIMB_BONES`` (the order of ``bone_rot`` (T, 8, 3, 3)).
LOWER_LIMB_IDX = np.array([sk.LIMB_BONES.index(b) for b in LOWER_BONES])
UPPER_LIMB_IDX = np.array([sk.LIMB_BONES.index(b) for b in UPPER_BONES])
UPPER_BASE = sk.LIMB_BONE_BASE[UPPER_LIMB_IDX]
UPPER_TIP = sk.LIMB_BONE_TIP[UPPER_LIMB_IDX]
LOWER_TIP = sk.LIMB_BONE_TIP[LOWER_LIMB_IDX]
#: Left/right counterpart of each of the 4 bones (the same for lower and upper).
BONE4_MIRROR = np.array([1, 0, 3, 2])

WINDOW = 20
"""n of paper 4.5: frames per input sequence."""
N_FEATURES = 72
N_OUTPUTS = 36
ROT = slice(0, 36)
OMEGA = slice(36, 48)
ACC = slice(48, 60)
VIS_DIR = slice(60, 72)
#: The unseen-bone encoding of eq. 12: v = 1e-3 (the paper's "0.1^-3") and d = (1, 1, 1).
UNSEEN_WEIGHT = 1e-3
UNSEEN_DIRECTION = np.array([1.0, 1.0, 1.0])
#: Index of d(R) = R[:, 1] (eq. 2) in a row-major 9-vector.
DIR_IDX = np.array([1, 4, 7])
FEATURE_LAYOUT = (
    "r(4x9 row-major R_root^T R_lower), w(4x3 rad/s root), a(4x3 m/s^2 root), v*d(4x3 root)"
)
#: egovip addition (``OrientNetConfig.body_cues``): 5 values after the 72 of eq. 12.
N_BODY_CUES = 5
BODY_CUES = slice(72, 77)
BODY_CUES_LAYOUT = ("head velocity (3, m/s, root frame), head height over the floor minus the "
                    "wearer's standing height (1, m), hip-centre height over the floor divided by "
                    "the standing height (1)")


# ----------------------------------------------------------------------------- pure features


def lower_bone_inputs(
    quat_wxyz: np.ndarray, acc_sensor: np.ndarray, R_W: np.ndarray, R_bone_sensor: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World rotations and gravity-free world accelerations of IMU-instrumented bones.

    ``quat_wxyz`` (T, S, 4) reported ``R^I``, ``acc_sensor`` (T, S, 3) specific force in the
    sensor frame, ``R_W`` (S, 3, 3) the (estimated) IMU offsets, ``R_bone_sensor`` (S, 3, 3) the
    nominal mounts ``R^SI``. Returns ``R_world_bone`` (T, S, 3, 3) by eq. 8 and ``a_world``
    (T, S, 3) = ``R^W R^I acc + g`` (see the module docstring for why not ``R^H a^I``).
    """
    R_I = geo.quat_wxyz_to_matrix(quat_wxyz)
    R_world_sensor = np.asarray(R_W, dtype=float) @ R_I
    R_world_bone = R_world_sensor @ np.swapaxes(np.asarray(R_bone_sensor, dtype=float), -1, -2)
    a_world = np.einsum("...ij,...j->...i", R_world_sensor, acc_sensor) + GRAVITY_WORLD
    return R_world_bone, a_world


def upper_bone_directions(joints_world: np.ndarray) -> np.ndarray:
    """Unit directions base -> tip (T, 4, 3) of the 4 upper bones from joints (T, 13|17, 3)."""
    return geo.normalize(joints_world[..., UPPER_TIP, :] - joints_world[..., UPPER_BASE, :])


def upper_bone_seen(visibility: np.ndarray) -> np.ndarray:
    """(T, 4) bool: an upper bone is seen when its tip and its base joint are each visible
    (code 0) in either view (the stereo rule). ``visibility`` is (T, 2, 13) codes."""
    vis = np.any(np.asarray(visibility) == 0, axis=-2)  # (T, 13) visible in either view
    return vis[..., UPPER_TIP] & vis[..., UPPER_BASE]


def upper_bone_outside(visibility: np.ndarray) -> np.ndarray:
    """(T, 4) bool: the limb of each upper bone has its middle or end joint (elbow or wrist,
    knee or ankle) outside the field of view of both cameras (code 2 in both views): the
    frames the evaluation's outside-FoV class is made of. ``visibility`` is (T, 2, 13) codes."""
    out = np.all(np.asarray(visibility) == 2, axis=-2)  # (T, 13) outside in both views
    return out[..., UPPER_TIP] | out[..., LOWER_TIP]


def encode_visual(d_root: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """The ``v * d^N`` block (..., 4, 3): the direction where seen, 1e-3 * (1, 1, 1) where not."""
    unseen = UNSEEN_WEIGHT * UNSEEN_DIRECTION
    return np.where(np.asarray(seen, dtype=bool)[..., None], d_root, unseen)


def body_cue_features(
    p_world_head: np.ndarray,
    head_drop_m: np.ndarray,
    hip_ratio: np.ndarray,
    R_world_root: np.ndarray,
    fps: float,
    p_world_head_prev: np.ndarray | None = None,
) -> np.ndarray:
    """The 5 body cues (egovip addition, docs/orient_net.md) over T frames -> (T, 5).

    ``p_world_head`` (T, 3) the headset position (VSLAM), ``head_drop_m`` (T,) its height over
    the floor minus the wearer's standing height (the running quantile of
    ``egovip.vision.depth_scale.WearerHeight``, so about 0 when standing upright and negative
    when crouching or bending), ``hip_ratio`` (T,) the hip centre's height over the floor
    (fused hips) divided by that standing height (a body-size-free leg-flexion cue, ~0.55 when
    standing), ``R_world_root`` (T, 3, 3). The head velocity ``(p(t) - p(t-1)) fps`` is
    turned into the root frame (0 at the first frame unless ``p_world_head_prev`` is given).
    Every cue is heading invariant: velocity in the root frame, heights along the vertical.
    """
    p = np.asarray(p_world_head, float)
    prev = np.concatenate([p[:1] if p_world_head_prev is None
                           else np.asarray(p_world_head_prev, float)[None], p[:-1]], axis=0)
    v_root = np.einsum("tji,tj->ti", np.asarray(R_world_root, float), (p - prev) * fps)
    return np.concatenate([v_root, np.asarray(head_drop_m, float)[:, None],
                           np.asarray(hip_ratio, float)[:, None]], axis=1)


def angular_velocity_root(
    R_N: np.ndarray, fps: float, R_N_prev: np.ndarray | None = None
) -> np.ndarray:
    """``log(R^N(t) R^N(t-1)^T) * fps`` (T, 4, 3) for root-frame rotations (T, 4, 3, 3): the
    bone's angular velocity relative to the root, in the root frame. The first frame uses
    ``R_N_prev`` (4, 3, 3) when given, else gets 0."""
    prev = np.concatenate([R_N[:1] if R_N_prev is None else R_N_prev[None], R_N[:-1]], axis=0)
    return geo.matrix_to_rotvec(R_N @ np.swapaxes(prev, -1, -2)) * fps


def orient_features(
    R_world_lower: np.ndarray,
    a_world_lower: np.ndarray,
    R_world_root: np.ndarray,
    d_world_upper: np.ndarray,
    seen_upper: np.ndarray,
    fps: float,
    R_N_prev: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 11-12 over T frames: (T, 4, 3, 3), (T, 4, 3), (T, 3, 3), (T, 4, 3), (T, 4) -> (T, 72).

    ``R_N_prev`` is the previous frame's ``R^N`` (4, 3, 3) of the lower bones for the angular
    velocity of the first frame (online use); without it that velocity is 0.
    """
    R_root_T = np.swapaxes(R_world_root, -1, -2)
    R_N = R_root_T[:, None] @ R_world_lower
    omega = angular_velocity_root(R_N, fps, R_N_prev)
    a_N = np.einsum("tij,tsj->tsi", R_root_T, a_world_lower)
    d_N = np.einsum("tij,tsj->tsi", R_root_T, d_world_upper)
    T = len(R_N)
    return np.concatenate(
        [R_N.reshape(T, 36), omega.reshape(T, 12), a_N.reshape(T, 12),
         encode_visual(d_N, seen_upper).reshape(T, 12)], axis=1)


def orient_targets(R_world_upper: np.ndarray, R_world_root: np.ndarray) -> np.ndarray:
    """The target ``y_t`` (T, 36): upper-bone rotations (T, 4, 3, 3) in the root frame."""
    R_N = np.swapaxes(R_world_root, -1, -2)[:, None] @ R_world_upper
    return R_N.reshape(len(R_N), 36)


def mirror_features(x: np.ndarray) -> np.ndarray:
    """The features (..., 72 | 77) the mirrored body would give (egovip addition: the mirror
    test-time augmentation, docs/orient_net.md).

    Mirroring the world across the sagittal plane with ``S = diag(-1, 1, 1)`` and swapping left
    and right (docs/conventions.md) turns the root into ``S R_root S`` and every bone into
    ``S R S``, so in the root frame: ``R^N -> S R^N S``; the angular velocity, an axial vector,
    ``w -> -S w``; accelerations and visual directions (polar vectors) ``v -> S v``; the
    unseen code ``1e-3 (1, 1, 1)`` stays as it is; the head velocity ``-> S v``; the two
    heights are unchanged. Limb blocks are swapped (``BONE4_MIRROR``). Mirroring twice is the
    identity (tested, with features computed from a mirrored sequence)."""
    x = np.asarray(x)
    if x.shape[-1] not in (N_FEATURES, N_FEATURES + N_BODY_CUES):
        raise InputError("mirror_features", f"features must be (..., {N_FEATURES} or "
                         f"{N_FEATURES + N_BODY_CUES}), got {x.shape}")
    # all of it but the unseen code is a signed permutation of the columns (_MIRROR_COLS)
    perm, sign = _MIRROR_COLS[x.shape[-1]]
    out = x[..., perm] * sign.astype(x.dtype, copy=False)
    d = x[..., VIS_DIR].reshape(*x.shape[:-1], 4, 3)
    unseen = ~(np.linalg.norm(d, axis=-1) > 0.5)[..., BONE4_MIRROR]  # the skip's own seen test
    if unseen.any():
        vis = out[..., VIS_DIR].reshape(d.shape)
        vis[unseen] = d[..., BONE4_MIRROR, :][unseen]  # 1e-3 (1, 1, 1) stays as it is
        out[..., VIS_DIR] = vis.reshape(*x.shape[:-1], 12)
    return out


def _mirror_columns(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``mirror_features`` as column indices and signs for ``n`` features: ``out[..., k] =
    sign[k] x[..., perm[k]]`` (the seen visual directions; the unseen code is put back)."""
    S = np.array([-1.0, 1.0, 1.0])
    perm, sign = np.arange(n), np.ones(n)
    for b in range(4):
        src = BONE4_MIRROR[b]
        for i in range(3):
            for j in range(3):
                perm[ROT.start + 9 * b + 3 * i + j] = ROT.start + 9 * src + 3 * i + j
                sign[ROT.start + 9 * b + 3 * i + j] = S[i] * S[j]
            for block, s_i in ((OMEGA, -S[i]), (ACC, S[i]), (VIS_DIR, S[i])):
                perm[block.start + 3 * b + i] = block.start + 3 * src + i
                sign[block.start + 3 * b + i] = s_i
    if n == N_FEATURES + N_BODY_CUES:
        sign[BODY_CUES.start] = -1.0  # head velocity x; y, z and the heights keep their values
    return perm, sign


_MIRROR_COLS = {n: _mirror_columns(n) for n in (N_FEATURES, N_FEATURES + N_BODY_CUES)}


def mirror_outputs(y: np.ndarray) -> np.ndarray:
    """Outputs or targets (..., 36) of the mirrored body mapped back (or forth: an
    involution): ``S R S`` per upper bone, left and right swapped (``mirror_features``)."""
    y = np.asarray(y)
    if y.shape[-1] != N_OUTPUTS:
        raise InputError("mirror_outputs", f"outputs must be (..., {N_OUTPUTS}), got {y.shape}")
    S = np.array([-1.0, 1.0, 1.0], dtype=y.dtype)
    R = y.reshape(*y.shape[:-1], 4, 3, 3) * S[:, None] * S
    return R[..., BONE4_MIRROR, :, :].reshape(y.shape)


def decode_output(y: np.ndarray, R_world_root: np.ndarray | None = None) -> np.ndarray:
    """Network outputs (..., 36) -> rotations (..., 4, 3, 3): reshaped, projected to SO(3) by
    SVD, and turned into the world with ``R_world_root`` (..., 3, 3) if given (eq. 11 inverted)."""
    R_N = geo.project_to_so3(np.asarray(y, dtype=float).reshape(*np.shape(y)[:-1], 4, 3, 3))
    if R_world_root is None:
        return R_N
    return np.asarray(R_world_root)[..., None, :, :] @ R_N


def hold_visual(d_world_upper: np.ndarray, seen_upper: np.ndarray,
                hold_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The visual hold over a sequence: (T, 4, 3) world directions and (T, 4) seen flags ->
    the same with every bone that was seen and is not seen now given its last seen direction,
    marked seen, for up to ``hold_frames`` frames (what ``OrientFeatureBuilder`` does online;
    tested equal)."""
    d = np.array(d_world_upper, dtype=float)
    seen = np.array(seen_upper, dtype=bool)
    last, age = np.zeros((4, 3)), np.full(4, _NEVER_SEEN)
    for t in range(len(d)):
        d[t], seen[t], age = _hold_step(d[t], seen[t], last, age, hold_frames)
    return d, seen


#: ``age`` of a bone not seen since the last reset (frames).
_NEVER_SEEN = np.iinfo(np.int64).max // 2


def _hold_step(d: np.ndarray, seen: np.ndarray, last: np.ndarray, age: np.ndarray,
               hold_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame of the visual hold: (4, 3) directions, (4,) seen; ``last`` (4, 3), the last
    seen directions, is updated in place; returns the held directions, the seen flags and the
    new ages (frames since each bone was last seen)."""
    age = np.where(seen, 0, age + 1)
    last[seen] = d[seen]
    held = ~seen & (age <= hold_frames)
    d = np.where(held[:, None], last, d)
    return d, seen | held, age


class OrientFeatureBuilder:
    """Online eq. 11-12: one 72-vector per frame, keeping the previous ``R^N`` for the angular
    velocity (0 on the first frame after ``reset()``, as in ``orient_features``). With
    ``body_cues`` the 5 body cues follow (77 values; ``step`` then needs ``p_world_head``,
    ``head_drop_m`` and ``hip_ratio``).

    ``hold_frames`` (egovip addition, run time only; docs/orient_net.md): an upper bone that was
    seen and is not seen now keeps its last seen world direction, as seen, for up to that many
    frames (expressed in the current root frame), so a detector that loses an elbow for a
    frame or two does not switch the network's visual skip off. 0: the paper's features."""

    def __init__(self, fps: float, body_cues: bool = False, hold_frames: int = 0):
        if not fps > 0:
            raise InputError("OrientFeatureBuilder", f"fps must be positive, got {fps}")
        if not isinstance(hold_frames, int) or hold_frames < 0:
            raise InputError("OrientFeatureBuilder", "hold_frames must be a whole number >= 0, "
                             f"got {hold_frames!r}")
        self.fps = float(fps)
        self.body_cues = bool(body_cues)
        self.hold_frames = hold_frames
        self._R_N_prev: np.ndarray | None = None
        self._p_head_prev: np.ndarray | None = None
        self._d_last = np.zeros((4, 3))
        self._age = np.full(4, _NEVER_SEEN)

    @property
    def n_features(self) -> int:
        return N_FEATURES + (N_BODY_CUES if self.body_cues else 0)

    def reset(self) -> None:
        self._R_N_prev = None
        self._p_head_prev = None
        self._d_last = np.zeros((4, 3))
        self._age = np.full(4, _NEVER_SEEN)  # frames since each bone was last seen

    def step(
        self,
        R_world_lower: np.ndarray,
        a_world_lower: np.ndarray,
        R_world_root: np.ndarray,
        d_world_upper: np.ndarray,
        seen_upper: np.ndarray,
        p_world_head: np.ndarray | None = None,
        head_drop_m: float | None = None,
        hip_ratio: float | None = None,
        imu_features: bool = True,
    ) -> np.ndarray:
        """(4, 3, 3), (4, 3), (3, 3), (4, 3), (4,) [, (3,), float, float] -> (72,) or (77,).

        ``imu_features=False`` leaves the rotation, angular-velocity and acceleration blocks
        at 0 (the caller recomputes them: ``ReconstructorConfig.orient_refeature``); the
        visual block, its hold and the body cues are as always."""
        shapes = {"R_world_lower": (R_world_lower, (4, 3, 3)),
                  "a_world_lower": (a_world_lower, (4, 3)),
                  "R_world_root": (R_world_root, (3, 3)),
                  "d_world_upper": (d_world_upper, (4, 3)),
                  "seen_upper": (seen_upper, (4,))}
        for name, (a, shape) in shapes.items():
            if np.shape(a) != shape:
                raise InputError("OrientFeatureBuilder.step",
                                 f"{name} must be {shape}, got {np.shape(a)}")
        if self.hold_frames:
            d_world_upper, seen_upper, self._age = _hold_step(
                np.asarray(d_world_upper, float), np.asarray(seen_upper, bool), self._d_last,
                self._age, self.hold_frames)
        if imu_features:
            x = orient_features(np.asarray(R_world_lower)[None], np.asarray(a_world_lower)[None],
                                np.asarray(R_world_root)[None], np.asarray(d_world_upper)[None],
                                np.asarray(seen_upper)[None], self.fps, self._R_N_prev)
            self._R_N_prev = (R_world_root.T @ R_world_lower).copy()
        else:
            x = np.zeros((1, N_FEATURES))
            d_N = np.asarray(d_world_upper, float) @ np.asarray(R_world_root, float)
            x[0, VIS_DIR] = encode_visual(d_N, seen_upper).reshape(12)
            self._R_N_prev = None
        if not self.body_cues:
            return x[0]
        cues = {"p_world_head": p_world_head, "head_drop_m": head_drop_m,
                "hip_ratio": hip_ratio}
        for name, v in cues.items():
            if v is None or not np.all(np.isfinite(v)):
                raise InputError("OrientFeatureBuilder.step", f"body cues need a finite {name}, "
                                 f"got {v!r}")
        p = np.asarray(p_world_head, float)
        if p.shape != (3,):
            raise InputError("OrientFeatureBuilder.step", f"p_world_head must be (3,), got {p.shape}")
        b = body_cue_features(p[None], np.array([head_drop_m]), np.array([hip_ratio]),
                              np.asarray(R_world_root)[None], self.fps, self._p_head_prev)
        self._p_head_prev = p.copy()
        return np.concatenate([x[0], b[0]])


# ----------------------------------------------------------------------------- sequences on disk


@dataclass
class OrientSequence:
    """What the orientation network needs of one training sequence (``sequences/<split>/*.npz``).

    Attributes:
        name: file stem.
        fps: frame rate.
        joints_world: (T, 13, 3) true joints.
        R_world_upper: (T, 4, 3, 3) true upper-bone rotations (``UPPER_BONES``).
        visibility: (T, 2, 13) per-view codes.
        quat_wxyz: (T, 4, 4) reported ``R^I`` of the lower-bone IMUs (``LOWER_SITES``).
        acc_sensor: (T, 4, 3) their specific force, sensor frame.
        R_W: (4, 3, 3) their true offsets.
        R_bone_sensor: (4, 3, 3) their nominal mounts.
        p_world_head: (T, 3) the headset positions VSLAM reported (``head_vslam``; the true
            ones where a file has no VSLAM track), for the body cues; None if neither exists.
    """

    name: str
    fps: float
    joints_world: np.ndarray
    R_world_upper: np.ndarray
    visibility: np.ndarray
    quat_wxyz: np.ndarray
    acc_sensor: np.ndarray
    R_W: np.ndarray
    R_bone_sensor: np.ndarray
    p_world_head: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.joints_world)


def _array(data, name: str, path: Path, shape: tuple) -> np.ndarray:
    return numeric_array(data, name, path, shape)


def rig_mounts(dataset_dir: Path | None = None) -> dict[str, np.ndarray]:
    """``R_bone_sensor`` per IMU site: from ``dataset_dir/dataset.json``'s rig when present,
    else the default rig's (the one the dataset builder uses)."""
    from egovip.rig.headset import Rig, default_rig

    manifest = None if dataset_dir is None else Path(dataset_dir) / "dataset.json"
    if manifest is not None and manifest.is_file():
        try:
            d = json.loads(manifest.read_text())
        except json.JSONDecodeError as e:
            raise InputError(manifest, f"not valid JSON ({e.msg})", line=e.lineno) from None
        rig = Rig.from_dict(d["rig"], source=str(manifest)) if "rig" in d else default_rig(imus=8)
    else:
        rig = default_rig(imus=8)
    return {m.site: m.R_bone_sensor for m in rig.imus}


def load_orient_sequence(
    path: str | Path, mounts: dict[str, np.ndarray] | None = None
) -> OrientSequence:
    """Read one ``write_sequence_npz`` file; bad or missing arrays raise InputError naming the
    file and the array."""
    path = require_file(path, "sequence file")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:
        raise InputError(path, f"not a readable .npz file ({type(e).__name__}: {e})") from None
    mounts = rig_mounts() if mounts is None else mounts
    with data:
        if "imu_sites" not in data:
            raise InputError(path, "missing array 'imu_sites'")
        sites = [str(s) for s in data["imu_sites"]]
        missing = [s for s in LOWER_SITES if s not in sites]
        if missing:
            raise InputError(path, f"array 'imu_sites' lacks {', '.join(missing)} "
                                   f"(has {', '.join(sites)})")
        sel = np.array([sites.index(s) for s in LOWER_SITES])
        if "gt_joints" not in data or data["gt_joints"].ndim != 3:
            raise InputError(path, "missing array 'gt_joints' (T, 13, 3)")
        T, S = len(data["gt_joints"]), len(sites)
        if T < 2:
            raise InputError(path, f"array 'gt_joints' has {T} frames; need at least 2")
        fps = float(_array(data, "fps", path, ()))
        if not fps > 0:
            raise InputError(path, f"array 'fps' must be positive, got {fps}")
        joints = _array(data, "gt_joints", path, (T, sk.K, 3))
        bone_rot = _array(data, "gt_bone_rot", path, (T, len(sk.LIMB_BONES), 3, 3))
        vis = _array(data, "gt_visibility", path, (T, 2, sk.K)).astype(np.int8)
        quat = _array(data, "imu_quat", path, (T, S, 4))[:, sel]
        acc = _array(data, "imu_acc", path, (T, S, 3))[:, sel]
        R_W = _array(data, "gt_imu_offsets", path, (S, 3, 3))[sel]
        head_key = next((k for k in ("head_vslam", "gt_T_world_head") if k in data), None)
        p_head = (None if head_key is None
                  else _array(data, head_key, path, (T, 4, 4))[:, :3, 3])
    norm = np.linalg.norm(quat, axis=-1)
    if np.abs(norm - 1.0).max() > 1e-3:
        raise InputError(path, "array 'imu_quat' holds a non-unit quaternion")
    try:
        R_bs = np.stack([mounts[s] for s in LOWER_SITES])
    except KeyError as e:
        raise InputError(path, f"no IMU mount for site {e.args[0]}") from None
    return OrientSequence(name=path.stem, fps=fps, joints_world=joints,
                          R_world_upper=bone_rot[:, UPPER_LIMB_IDX], visibility=vis,
                          quat_wxyz=quat / norm[..., None], acc_sensor=acc, R_W=R_W,
                          R_bone_sensor=R_bs, p_world_head=p_head)


def load_split(data_dir: str | Path, split: str) -> list[OrientSequence]:
    """Every sequence of ``data_dir/sequences/<split>/`` (sorted by name; may be empty)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(data_dir, "dataset folder not found")
    mounts = rig_mounts(data_dir)
    files = sorted((data_dir / "sequences" / split).glob("*.npz"))
    return [load_orient_sequence(f, mounts) for f in files if not f.name.endswith(".partial.npz")]


# ----------------------------------------------------------------------------- augmentation


@dataclass
class OrientAugmentConfig:
    """How training inputs are corrupted (docs/orient_net.md). Every random rotation is drawn
    in a body-attached frame (sensor global, bone, root), so the features stay invariant to a
    heading rotation of the whole sequence even with augmentation on."""

    offset_error_deg: float = 4.0
    """Largest angle of the error of the estimated IMU offset R^W (uniform angle, random axis,
    per sensor and sequence pass)."""
    root_bias_deg: float = 2.0
    """Std per axis of a constant error of R_root per sequence pass (fused torso joints)."""
    root_noise_deg: float = 1.0
    """Std per axis of a slowly varying (0.5 s) R_root error (the fused torso joints are
    temporally smoothed, so their error is not white)."""
    lower_noise_deg: float = 0.1
    """Std per axis of white per-frame error on the calibrated lower bones, on top of the
    simulated AHRS error (white noise enters the angular velocity as ~40 x its angle at 30 fps)."""
    acc_noise_m_s2: float = 0.2
    """Std of white acceleration noise per axis (on top of the simulated sensor noise)."""
    dir_noise_deg: tuple[float, float] = (3.0, 8.0)
    """Range of the per-sequence std (per axis, perpendicular to the bone) of white visual
    direction noise; the mean angle error is ~1.25 std."""
    dir_smooth_deg: float = 2.0
    """Std of a slowly varying (0.5 s) visual direction error, per axis."""
    drop_prob: float = 0.1
    """Probability that a seen upper bone is dropped in a frame (detector miss)."""
    burst_rate_hz: float = 0.3
    """Rate of drop-out bursts (0.2-1.5 s, one bone) per bone."""
    outlier_prob: float = 0.01
    """Probability that a seen direction is a gross outlier (15-45 degrees off)."""
    max_visual_lag: int = 1
    """Temporal jitter: the visual stream lags the IMUs by 0..max_visual_lag frames per pass."""
    repeat_prob: float = 0.01
    """Temporal jitter: probability that a frame's IMU reading repeats the previous one."""
    window_blind_prob: float = 0.15
    """Probability that a training window has no visual input at all (IMU-only mode)."""
    limb_rotation_prob: float = 0.5
    """Probability per limb and pass that the whole limb (upper and lower bone, their
    accelerations and visual directions) is turned by a constant random rotation about its
    root-frame base: new limb poses with the same elbow/knee motion, so that the network learns
    to follow the visual direction rather than memorise poses."""
    arm_rotation_deg: float = 60.0
    """Largest angle of that rotation for the arms (uniform angle, random axis)."""
    leg_rotation_deg: float = 20.0
    """Largest angle of that rotation for the legs."""
    hip_height_bias_m: float = 0.02
    """Body cues only: std of a constant error of the hip-centre height per sequence pass (the
    fused hips' error)."""
    hip_height_noise_m: float = 0.015
    """Body cues only: std of a slowly varying (0.5 s) hip-height error."""
    speed_range: tuple[float, float] = (1.0, 1.0)
    """Time warp (egovip addition): per sequence pass the motion is replayed at a speed factor
    drawn uniformly from this range (``time_warp``: poses resampled, accelerations scaled by
    the speed squared). (1, 1): off."""
    hold_frames: int = 0
    """The run-time visual hold (``OrientFeatureBuilder.hold_frames``) applied to the training
    inputs after the drop-outs (``hold_visual``), so the network learns from what the
    Reconstructor feeds it. 0: off (the networks shipped before session 11)."""

    def __post_init__(self) -> None:
        lo, hi = self.speed_range
        if not 0.0 < lo <= hi:
            raise InputError("speed_range", f"must be 0 < low <= high, got {self.speed_range}")

    @classmethod
    def clean(cls) -> OrientAugmentConfig:
        """No corruption at all (true R^W and root, exact directions, stereo visibility only)."""
        return cls(offset_error_deg=0.0, root_bias_deg=0.0, root_noise_deg=0.0, lower_noise_deg=0.0,
                   acc_noise_m_s2=0.0, dir_noise_deg=(0.0, 0.0), dir_smooth_deg=0.0, drop_prob=0.0,
                   burst_rate_hz=0.0, outlier_prob=0.0, max_visual_lag=0, repeat_prob=0.0,
                   window_blind_prob=0.0, limb_rotation_prob=0.0, hip_height_bias_m=0.0,
                   hip_height_noise_m=0.0)


@dataclass
class SequenceFeatures:
    """Features of one sequence pass: x (T, 72) float32, y (T, 36) float32 targets, seen
    (T, 4) bool (visual input given at that frame), R_world_root (T, 3, 3) the root used,
    outside (T, 4) bool: the limb's middle or end joint (elbow or wrist, knee or ankle) is
    outside both cameras' fields of view in the truth (``upper_bone_outside``)."""

    x: np.ndarray
    y: np.ndarray
    seen: np.ndarray
    R_world_root: np.ndarray
    outside: np.ndarray | None = None


def _small_rotations(rng: np.random.Generator, shape: tuple, std_deg: float) -> np.ndarray:
    return geo.rotvec_to_matrix(np.radians(std_deg) * rng.standard_normal((*shape, 3)))


def _smooth_series(
    rng: np.random.Generator, T: int, dims: tuple, fps: float, tau_s: float
) -> np.ndarray:
    """Unit-variance noise (T, *dims) smoothed over ~tau_s (Gauss-Markov, started stationary)."""
    phi = float(np.exp(-1.0 / (fps * tau_s)))
    out = np.empty((T, *dims))
    out[0] = rng.standard_normal(dims)
    drive = np.sqrt(1.0 - phi**2) * rng.standard_normal((T, *dims))
    for t in range(1, T):
        out[t] = phi * out[t - 1] + drive[t]
    return out


def _perturb_directions(d: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Turn unit vectors d (..., 3) by noise (..., 3) radians (its part perpendicular to d)."""
    perp = noise - np.sum(noise * d, axis=-1, keepdims=True) * d
    return geo.normalize(d + np.tan(np.minimum(np.linalg.norm(perp, axis=-1, keepdims=True), 1.4))
                         * geo.normalize(perp))


def _limb_rotations(rng: np.random.Generator, aug: OrientAugmentConfig) -> np.ndarray | None:
    """(4, 3, 3) root-frame rotations of the 4 limbs (identity where not drawn), or None."""
    if aug.limb_rotation_prob <= 0:
        return None
    max_deg = np.array([aug.arm_rotation_deg] * 2 + [aug.leg_rotation_deg] * 2)
    on = rng.uniform(size=4) < aug.limb_rotation_prob
    angle = np.radians(max_deg) * rng.uniform(size=4) * on
    return geo.rotvec_to_matrix(geo.normalize(rng.standard_normal((4, 3))) * angle[:, None])


def _drop_bursts(rng: np.random.Generator, T: int, fps: float, rate_hz: float) -> np.ndarray:
    """(T, 4) bool: frames inside random drop-out bursts."""
    out = np.zeros((T, 4), dtype=bool)
    if rate_hz <= 0:
        return out
    for b in range(4):
        for _ in range(rng.poisson(rate_hz * T / fps)):
            start = int(rng.integers(0, T))
            out[start : start + int(rng.uniform(0.2, 1.5) * fps), b] = True
    return out


def time_warp(seq: OrientSequence, speed: float) -> OrientSequence:
    """The sequence replayed ``speed`` times faster (``speed`` < 1: slower), at the same frame
    rate: frame k shows the motion at source frame ``k * speed``. Joints and the head track are
    interpolated linearly, rotations by slerp, visibility taken from the nearest frame; the
    sensors' gravity-free world accelerations (``R^W R^I acc + g``) are interpolated and scaled
    by ``speed ** 2`` and turned back into specific force in the resampled sensor frames, so
    gravity stays gravity. ``speed == 1`` returns the sequence unchanged."""
    if speed == 1.0:
        return seq
    if not speed > 0:
        raise InputError("speed", f"must be positive, got {speed}")
    T = seq.n_frames
    t_src = np.arange(T, dtype=float)
    t_new = np.arange(0.0, T - 1 + 1e-9, speed)
    if len(t_new) < 2:
        t_new = np.array([0.0, float(T - 1)])
    i0 = np.minimum(np.floor(t_new).astype(int), T - 2)
    w = (t_new - i0)[:, None]

    def lerp(a: np.ndarray) -> np.ndarray:
        wb = w.reshape(w.shape + (1,) * (a.ndim - 2))
        return (1.0 - wb) * a[i0] + wb * a[i0 + 1]

    R_I_src = geo.quat_wxyz_to_matrix(seq.quat_wxyz)                        # (T, 4, 3, 3)
    a_world = np.einsum("tsij,tsj->tsi", seq.R_W[None] @ R_I_src, seq.acc_sensor) + GRAVITY_WORLD
    R_I = geo.slerp_rotations(t_src, R_I_src, t_new)
    R_ws_new = seq.R_W[None] @ R_I
    acc = np.einsum("tsji,tsj->tsi", R_ws_new, speed ** 2 * lerp(a_world) - GRAVITY_WORLD)
    near = np.rint(t_new).astype(int)
    return dataclasses.replace(
        seq, joints_world=lerp(seq.joints_world),
        R_world_upper=geo.slerp_rotations(t_src, seq.R_world_upper, t_new),
        visibility=seq.visibility[near], quat_wxyz=geo.matrix_to_quat_wxyz(R_I), acc_sensor=acc,
        p_world_head=None if seq.p_world_head is None else lerp(seq.p_world_head))


def sequence_features(
    seq: OrientSequence,
    aug: OrientAugmentConfig | None = None,
    rng: np.random.Generator | None = None,
    body_cues: bool = False,
) -> SequenceFeatures:
    """One pass of eq. 11-12 over a sequence with fresh random corruption (``aug``; None: clean).
    With ``body_cues`` the 5 body cues follow (77 values): the VSLAM head track, its drop below
    the online standing height (``WearerHeight``, floor z = 0) and the true hip-centre height
    with a constant and a slow error (``hip_height_bias_m``, ``hip_height_noise_m``) over it."""
    aug = aug or OrientAugmentConfig.clean()
    rng = rng or np.random.default_rng(0)
    if aug.speed_range != (1.0, 1.0):
        seq = time_warp(seq, float(rng.uniform(*aug.speed_range)))
    T, fps = seq.n_frames, seq.fps

    # Lower bones: eq. 8 with an estimated offset R^W exp(e) (e in the sensor's global frame).
    ang = np.radians(aug.offset_error_deg) * rng.uniform(0.0, 1.0, size=4)
    E = geo.rotvec_to_matrix(geo.normalize(rng.standard_normal((4, 3))) * ang[:, None])
    quat, acc = seq.quat_wxyz, seq.acc_sensor
    if aug.repeat_prob > 0:
        src = np.arange(T)
        rep = np.flatnonzero(rng.uniform(size=T) < aug.repeat_prob)
        src[rep[rep > 0]] -= 1
        quat, acc = quat[src], acc[src]
    if aug.acc_noise_m_s2 > 0:
        acc = acc + aug.acc_noise_m_s2 * rng.standard_normal(acc.shape)
    R_lower, a_lower = lower_bone_inputs(quat, acc, seq.R_W @ E, seq.R_bone_sensor)
    if aug.lower_noise_deg > 0:
        R_lower = R_lower @ _small_rotations(rng, (T, 4), aug.lower_noise_deg)

    # Root: the torso rule of skeleton.root_rotation, with a constant and a slow error.
    R_root = sk.root_rotation(seq.joints_world)
    R_upper, d_world_true = seq.R_world_upper, upper_bone_directions(seq.joints_world)
    Q = _limb_rotations(rng, aug)
    if Q is not None:  # turn limbs about their base, in the (true) root frame
        Q_world = R_root[:, None] @ Q[None] @ np.swapaxes(R_root, -1, -2)[:, None]  # (T, 4, 3, 3)
        R_lower, R_upper = Q_world @ R_lower, Q_world @ R_upper
        a_lower = np.einsum("tsij,tsj->tsi", Q_world, a_lower)
        d_world_true = np.einsum("tsij,tsj->tsi", Q_world, d_world_true)
    if aug.root_bias_deg > 0 or aug.root_noise_deg > 0:
        bias = np.radians(aug.root_bias_deg) * rng.standard_normal(3)
        slow = np.radians(aug.root_noise_deg) * _smooth_series(rng, T, (3,), fps, 0.5)
        R_root = R_root @ geo.rotvec_to_matrix(bias + slow)

    # Visual upper-bone directions: truth + noise (in the root frame), stereo rule, drop-out.
    R_root_T = np.swapaxes(R_root, -1, -2)
    d_N = np.einsum("tij,tsj->tsi", R_root_T, d_world_true)
    sigma = np.radians(rng.uniform(*aug.dir_noise_deg))
    noise = sigma * rng.standard_normal((T, 4, 3))
    if aug.dir_smooth_deg > 0:
        noise += np.radians(aug.dir_smooth_deg) * _smooth_series(rng, T, (4, 3), fps, 0.5)
    outlier = rng.uniform(size=(T, 4)) < aug.outlier_prob
    if outlier.any():
        big = geo.normalize(rng.standard_normal((T, 4, 3))) * np.radians(
            rng.uniform(15.0, 45.0, size=(T, 4, 1)))
        noise = np.where(outlier[..., None], big, noise)
    d_N = _perturb_directions(d_N, noise)
    seen = upper_bone_seen(seq.visibility)
    seen &= rng.uniform(size=(T, 4)) >= aug.drop_prob
    seen &= ~_drop_bursts(rng, T, fps, aug.burst_rate_hz)
    lag = int(rng.integers(0, aug.max_visual_lag + 1)) if aug.max_visual_lag > 0 else 0
    if lag:
        src = np.maximum(np.arange(T) - lag, 0)
        d_N, seen = d_N[src], seen[src]
    d_world = np.einsum("tij,tsj->tsi", R_root, d_N)
    if aug.hold_frames > 0:
        d_world, seen = hold_visual(d_world, seen, aug.hold_frames)

    x = orient_features(R_lower, a_lower, R_root, d_world, seen, fps)
    if body_cues:
        x = np.concatenate([x, _sequence_body_cues(seq, aug, rng, R_root)], axis=1)
    y = orient_targets(R_upper, R_root)
    return SequenceFeatures(x=x.astype(np.float32), y=y.astype(np.float32), seen=seen,
                            R_world_root=R_root, outside=upper_bone_outside(seq.visibility))


def _sequence_body_cues(seq: OrientSequence, aug: OrientAugmentConfig,
                        rng: np.random.Generator, R_root: np.ndarray) -> np.ndarray:
    from egovip.vision.depth_scale import WearerHeight

    if seq.p_world_head is None:
        raise InputError(seq.name, "body cues need the headset track (head_vslam or "
                                   "gt_T_world_head); rebuild the dataset")
    T = seq.n_frames
    z_head = seq.p_world_head[:, 2]
    H = np.array([np.nan if h is None else h for h in WearerHeight().series(z_head)])
    hip_z = seq.joints_world[:, [sk.J["l_hip"], sk.J["r_hip"]], 2].mean(1)
    if aug.hip_height_bias_m > 0 or aug.hip_height_noise_m > 0:
        hip_z = (hip_z + aug.hip_height_bias_m * rng.standard_normal()
                 + aug.hip_height_noise_m * _smooth_series(rng, T, (), seq.fps, 0.5))
    return body_cue_features(seq.p_world_head, z_head - H, hip_z / H, R_root, seq.fps)


# ----------------------------------------------------------------------------- windows


def window_indices(n_frames: int, window: int = WINDOW) -> np.ndarray:
    """(T, window) frame indices of the window ending at each frame, the first frame repeated
    before the sequence starts (the online network's padding)."""
    t = np.arange(n_frames)[:, None] + np.arange(-window + 1, 1)[None]
    return np.maximum(t, 0)


@dataclass
class OrientBatch:
    """A batch of windows: x (B, n, 72), y (B, 36) the last frame's target, seen (B, 4) the
    last frame's visual input flag (the eq. 13 weights v_i), outside (B, 4) float: 1 where the
    last frame's limb is outside the fields of view (``upper_bone_outside``)."""

    x: torch.Tensor
    y: torch.Tensor
    seen: torch.Tensor
    outside: torch.Tensor | None = None


@dataclass
class OrientWindowDataset(Dataset):
    """Every 20-frame window of a list of sequences (one per frame, padded at the start).

    Features are recomputed per pass with fresh corruption: ``set_epoch(e)`` draws pass e from
    ``(seed, e)`` (train), a fixed pass for evaluation (``fixed=True``: ``set_epoch`` is a
    no-op after the first call). ``get_batch(indices)`` is the fast batched path the trainer
    uses; ``dataset[i]`` gives one window as a dict of tensors (``x``, ``y``, ``seen``).
    """

    sequences: Sequence[OrientSequence]
    augment: OrientAugmentConfig = field(default_factory=OrientAugmentConfig)
    seed: int = 0
    window: int = WINDOW
    fixed: bool = False
    body_cues: bool = False

    def __post_init__(self) -> None:
        if not self.sequences:
            raise InputError("OrientWindowDataset", "no sequences")
        fps = {s.fps for s in self.sequences}
        if len(fps) > 1:
            raise InputError("OrientWindowDataset", f"sequences have different fps: {sorted(fps)}")
        self.fps = fps.pop()
        self._epoch: int | None = None
        self._rng = np.random.default_rng(self.seed)
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        if self._epoch is not None and (self.fixed or epoch == self._epoch):
            return
        self._epoch = epoch
        root = np.random.SeedSequence([self.seed, epoch])
        rngs = [np.random.default_rng(s) for s in root.spawn(len(self.sequences) + 1)]
        parts = [sequence_features(s, self.augment, r, self.body_cues)
                 for s, r in zip(self.sequences, rngs)]
        self._rng = rngs[-1]
        # Windows index this pass's frames (a time-warped pass has its own lengths).
        lengths = [len(p.x) for p in parts]
        starts = np.cumsum([0] + lengths)
        self._idx = np.concatenate([window_indices(n, self.window) + o
                                    for n, o in zip(lengths, starts[:-1])])
        self.x = np.concatenate([p.x for p in parts])
        self.y = np.concatenate([p.y for p in parts])
        self.seen = np.concatenate([p.seen for p in parts])
        self.outside = np.concatenate([p.outside for p in parts])
        self.R_world_root = np.concatenate([p.R_world_root for p in parts])

    def __len__(self) -> int:
        return len(self._idx)

    def window_arrays(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x (B, n, 72), y (B, 36), seen (B, 4) numpy arrays, with window-level blinding."""
        rows = self._idx[np.asarray(indices)]
        x = self.x[rows]
        last = rows[:, -1]
        y, seen = self.y[last], self.seen[last].copy()
        if self.augment.window_blind_prob > 0:
            blind = self._rng.uniform(size=len(rows)) < self.augment.window_blind_prob
            if blind.any():
                x[blind, :, VIS_DIR] = UNSEEN_WEIGHT
                seen[blind] = False
        return x, y, seen

    def outside_at(self, indices: np.ndarray) -> np.ndarray:
        """(B, 4) bool ``upper_bone_outside`` of the windows' last frames."""
        return self.outside[self._idx[np.asarray(indices)][:, -1]]

    def get_batch(self, indices: np.ndarray) -> OrientBatch:
        x, y, seen = self.window_arrays(indices)
        outside = self.outside_at(indices)
        return OrientBatch(torch.from_numpy(x), torch.from_numpy(y),
                           torch.from_numpy(seen.astype(np.float32)),
                           torch.from_numpy(outside.astype(np.float32)))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        b = self.get_batch(np.array([i]))
        return {"x": b.x[0], "y": b.y[0], "seen": b.seen[0]}

    def feature_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-feature mean and std (72,) of the current pass (std floored at 1e-2)."""
        return self.x.mean(0), np.maximum(self.x.std(0), 1e-2)
