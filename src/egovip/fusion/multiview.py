"""Temporally and multi-view consistent 3D joints (paper 4.3), online.

Per frame, the joint detector (paper 4.2) gives for each view c and joint j a pixel ``p_c``,
a depth ``d_c`` (range from the optical centre, m), a confidence, a visibility flag and the
back-projected point ``p_head`` (:class:`DetectionFrame`). :class:`MultiViewFusion` turns them
into one 3D position per joint in the headset frame, then in the world with ``T_world_head``:

1. **Temporal filter** (4.3): a view's raw detection of joint j is dropped when the direction
   of the bone ending at j (from the previous frame's fused parent to the raw point) turns
   by more than ``max_bone_change_deg`` = 30 deg from the previous frame's bone direction.
   Bones shorter than ``filter_min_bone_m`` (the pelvis, 10 cm, whose direction a 3 cm
   depth error turns by ~17 deg) get a jump gate instead (``short_bone_gate_m`` from the
   previous position). Additions (docs/fusion.md): views that agree with each other within
   ``agree_m`` are kept even when they turn faster (a real fast motion, seen twice); a
   joint's last estimate stays the reference for ``hold_frames`` frames while it is not
   seen; and a joint whose detections were all dropped for ``max_reject_frames`` frames in
   a row is re-acquired, so one bad previous estimate cannot lock a joint out for ever.
2. **Per-joint energy** (4.3), over X in the headset frame::

       E = E_proj + w_d E_dep + w_l E_len + w_t E_temp
       E_proj = sum_c ||p_c - proj_c(X)||       (pixels)
       E_dep  = sum_c |d_c - ||X - o_c|| |       (m; o_c the optical centre, the range)
       E_len  = | l - ||X_p - X|| |              (m; X_p the parent, l the bone length)
       E_temp = ||X_{t-1} - X||                  (m; X_{t-1} in the previous headset frame)

   with the paper's weights per group (``JointWeights``): torso (neck, shoulders, hips)
   w_d = 1, w_l = 0, w_t = 10; arms w_d = 2, w_l = 2, w_t = 1; legs w_d = 1, w_l = 5, w_t = 2.
   **Squared or not.** Taken literally, a sum of unsquared norms is minimised at a weighted
   median: with w_t = 10 > 2 w_d the torso would never leave X_{t-1} along the camera rays.
   The default (``norm="squared"``) squares every term (least squares) and makes the per-view
   measurement terms robust with a Cauchy kernel (IRLS weights ``1 / (1 + (e / c)^2)``,
   scales ``robust_px`` and ``robust_depth_m``) against outliers that pass the filter.
   ``norm="unsquared"`` minimises the paper's literal sum of norms by IRLS (weights
   ``1 / max(|r|, eps)``), for comparison.
   **Units.** The paper writes the projection term in pixels and the others in metres.
   Squared, that makes 1 px cost what 1 m of depth costs: the pixels then also decide the
   depth along the rays, through the 14 cm stereo baseline, and one outlying view can pull
   a joint far away (measured: 36.5 mm mean error on simulated detections,
   against 11.5 mm with the default). So by default (``proj_unit="rad"``) each pixel residual
   is divided by the focal length, making it an angle: a joint's lateral position then
   weighs ``proj_weight / d^2`` per square metre at range d, as precise as the pixels make
   it (a near neck far more than a far ankle), while depth, length and temporal terms keep
   the paper's relative weights in metres. ``proj_weight`` = 3 is ``(sigma_depth /
   sigma_angle)^2`` for 3 cm and 2 px errors, and was measured best (docs/fusion.md).
   ``proj_unit="m"`` (the angle times the measured range) and ``"px"`` (the paper's
   literal balance) are there for comparison.
   A few Gauss-Newton iterations with the analytic fisheye Jacobian
   (:func:`project_with_jacobian`), started from the accepted raw point nearest the previous
   estimate. The length term needs the parent: ``schedule="joint"`` (default) solves every
   joint at once, each iteration taking the parents' current iterate (a Jacobi sweep);
   ``"levels"`` solves parents first, in three vectorised levels: the torso (neck,
   shoulders, hips, which have w_l = 0 so do not depend on one another), then elbows and
   knees, then wrists and ankles. Both have the same fixed points; the sweep makes a third
   of the numpy calls.
3. **Bone lengths** (4.3): initialised from a body model's rest lengths scaled by the ratio
   of the detected spine length to the model's, then the running mean of new measurements
   (raw detections against the fused parent, gated to ``length_gate`` of the current value;
   the mean's count is capped at ``length_window``, so it forgets slowly). egovip addition
   (``length_prior``): a bone with fewer than ``length_prior_count`` measurements takes the
   body-model prior's conditional mean given the measured bones (``fusion.bone_prior``), and
   in a measured bone's running mean the prior's value counts ``length_prior_weight`` times.
4. Joints that no view detected are not estimated (``valid`` False, NaN): the body fit fills
   them by forward kinematics (4.6) and feeds the full set back as the next frame's
   ``X_{t-1}`` (``step(..., prev_joints_world=...)``).

:func:`triangulate_direct` is the comparison of paper figure 7e: rays of both views
intersected in the least-squares sense (one view: its back-projected point), no filter, no
priors. :func:`simulated_detections` makes detector-like input from ground truth.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.geometry import invert_T, normalize

log = logging.getLogger(__name__)

#: The parent (base joint) of each of the 13 joints in ``skeleton.EXT_JOINTS`` indices:
#: the base of the bone that ends at the joint (neck and hips: the root, the hip centre).
PARENT = np.array([sk.BONE_BASE[list(sk.BONE_TIP).index(j)] for j in range(sk.K)])
#: The bone (``skeleton.BONES`` index) ending at each of the 13 joints.
BONE_OF_JOINT = np.array([list(sk.BONE_TIP).index(j) for j in range(sk.K)])
_SPINE = sk.B["spine"]
#: Solve order: three levels, parents before children.
LEVELS: tuple[tuple[str, ...], ...] = (
    ("neck", "l_shoulder", "r_shoulder", "l_hip", "r_hip"),
    ("l_elbow", "r_elbow", "l_knee", "r_knee"),
    ("l_wrist", "r_wrist", "l_ankle", "r_ankle"),
)
_LEVEL_IDX = tuple(np.array([sk.J[n] for n in lvl]) for lvl in LEVELS)
_HIPS = np.array([sk.J["l_hip"], sk.J["r_hip"]])
_IS_TORSO = np.isin(np.arange(sk.K), _LEVEL_IDX[0])


# ----------------------------------------------------------------------------- detections
@dataclass
class DetectionFrame:
    """One frame of joint detections, C views (``rig`` camera order of the fusion config).

    Attributes:
        px: (C, 13, 2) pixel of each joint (OpenCV pixel coordinates).
        depth: (C, 13) range from the optical centre, m.
        conf: (C, 13) detector confidence.
        visible: (C, 13) bool, the detector's visibility decision; values of joints that are
            not visible are ignored (they may be NaN).
        p_head: (C, 13, 3) the back-projected point (pixel ray times depth) in the headset frame.
    """

    px: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    visible: np.ndarray
    p_head: np.ndarray

    def __post_init__(self) -> None:
        src = "detections"
        self.visible = np.asarray(self.visible, dtype=bool)
        if self.visible.ndim != 2 or self.visible.shape[1] != sk.K:
            raise InputError(src, f"visible must be (C, {sk.K}), got {self.visible.shape}")
        C = self.visible.shape[0]
        for name, shape in (("px", (C, sk.K, 2)), ("depth", (C, sk.K)), ("conf", (C, sk.K)),
                            ("p_head", (C, sk.K, 3))):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != shape:
                raise InputError(src, f"{name} must be {shape}, got {a.shape}")
            bad = self.visible & ~np.isfinite(a.reshape(C, sk.K, -1)).all(-1)
            if np.any(bad):
                c, j = np.argwhere(bad)[0]
                raise InputError(src, f"{name} of visible joint {sk.JOINTS[j]!r} in view {c} "
                                 "is not finite")
            setattr(self, name, a)
        if np.any(self.depth[self.visible] <= 0):
            raise InputError(src, "depth of a visible joint is not positive")

    @property
    def n_views(self) -> int:
        return self.visible.shape[0]

    @classmethod
    def from_pixels(cls, px, depth, conf, visible, cameras: Sequence) -> DetectionFrame:
        """Detections from pixels and depths alone: ``p_head`` by back-projection through
        each camera (``T_head_cam @ (unproject(px) * depth)``)."""
        px = np.asarray(px, dtype=float)
        depth = np.asarray(depth, dtype=float)
        if len(cameras) != px.shape[0]:
            raise InputError("detections", f"{px.shape[0]} views but {len(cameras)} cameras")
        p_head = np.stack([backproject(cam, px[c], depth[c]) for c, cam in enumerate(cameras)])
        return cls(px, depth, conf, visible, p_head)


def backproject(cam, px: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Headset-frame points (..., 3) of pixels (..., 2) at ranges (...) from camera ``cam``."""
    with np.errstate(invalid="ignore"):
        p_cam = cam.unproject(px) * np.asarray(depth, dtype=float)[..., None]
    T = cam.T_head_cam
    return p_cam @ T[:3, :3].T + T[:3, 3]


def simulated_detections(
    capture_gt: Mapping[str, np.ndarray],
    rig,
    rng: np.random.Generator | int | None = None,
    px_noise: float = 2.0,
    depth_noise: float = 0.03,
    miss_rate: float = 0.05,
    outlier_rate: float = 0.02,
    views: Sequence[str] = ("left", "right"),
) -> list[DetectionFrame]:
    """Detector-like input from ground truth, one :class:`DetectionFrame` per frame.

    A joint is detected in a view when the capture labels it visible there (code 0) and a
    draw against ``miss_rate`` keeps it. Detected values are the true projection plus
    Gaussian pixel noise (std ``px_noise`` per axis) and the true range plus Gaussian noise
    (std ``depth_noise`` m); ``outlier_rate`` of the detections are gross errors instead:
    half take another joint's pixel and depth (a confused joint, left/right most often),
    half are displaced by 15 to 60 px and scaled in depth by 0.6 to 1.4. Confidences are
    uniform in [0.3, 1] for detections (outliers alike) and in [0, 0.05] otherwise. Values of
    undetected joints are NaN.

    Args:
        capture_gt: ground-truth arrays with ``joints`` (T, 13, 3) world, ``visibility``
            (T, C, 13) and ``T_world_head`` (T, 4, 4) (the true headset poses).
        rig: the capture's rig (``egovip.rig.Rig``); ``views`` name its cameras.
        rng: a Generator or a seed.
    """
    for key in ("joints", "visibility", "T_world_head"):
        if key not in capture_gt:
            raise InputError("groundtruth", f"simulated_detections needs '{key}'")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    joints = np.asarray(capture_gt["joints"], dtype=float)
    vis = np.asarray(capture_gt["visibility"])
    T_wh = np.asarray(capture_gt["T_world_head"], dtype=float)
    T = len(joints)
    cams = [rig.camera(v) for v in views]
    C = len(cams)
    if vis.shape != (T, C, sk.K) or T_wh.shape != (T, 4, 4) or joints.shape != (T, sk.K, 3):
        raise InputError("groundtruth", f"joints {joints.shape}, visibility {vis.shape} and "
                         f"T_world_head {T_wh.shape} do not match {C} views")
    T_hw = invert_T(T_wh)
    joints_head = np.einsum("tij,tnj->tni", T_hw[:, :3, :3], joints) + T_hw[:, None, :3, 3]
    px = np.empty((T, C, sk.K, 2))
    depth = np.empty((T, C, sk.K))
    for c, cam in enumerate(cams):
        T_ch = invert_T(cam.T_head_cam)
        p_cam = joints_head @ T_ch[:3, :3].T + T_ch[:3, 3]
        px[:, c] = cam.project(p_cam)
        depth[:, c] = np.linalg.norm(p_cam, axis=-1)
    detected = (vis == 0) & (rng.random((T, C, sk.K)) >= miss_rate)
    out_px = px + rng.normal(0.0, px_noise, px.shape)
    out_depth = depth + rng.normal(0.0, depth_noise, depth.shape)
    outlier = detected & (rng.random(detected.shape) < outlier_rate)
    swap = outlier & (rng.random(detected.shape) < 0.5)
    other = (np.arange(sk.K) + rng.integers(1, sk.K, size=detected.shape)) % sk.K
    mirror = rng.random(detected.shape) < 0.5
    other = np.where(mirror & (sk.JOINT13_MIRROR != np.arange(sk.K)), sk.JOINT13_MIRROR, other)
    ti, ci = np.meshgrid(np.arange(T), np.arange(C), indexing="ij")
    px_other = px[ti[..., None], ci[..., None], other]
    depth_other = depth[ti[..., None], ci[..., None], other]
    out_px = np.where(swap[..., None], px_other, out_px)
    out_depth = np.where(swap, depth_other, out_depth)
    shift = outlier & ~swap
    ang = rng.uniform(0, 2 * np.pi, detected.shape)
    mag = rng.uniform(15.0, 60.0, detected.shape)
    out_px = out_px + (shift * mag)[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    out_depth = np.where(shift, depth * rng.uniform(0.6, 1.4, detected.shape), out_depth)
    out_depth = np.maximum(out_depth, 0.05)
    conf = np.where(detected, rng.uniform(0.3, 1.0, detected.shape),
                    rng.uniform(0.0, 0.05, detected.shape))
    out_px[~detected] = np.nan
    out_depth[~detected] = np.nan
    p_head = np.stack(
        [backproject(cam, out_px[:, c], out_depth[:, c]) for c, cam in enumerate(cams)], 1
    )
    log.debug("simulated detections: %d frames, %.1f%% detected, %d outliers", T,
              100 * detected.mean(), int(outlier.sum()))
    return [DetectionFrame(out_px[t], out_depth[t], conf[t], detected[t], p_head[t])
            for t in range(T)]


# ----------------------------------------------------------------------------- cameras
class CameraBatch:
    """The fusion's cameras stacked into arrays, for one vectorised projection of N points
    into all C views with its Jacobian (the model of ``egovip.rig.fisheye``, tangent-line
    continuation beyond the FoV included)."""

    def __init__(self, cameras: Sequence) -> None:
        self.names = tuple(c.name for c in cameras)
        T_ch = np.stack([invert_T(c.T_head_cam) for c in cameras])
        self.R_cam_head = T_ch[:, :3, :3]  # (C, 3, 3)
        self.R_cam_head_T = np.ascontiguousarray(np.swapaxes(self.R_cam_head, -1, -2))
        self.o_head = np.stack([c.T_head_cam[:3, 3] for c in cameras])  # optical centres
        col = np.array
        self.fx = col([c.fx for c in cameras])[:, None]
        self.fy = col([c.fy for c in cameras])[:, None]
        self.cx = col([c.cx for c in cameras])[:, None]
        self.cy = col([c.cy for c in cameras])[:, None]
        self.skew = col([c.skew for c in cameras])[:, None]
        D = np.stack([c.D for c in cameras])
        self.k = [D[:, i : i + 1] for i in range(4)]
        self.theta_max = col([c.theta_max for c in cameras])[:, None]
        tm = self.theta_max
        t2 = tm * tm
        k1, k2, k3, k4 = self.k
        self.slope = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        # Broadcast forms for the Jacobian: the camera axes in the headset frame (C, 1, 3)
        # each, and the intrinsics (C, 1, 1).
        self._R_rows = tuple(self.R_cam_head[:, None, i, :] for i in range(3))
        self._fx3, self._fy3, self._skew3 = (v[..., None] for v in (self.fx, self.fy, self.skew))
        self.cameras = list(cameras)

    def __len__(self) -> int:
        return len(self.names)

    def project_with_jacobian(self, X_head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted measurements of headset-frame points X (N, 3) in every camera and their
        Jacobian: ``m`` (C, N, 3) = (u, v, range) and ``J`` (C, N, 3, 3) = d m / d X.

        ``(u, v)`` is the fisheye pixel, ``range`` the distance from the optical centre (the
        detector's depth). The pixel Jacobian is analytic: with rho = |(x, y)|, theta =
        atan2(rho, z), s = theta_d / rho, (a, b) = s (x, y) and q = (theta_d' z / r^2 - s) /
        rho^2, ``da/dp = (s + x^2 q, x y q, -x theta_d' / r^2)`` and likewise for b.
        """
        d = X_head[None] - self.o_head[:, None]  # (C, N, 3) offsets from the optical centres
        p = np.matmul(d, self.R_cam_head_T)  # (C, N, 3) camera frame
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho2 = x * x + y * y
        r2 = rho2 + z * z
        rng = np.sqrt(r2)
        rho2 = np.maximum(rho2, 1e-12 * r2)  # on the axis: the limit is approached smoothly
        rho = np.sqrt(rho2)
        theta = np.arctan2(rho, z)
        th = np.minimum(theta, self.theta_max)
        t2 = th * th
        k1, k2, k3, k4 = self.k
        td = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        td += self.slope * np.maximum(theta - self.theta_max, 0.0)
        dtd = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        s = td / rho
        a, b = x * s, y * s
        m = np.empty(p.shape)
        m[..., 0] = self.fx * a + self.skew * b + self.cx
        m[..., 1] = self.fy * b + self.cy
        m[..., 2] = rng
        # The Jacobian straight in headset axes: with the camera axes R0, R1, R2 (rows of
        # R_cam_head), da/dX = s R0 + x w and db/dX = s R1 + y w, w = q (x R0 + y R1) -
        # theta_d' / r^2 R2; d range / dX = d / range.
        q = ((dtd * z / r2 - s) / rho2)[..., None]
        R0, R1, R2 = self._R_rows
        w = q * (x[..., None] * R0 + y[..., None] * R1) - (dtd / r2)[..., None] * R2
        s3 = s[..., None]
        da = s3 * R0 + x[..., None] * w
        db = s3 * R1 + y[..., None] * w
        J = np.empty(p.shape + (3,))
        J[..., 0, :] = self._fx3 * da + self._skew3 * db
        J[..., 1, :] = self._fy3 * db
        J[..., 2, :] = d / rng[..., None]
        return m, J


def project_with_jacobian(cameras: Sequence, X_head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v, range) of headset points (N, 3) in ``cameras`` and its Jacobian
    (see :meth:`CameraBatch.project_with_jacobian`)."""
    return CameraBatch(cameras).project_with_jacobian(np.asarray(X_head, dtype=float))


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class JointWeights:
    """The weights of one joint group in 4.3's energy."""

    w_d: float
    """Depth cost weight."""
    w_l: float
    """Bone length consistency weight."""
    w_t: float
    """Temporal smoothness weight."""


@dataclass(frozen=True)
class MultiViewConfig:
    """Settings of :class:`MultiViewFusion` (paper 4.3; docs/fusion.md)."""

    views: tuple[str, ...] = ("left", "right")
    """Rig cameras whose detections are fused, in the detections' view order."""
    torso: JointWeights = JointWeights(w_d=1.0, w_l=0.0, w_t=10.0)
    """Neck, shoulders, hips (paper)."""
    arm: JointWeights = JointWeights(w_d=1.0, w_l=2.0, w_t=1.0)
    """Elbows, wrists. The paper's depth weight is 2; 1 with ``proj_weight`` 10 was better on
    the validation captures (docs/fusion.md: the detector's limb depths are worse than its
    pixels, and biased per body)."""
    leg: JointWeights = JointWeights(w_d=0.5, w_l=5.0, w_t=2.0)
    """Knees, ankles. The paper's depth weight is 1; 0.5 measured better (as ``arm``)."""
    max_bone_change_deg: float = 30.0
    """Temporal filter: largest bone direction change between frames (paper: 30 deg)."""
    filter_min_bone_m: float = 0.15
    """Bones shorter than this (the pelvis) are not direction-filtered."""
    short_bone_gate_m: float = 0.10
    """For joints on shorter bones (the hips): largest jump from the previous position."""
    agree_m: float = 0.06
    """Views whose raw points lie within this distance of each other pass the filter
    (0 switches this off)."""
    hold_frames: int = 5
    """A joint's last estimate is the filter's reference for this many frames after it was
    last estimated (then the joint is accepted afresh); ``E_temp`` uses only the previous
    frame's."""
    max_reject_frames: int = 5
    """After this many frames in a row with every detection of a joint filtered out, the
    joint is re-acquired from its detections (0 switches this off)."""
    min_conf: float = 0.0
    """Detections with a lower confidence are ignored."""
    norm: str = "squared"
    """``squared``: least squares with Cauchy-robust measurement terms; ``unsquared``: the
    paper's literal sum of norms by IRLS."""
    proj_unit: str = "rad"
    """Unit of the projection residual: ``rad`` (default), the pixel residual over the focal
    length, an angle; ``m``, that angle times the measured range (the lateral offset in
    metres); ``px``, pixels, as the paper writes it (see the module docstring)."""
    proj_weight: float = 10.0
    """Weight of the projection term (the paper's is 1, in pixels). ``(sigma_depth /
    sigma_angle)^2`` would be 3 in radians for a detector with unbiased 3 cm depth and 2 px
    (1 deg) errors, the best of 1-30 on simulated detections; the shipped detector's depths
    are biased per body, and 10 (with the limbs' depth weights halved) was better on the
    validation captures: ``ours`` 4.84 -> 4.73 cm, ``ours8`` 3.85 -> 3.70 (docs/fusion.md)."""
    max_step_m: float = 0.25
    """Longest Gauss-Newton step (a trust region against divergence)."""
    robust_px: float = 8.0
    """Cauchy scale of the reprojection residual, px (0: not robust)."""
    robust_depth_m: float = 0.10
    """Cauchy scale of the depth residual, m (0: not robust)."""
    iterations: int = 2
    """Gauss-Newton iterations per level (``schedule="levels"``) or in all
    (``"joint"``). 2 since session 17, for the 5 ms budget: 0.4-0.6 ms a frame less than 3,
    at 4.17 cm both on the validation captures (`ours`; outside the field of view 6.58 ->
    6.62, `ours8` 3.52 -> 3.53; docs/fusion.md)."""
    schedule: str = "joint"
    """``joint``: every joint at once, each Gauss-Newton iteration taking the parents'
    current iterate (a Jacobi sweep: the same fixed point as ``levels`` and a third of the
    calls; equal errors to 0.01 cm on the comparison and validation captures,
    docs/fusion.md); ``levels``: parents first, each level solved to the end before the
    next."""
    rest_bone_lengths: tuple[float, ...] | None = None
    """The body model's rest bone lengths (16,) (``skeleton.BONES``); None: anny's default
    body (``skeleton.DEFAULT_BONE_LENGTHS``)."""
    length_prior: bool = True
    """Bones measured fewer than ``length_prior_count`` times take the body-model prior's
    conditional mean given the measured ones (``fusion.bone_prior``; egovip addition): the
    legs, which the cameras rarely measure, follow the torso's and arms' proportions instead
    of one scale of the default body. False, or ``rest_bone_lengths`` given (a known body):
    the paper's scaled rest lengths."""
    length_prior_file: str | None = None
    """The prior's JSON (None: the shipped ``weights/bone_prior.json``)."""
    length_prior_count: int = 20
    """Measurements after which a bone counts as known to the prior's conditional mean of
    the unmeasured bones. A bone measured at least once keeps its running mean, which
    starts from the prior's value, counted ``length_prior_weight`` times."""
    length_prior_weight: float = 300.0
    """How many measurements the prior's value counts as in a bone's running mean (with
    ``length_prior``; without it the scaled rest length counts once, as in the paper). The
    detections' bone lengths are biased (a knee 7-12 cm off moved a thigh by 10 cm within
    a few frames): on the validation captures weights 1 / 5 / 20 / 150 / 300 / 2000 gave
    ``ours8`` 4.42 / 4.25 / 4.09 / 3.97 / 3.96 / 3.96 cm (docs/results.md). With the count
    capped at ``length_window`` the measurements never outweigh the prior more than
    ``length_window / length_prior_weight`` to one."""
    hip_rescale_gain: float = 0.7
    """How far the hips move toward the expected spine length when one is given
    (``MultiViewFusion.spine_target_m``); 0: never. In inverse-variance terms
    ``s_det^2 / (s_det^2 + s_cue^2)``: the shipped detector's per-clip spine error is 3.2 cm
    RMS on the comparison captures and the stature cue's 1.6 cm, which gives 0.8; a detector
    that measures the spine well wants a small gain (docs/pipeline.md)."""
    hip_rescale_range: tuple[float, float] = (0.85, 1.15)
    """Bounds of the hips' depth scale."""
    length_gate: float = 0.3
    """Bone length measurements further than this fraction from the current value are
    ignored."""
    length_window: int = 300
    """Cap on the running mean's count (it then forgets with this time constant, frames)."""

    def __post_init__(self) -> None:
        if self.norm not in ("squared", "unsquared"):
            raise InputError("MultiViewConfig", f"norm must be 'squared' or 'unsquared', "
                             f"got {self.norm!r}")
        if self.proj_unit not in ("m", "rad", "px"):
            raise InputError("MultiViewConfig", f"proj_unit must be 'm', 'rad' or 'px', "
                             f"got {self.proj_unit!r}")
        if self.iterations < 1:
            raise InputError("MultiViewConfig", f"iterations must be >= 1, got {self.iterations}")
        if self.schedule not in ("levels", "joint"):
            raise InputError("MultiViewConfig", f"schedule must be 'levels' or 'joint', got "
                             f"{self.schedule!r}")
        if self.rest_bone_lengths is not None and len(self.rest_bone_lengths) != len(sk.BONES):
            raise InputError("MultiViewConfig", f"rest_bone_lengths needs {len(sk.BONES)} values")
        if not (np.isfinite(self.length_prior_weight) and self.length_prior_weight >= 1.0):
            raise InputError("MultiViewConfig", "length_prior_weight must be a number >= 1, "
                             f"got {self.length_prior_weight}")

    def weights(self) -> np.ndarray:
        """(13, 3) per joint (w_d, w_l, w_t)."""
        out = np.empty((sk.K, 3))
        for j, name in enumerate(sk.JOINTS):
            g = self.torso if name in sk.TORSO_JOINTS else (
                self.arm if name in sk.ARM_JOINTS else self.leg)
            out[j] = (g.w_d, g.w_l, g.w_t)
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class MultiViewResult:
    """One frame of fused joints.

    Attributes:
        joints_head: (13, 3) in the headset frame; NaN where not estimated.
        joints_world: (13, 3) ``T_world_head`` applied; NaN where not estimated.
        valid: (13,) estimated from this frame's detections.
        n_views: (13,) accepted detections per joint.
        rejected: (C, 13) detections the temporal filter dropped.
        reacquired: (13,) joints accepted again after ``max_reject_frames``.
        bone_lengths: (16,) current bone length estimates (``skeleton.BONES``), m.
        lengths_initialised: False until a frame with the neck and both hips fixed the scale.
        elapsed_ms: time spent in :meth:`MultiViewFusion.step`.
    """

    joints_head: np.ndarray
    joints_world: np.ndarray
    valid: np.ndarray
    n_views: np.ndarray
    rejected: np.ndarray
    reacquired: np.ndarray
    bone_lengths: np.ndarray
    lengths_initialised: bool
    elapsed_ms: float = 0.0


@dataclass
class _State:
    prev_head: np.ndarray = field(default_factory=lambda: np.full((sk.K, 3), np.nan))
    T_world_head_prev: np.ndarray | None = None
    lengths: np.ndarray | None = None
    length_count: np.ndarray = field(default_factory=lambda: np.zeros(len(sk.BONES)))
    prior_cache: np.ndarray | None = None  # bone_lengths with the prior, until lengths change
    reject_run: np.ndarray = field(default_factory=lambda: np.zeros(sk.K, dtype=int))
    age: np.ndarray = field(default_factory=lambda: np.full(sk.K, 1 << 20))  # frames since seen


# ----------------------------------------------------------------------------- the solver
def _irls(r_norm: np.ndarray, scale: float, norm: str) -> np.ndarray:
    """IRLS weights of residual magnitudes: Cauchy for the squared cost, 1/|r| for the
    paper's unsquared norms."""
    if norm == "unsquared":
        return 1.0 / np.maximum(r_norm, 1e-3)
    if scale <= 0:
        return np.ones_like(r_norm)
    u = r_norm / scale
    return 1.0 / (1.0 + u * u)


def solve_joints(
    cams: CameraBatch,
    X0: np.ndarray,
    meas: np.ndarray,
    use: np.ndarray,
    weights: np.ndarray,
    X_prev: np.ndarray,
    X_parent: np.ndarray,
    length: np.ndarray,
    config: MultiViewConfig,
    iterations: int | None = None,
) -> np.ndarray:
    """Minimise 4.3's energy for N independent joints (one level) by Gauss-Newton / IRLS.

    Args:
        cams: the C cameras.
        X0: (N, 3) start, headset frame.
        meas: (C, N, 3) measured (u, v, depth) per view (ignored where ``use`` is False).
        use: (C, N) bool, accepted detections; every joint needs at least one.
        weights: (N, 3) (w_d, w_l, w_t); set w_l or w_t to 0 where the parent position, the
            length or the previous position is unknown.
        X_prev, X_parent: (N, 3) previous and parent positions, headset frame.
        length: (N,) bone lengths, m.
        iterations: Gauss-Newton iterations (default ``config.iterations``).

    Returns:
        (N, 3) the minimisers.
    """
    X = X0.copy()
    use_f = use.astype(float)
    meas = np.where(use[..., None], meas, 1.0)
    w_d, w_l, w_t = weights[:, 0], weights[:, 1], weights[:, 2]
    X_prev = np.where(w_t[:, None] > 0, X_prev, 0.0)
    X_parent = np.where(w_l[:, None] > 0, X_parent, 0.0)
    length = np.where(w_l > 0, length, 0.0)
    depth = meas[..., 2]
    if config.proj_unit == "m":  # pixels -> metres at the measured range
        s2 = config.proj_weight * (depth / cams.fx) ** 2
    elif config.proj_unit == "rad":  # pixels -> angles
        s2 = np.broadcast_to(config.proj_weight / cams.fx**2, depth.shape)
    else:
        s2 = np.full(depth.shape, config.proj_weight)
    unsquared = config.norm == "unsquared"
    max_step2 = config.max_step_m**2
    W = np.empty(meas.shape)
    eye = np.eye(3)
    for _ in range(config.iterations if iterations is None else iterations):
        m_hat, J = cams.project_with_jacobian(X)
        r = meas - m_hat  # (C, N, 3) residuals (u, v, depth)
        e_px = np.sqrt(r[..., 0] ** 2 + r[..., 1] ** 2)
        e_d = np.abs(r[..., 2])
        if unsquared:  # IRLS weights w / |r| give the paper's sum of norms
            Wp = s2 / np.maximum(np.sqrt(s2 / config.proj_weight) * e_px, 1e-3)
            Wd = w_d / np.maximum(e_d, 1e-3)
        else:  # least squares, Cauchy-robust measurements
            Wp = s2 * _irls(e_px, config.robust_px, "squared")
            Wd = w_d * _irls(e_d, config.robust_depth_m, "squared")
        W[..., 0] = W[..., 1] = Wp * use_f
        W[..., 2] = Wd * use_f
        # Normal equations H dX = g of the linearised weighted least squares.
        WJ = W[..., None] * J
        H = np.einsum("cnki,cnkj->nij", WJ, J)
        g = np.einsum("cnki,cnk->ni", WJ, r)
        # Bone length: r = l - ||X - X_p||, dr/dX = -u.
        v = X - X_parent
        dist = np.sqrt((v * v).sum(-1))
        u = v / np.maximum(dist, 1e-9)[:, None]
        r_l = length - dist
        Wl = w_l / np.maximum(np.abs(r_l), 1e-3) if unsquared else w_l
        H += (Wl[:, None, None] * u[:, :, None]) * u[:, None, :]
        g += (Wl * r_l)[:, None] * u
        # Temporal: r = X_prev - X, dr/dX = -I.
        r_t = X_prev - X
        Wt = w_t / np.maximum(np.sqrt((r_t * r_t).sum(-1)), 1e-3) if unsquared else w_t
        H += (Wt + 1e-9)[:, None, None] * eye  # (+ a Levenberg-Marquardt guard)
        g += Wt[:, None] * r_t
        step = np.linalg.solve(H, g[..., None])[..., 0]
        n2 = (step * step).sum(-1)
        step *= np.sqrt(np.minimum(1.0, max_step2 / np.maximum(n2, 1e-30)))[:, None]
        X = X + step
    return X


# ----------------------------------------------------------------------------- the fusion
class MultiViewFusion:
    """Online multi-view, temporally consistent joints (paper 4.3).

    ``step(detections, T_world_head)`` once per frame; ``reset()`` between sequences. The
    previous frame's joints default to this object's own last output; pass the body fit's
    full joints (``prev_joints_world``) to use its forward-kinematics fill of the joints no
    camera saw (paper 4.6: "the estimated joints J are transferred to the next frame").
    """

    def __init__(self, rig, config: MultiViewConfig | None = None) -> None:
        self.config = config or MultiViewConfig()
        try:
            cams = [rig.camera(v) for v in self.config.views]
        except ValueError as e:
            raise InputError("MultiViewFusion rig", str(e)) from None
        self.cams = CameraBatch(cams)
        self._w = self.config.weights()
        rest = self.config.rest_bone_lengths
        self.prior = None
        if self.config.length_prior and rest is None:  # given rest lengths: a known body
            from egovip.fusion.bone_prior import BoneLengthPrior, default_bone_prior_path

            self.prior = BoneLengthPrior.from_file(self.config.length_prior_file
                                                   or default_bone_prior_path())
        if rest is None:
            rest = sk.DEFAULT_BONE_LENGTHS if self.prior is None else self.prior.mean_lengths
        self.rest_bone_lengths = np.asarray(rest, dtype=float)
        self._cos_max = np.cos(np.radians(self.config.max_bone_change_deg))
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and the bone lengths."""
        self._s = _State()
        self.spine_target_m: float | None = None
        """An expected spine length (neck to hip centre, m) from outside the images, e.g.
        the body's stature (``pipeline``); None: the hips stay where the detections put them."""

    def _rescale_hips(self, X: np.ndarray) -> None:
        """Move both hips along the rays from the headset origin (their depth, which the
        detector estimates worst) so that the neck to hip-centre distance approaches
        ``spine_target_m``: ``hips *= 1 + gain (s - 1)``, ``|s c - neck| = L``, s bounded to
        ``hip_rescale_range``."""
        cfg = self.config
        n, c = X[sk.J["neck"]], X[_HIPS].mean(0)
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(c))):
            return
        L = float(self.spine_target_m)
        cc, cn = float(c @ c), float(c @ n)
        disc = cn * cn - cc * (float(n @ n) - L * L)
        if cc < 1e-9 or disc < 0:
            return
        s = (cn + np.sqrt(disc)) / cc  # the root beyond the neck
        lo, hi = cfg.hip_rescale_range
        s = float(np.clip(1.0 + cfg.hip_rescale_gain * (s - 1.0), lo, hi))
        X[_HIPS] *= s

    @property
    def bone_lengths(self) -> np.ndarray:
        """(16,) current bone length estimates (the scaled rest lengths before any
        measurement; the unscaled rest lengths before the first torso detection)."""
        s = self._s
        if s.lengths is None:
            return self.rest_bone_lengths.copy()
        if self.prior is None:
            return s.lengths.copy()
        if s.prior_cache is not None:
            return s.prior_cache.copy()
        known = s.length_count >= max(self.config.length_prior_count, 1)
        known[_SPINE] = True  # set by the detected spine at initialisation
        cond = self.prior.conditional(s.lengths, known)
        # A bone measured at least once: its running mean, which started from the prior's
        # value (the prior counts once, as the paper's rest length does).
        s.prior_cache = np.where(s.length_count > 0, s.lengths, cond)
        return s.prior_cache.copy()

    # -- pieces ---------------------------------------------------------------------------
    def _init_lengths(self, det: DetectionFrame, use: np.ndarray) -> None:
        need = [sk.J["neck"], *_HIPS]
        if not np.all(use[:, need].any(0)):
            return
        p = _mean_points(det.p_head, use)
        spine = np.linalg.norm(p[sk.J["neck"]] - p[_HIPS].mean(0))
        model = self.rest_bone_lengths[sk.B["spine"]]
        scale = spine / model
        if not 0.5 < scale < 2.0:
            log.warning("detected spine %.3f m vs model %.3f m: scale %.2f ignored", spine,
                        model, scale)
            return
        self._s.lengths = self.rest_bone_lengths * scale
        self._s.prior_cache = None
        if self.prior is not None:  # the other bones from the prior given the spine
            known = np.zeros(len(sk.BONES), bool)
            known[_SPINE] = True
            self._s.lengths = self.prior.conditional(self._s.lengths, known)
        log.debug("bone lengths initialised, scale %.3f", scale)

    def _update_lengths(self, X: np.ndarray, p_raw: np.ndarray) -> None:
        """Running mean of the bone lengths: raw detections (mean of the accepted views)
        against the fused parent, for joints whose parent was estimated this frame."""
        s = self._s
        X_ext = np.vstack([X, X[_HIPS].mean(0, keepdims=True)])  # + the root
        meas = np.linalg.norm(p_raw - X_ext[PARENT], axis=-1)  # (13,), NaN where unknown
        current = self.bone_lengths
        cur = current[BONE_OF_JOINT]
        with np.errstate(invalid="ignore"):
            ok = np.abs(meas - cur) <= self.config.length_gate * cur
        b = BONE_OF_JOINT[ok]
        if self.prior is not None:  # a first measurement starts from the prior's value
            first = b[s.length_count[b] == 0]
            s.lengths[first] = current[first]
        n = np.minimum(s.length_count[b] + 1.0, float(self.config.length_window))
        w0 = self.config.length_prior_weight if self.prior is not None else 1.0
        s.lengths[b] += (meas[ok] - s.lengths[b]) / (n + w0)  # the start value counts w0 times
        s.length_count[b] = n
        s.prior_cache = None

    def _filter(self, det: DetectionFrame, use: np.ndarray, prev: np.ndarray,
                lengths: np.ndarray) -> np.ndarray:
        """The temporal filter (4.3) on all joints at once: (C, 13) detections to keep."""
        cfg = self.config
        s = self._s
        prev_ext = np.vstack([prev, prev[_HIPS].mean(0, keepdims=True)])
        par = prev_ext[PARENT]  # previous fused parents (13, 3)
        d_prev = prev - par
        d_raw = det.p_head - par[None]  # (C, 13, 3)
        n_prev = np.sqrt((d_prev * d_prev).sum(-1))
        n_raw = np.sqrt((d_raw * d_raw).sum(-1))
        long_bone = lengths[BONE_OF_JOINT] >= cfg.filter_min_bone_m
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = (d_raw * d_prev[None]).sum(-1) / (n_raw * n_prev[None])
            turned = ~(cos >= self._cos_max)  # NaN (no previous) compares False: kept below
            jump = np.sqrt(((det.p_head - prev[None]) ** 2).sum(-1)) > cfg.short_bone_gate_m
        known = np.isfinite(n_prev)
        bad = use & known[None] & np.where(long_bone[None], turned, jump)
        if cfg.agree_m > 0 and len(use) >= 2:  # views that agree with each other stay
            gap = np.linalg.norm(det.p_head[:, None] - det.p_head[None], axis=-1)  # (C, C, 13)
            close = use[:, None] & use[None] & (gap < cfg.agree_m)
            close &= ~np.eye(len(use), dtype=bool)[..., None]
            bad &= ~close.any(1)
        keep = use & ~bad
        lost = use.any(0) & ~keep.any(0)
        s.reject_run = np.where(lost, s.reject_run + 1, 0)
        reacquired = np.zeros(sk.K, dtype=bool)
        if cfg.max_reject_frames > 0:
            reacquired = lost & (s.reject_run > cfg.max_reject_frames)
            keep[:, reacquired] = use[:, reacquired]
            s.reject_run[reacquired] = 0
        return keep, reacquired

    def _solve_levels(self, solve, X_start, meas, keep, w_all, prev, held, bone_len):
        """The energy, parents first: the torso, then elbows and knees, then wrists and
        ankles, each level's parents this frame's solution (else the previous frame's)."""
        X = np.full((sk.K, 3), np.nan)
        for lvl, idx in enumerate(_LEVEL_IDX):
            sel = idx[solve[idx]]
            if len(sel) == 0:
                continue
            w = w_all[sel]
            if lvl == 0:
                X_par = np.zeros((len(sel), 3))  # torso: w_l = 0 (paper)
                w[:, 1] = 0.0
            else:  # this frame's fused parent, else the previous frame's
                par = PARENT[sel]
                X_par = np.where(np.isfinite(X[par]).all(-1, keepdims=True), X[par], held[par])
                w[~np.isfinite(X_par).all(-1), 1] = 0.0
            X[sel] = solve_joints(self.cams, X_start[sel], meas[:, sel], keep[:, sel], w,
                                  prev[sel], X_par, bone_len[sel], self.config)
            if lvl == 0 and self.spine_target_m is not None:
                self._rescale_hips(X)
        return X

    def _solve_joint(self, solve, X_start, meas, keep, w_all, prev, held, bone_len):
        """The energy for every joint at once (``schedule="joint"``): each Gauss-Newton
        iteration takes the parents' current iterate (else the previous frame's), then the
        hips are rescaled; at convergence the same point as ``_solve_levels``."""
        X = np.full((sk.K, 3), np.nan)
        sel = np.flatnonzero(solve)
        if len(sel) == 0:
            return X
        torso = _IS_TORSO[sel]
        par = np.where(torso, 0, PARENT[sel])  # the torso's parent is unused (w_l = 0)
        w = w_all[sel]
        w[torso, 1] = 0.0
        par_now = solve[par] & ~torso
        w[~(par_now | np.isfinite(held[par]).all(-1)), 1] = 0.0
        m, k, p, L = meas[:, sel], keep[:, sel], prev[sel], bone_len[sel]
        X[sel] = X_start[sel]
        for _ in range(self.config.iterations):
            X_par = np.where(par_now[:, None], X[par], held[par])
            X[sel] = solve_joints(self.cams, X[sel], m, k, w, p, X_par, L, self.config,
                                  iterations=1)
            if self.spine_target_m is not None and solve[_HIPS].all():
                self._rescale_hips(X)
        return X

    def step(
        self,
        det: DetectionFrame,
        T_world_head: np.ndarray,
        prev_joints_world: np.ndarray | None = None,
    ) -> MultiViewResult:
        """Fuse one frame of detections (paper 4.3).

        Args:
            det: this frame's detections, views in ``config.views`` order.
            T_world_head: (4, 4) the headset pose (VSLAM).
            prev_joints_world: (13, 3) the previous frame's joints in the world (NaN
                allowed) to use as ``X_{t-1}`` instead of this object's last output (the body
                fit's output); taken into the headset frame with the previous frame's pose.
        """
        t0 = time.perf_counter()
        cfg = self.config
        s = self._s
        C = len(self.cams)
        if det.n_views != C:
            raise InputError("detections", f"{det.n_views} views, the fusion expects {C} "
                             f"({', '.join(cfg.views)})")
        T_world_head = np.asarray(T_world_head, dtype=float)
        if T_world_head.shape != (4, 4) or not np.all(np.isfinite(T_world_head)):
            raise InputError("T_world_head", "must be a finite (4, 4) pose, got shape "
                             f"{T_world_head.shape}")
        if prev_joints_world is not None:
            prev_joints_world = np.asarray(prev_joints_world, dtype=float)
            if prev_joints_world.shape != (sk.K, 3):
                raise InputError("prev_joints_world", f"must be (13, 3), got "
                                 f"{prev_joints_world.shape}")
            T_prev = T_world_head if s.T_world_head_prev is None else s.T_world_head_prev
            s.prev_head = (prev_joints_world - T_prev[:3, 3]) @ T_prev[:3, :3]
            s.age = np.where(np.isfinite(prev_joints_world).all(-1), 0, 1 << 20)
        R_wh, t_wh = T_world_head[:3, :3], T_world_head[:3, 3]
        # The body moves with the head: last estimates are kept in the headset frame.
        held = s.prev_head.copy()
        held[s.age > cfg.hold_frames] = np.nan
        prev = np.where((s.age == 0)[:, None], held, np.nan)  # X_{t-1} (E_temp)

        use = det.visible & (det.conf >= cfg.min_conf)
        if s.lengths is None:
            self._init_lengths(det, use)
        have_lengths = s.lengths is not None
        lengths = self.bone_lengths
        keep, reacquired = self._filter(det, use, held, lengths)

        # Start: the accepted raw point nearest the last estimate (else their mean).
        gap = np.sqrt(((det.p_head - held[None]) ** 2).sum(-1))
        gap = np.where(keep & np.isfinite(gap), gap, np.inf)
        best = np.argmin(gap, axis=0)
        X_start = det.p_head[best, np.arange(sk.K)]
        no_prev = ~np.isfinite(gap).any(0)
        X_start[no_prev] = _mean_points(det.p_head[:, no_prev], keep[:, no_prev])
        meas = np.concatenate([det.px, det.depth[..., None]], -1)  # (C, 13, 3)
        w_all = self._w.copy()
        if not have_lengths:
            w_all[:, 1] = 0.0
        w_all[~np.isfinite(prev).all(-1), 2] = 0.0
        bone_len = lengths[BONE_OF_JOINT]

        solve = keep.any(0)
        solver = self._solve_joint if cfg.schedule == "joint" else self._solve_levels
        X = solver(solve, X_start, meas, keep, w_all, prev, held, bone_len)
        valid = np.isfinite(X).all(-1)
        if have_lengths:
            self._update_lengths(X, _mean_points(det.p_head, keep))
        joints_world = X @ R_wh.T + t_wh
        s.prev_head = np.where(valid[:, None], X, s.prev_head)
        s.T_world_head_prev = T_world_head.copy()
        s.age = np.where(valid, 0, s.age + 1)
        return MultiViewResult(
            joints_head=X, joints_world=joints_world, valid=valid, n_views=keep.sum(0),
            rejected=use & ~keep, reacquired=reacquired, bone_lengths=self.bone_lengths,
            lengths_initialised=have_lengths, elapsed_ms=(time.perf_counter() - t0) * 1e3,
        )


def _mean_points(p: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Mean over views of points (C, N, 3) where ``use`` (C, N); NaN where none."""
    n = use.sum(0)
    tot = np.where(use[..., None], p, 0.0).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n[:, None] > 0, tot / n[:, None], np.nan)


# ----------------------------------------------------------------------------- baseline
@dataclass
class TriangulationResult:
    """Direct triangulation of one frame (paper figure 7e).

    Attributes:
        joints_head: (13, 3) headset frame; NaN where no view detected the joint.
        valid: (13,) at least one view detected the joint.
        n_views: (13,) views used.
    """

    joints_head: np.ndarray
    valid: np.ndarray
    n_views: np.ndarray

    def world(self, T_world_head: np.ndarray) -> np.ndarray:
        """(13, 3) joints in the world."""
        return self.joints_head @ T_world_head[:3, :3].T + T_world_head[:3, 3]


def triangulate_direct(det: DetectionFrame, cameras: Sequence) -> TriangulationResult:
    """Direct multi-view triangulation of the same detections (the comparison of paper
    figure 7e): for a joint seen in two or more views, the point nearest all pixel rays in
    the least-squares sense (depth unused); seen in one view, that view's back-projected
    point (ray times depth); no temporal filter, no priors, no bone lengths."""
    C = det.n_views
    if len(cameras) != C:
        raise InputError("detections", f"{C} views but {len(cameras)} cameras")
    use = det.visible
    A = np.zeros((sk.K, 3, 3))
    b = np.zeros((sk.K, 3))
    for c, cam in enumerate(cameras):
        ray_cam = cam.unproject(np.where(use[c][:, None], det.px[c], cam.K[:2, 2]))
        ray = normalize(ray_cam @ cam.T_head_cam[:3, :3].T)  # (13, 3) head frame
        o = cam.T_head_cam[:3, 3]
        P = np.eye(3) - ray[:, :, None] * ray[:, None, :]  # projector orthogonal to the ray
        w = use[c].astype(float)[:, None, None]
        A += w * P
        b += (w * P) @ o
    n = use.sum(0)
    X = np.full((sk.K, 3), np.nan)
    multi = n >= 2
    if np.any(multi):
        X[multi] = np.linalg.solve(A[multi], b[multi][..., None])[..., 0]
    single = n == 1
    if np.any(single):
        c = np.argmax(use[:, single], axis=0)
        X[single] = det.p_head[c, np.flatnonzero(single)]
    return TriangulationResult(joints_head=X, valid=n > 0, n_views=n)
