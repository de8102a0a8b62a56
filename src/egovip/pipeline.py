"""The real-time Reconstructor: the paper's pipeline of sections 4.2 to 4.6, one frame at a time.

Per frame (``Reconstructor.step``, online: one frame in, one pose out, no future frames):

1. **Detector** (4.2): both fisheye views through one network (``egovip.vision.Detector``),
   or given detections (``Frame.detection``, e.g. from ``egovip detect``).
2. **Multi-view, temporally consistent joints** (4.3): ``fusion.MultiViewFusion`` with the
   headset pose; the previous frame's body-fit joints are its ``X_{t-1}``.
3. **IMU offset calibration** (4.4, algorithm 1, eq. 8-10): ``fusion.ImuCalibration`` gives
   the lower bones (forearms, lower legs) from the wrist and ankle sensors; ``ours8``
   calibrates the upper-arm and thigh sensors the same way.
4. **Orientation network** (4.5, eq. 11-13): the upper bones from the lower bones' inertial
   signals and the visual upper-bone directions (``fusion.OrientationNetwork``); not used by
   ``ours8`` (paper 5) nor ``hg3d``. Then (egovip addition, ``ours``;
   ``fusion.wrist_track``) an arm the detector lost for at most ``max_gap`` frames has its
   upper arm turned toward the elbow that the wrist IMU's acceleration, integrated from the
   wrist last seen, puts there.
5. **Body fit** (4.6, eq. 4 and 14): orientation correction, forward kinematics of unseen
   joints, shape (``fusion.BodyFit``) -> :class:`~egovip.fusion.BodyState`.
6. **Quiet standing** (egovip addition, ``ours``; :class:`BalanceConfig`): while both ankle
   sensors are still, the unseen thighs turn so that the body stands over its feet.
7. **Arms out of view** (egovip addition, ``ours``; ``fusion.out_of_view``): an arm the
   detector does not report, estimated at the edge of a camera's view where the camera would
   have seen it, is raised out of the view.

Methods (``ReconstructorConfig.method``):

* ``ours``: 2 views + the 4 wrist/ankle IMUs (an 8-IMU capture's other sensors are ignored).
* ``ours8``: 2 views + 8 IMUs, all calibrated by 4.4, no orientation network (paper 5).
* ``hg3d``: the paper's visual-only baseline: the detector trained without L_V (every joint
  is reported, no visibility), merged by 4.3; bone rotations by inverse kinematics from the
  joints with the rest twist rule of ``skeleton.default_twist_ref`` (twist about the bone
  follows the root frame: z forward, feet z up), no IMUs.
* ``dip`` (inertial only, 5 future frames) is not an online method of this class: see
  ``egovip.baselines.dip``.

``run(capture)`` is ``reset()`` then ``step`` over every frame (the offline path is the
online path), then the shape fit (eq. 4) over the whole sequence and the body model's pose
parameters -> :class:`Result`, saved by :func:`save_result` as one ``.npz`` (docs/results.md).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_npz
from egovip.fusion.arm_fusion import ArmFusionConfig, fuse_seen_arm
from egovip.fusion.body_fit import BodyFit, BodyFitConfig, BodyState
from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration, StillnessTest
from egovip.fusion.multiview import DetectionFrame, MultiViewConfig, MultiViewFusion
from egovip.fusion.orient_data import (
    ACC,
    GRAVITY_WORLD,
    LOWER_LIMB_IDX,
    LOWER_SITES,
    OMEGA,
    ROT,
    UPPER_BASE,
    UPPER_BONES,
    UPPER_LIMB_IDX,
    UPPER_TIP,
    OrientFeatureBuilder,
)
from egovip.fusion.out_of_view import ArmOutOfView, OutOfViewConfig
from egovip.fusion.wrist_track import WristTrackConfig, WristTracker
from egovip.geometry import matrix_to_rotvec, normalize
from egovip.vision.depth_scale import WearerHeight, WearerHeightConfig

log = logging.getLogger(__name__)

METHODS = ("ours", "ours8", "hg3d")
"""Methods of :class:`Reconstructor` (``dip`` lives in ``egovip.baselines.dip``)."""
RESULT_FORMAT = "egovip-result"
RESULT_VERSION = 1
#: The IMU sites of the upper bones (the 8-IMU variant).
UPPER_SITES: tuple[str, ...] = ("l_upper_arm", "r_upper_arm", "l_thigh", "r_thigh")
STAGES = ("detector", "multiview", "imu_calib", "orient_net", "body_fit")


def weights_dir() -> Path:
    """The shipped weights, ``egovip/weights``."""
    return Path(__file__).resolve().parent / "weights"


def default_detector_path(method: str) -> Path:
    """The shipped detector of a method: ``detector_fast.onnx`` (ours, ours8) or
    ``detector_hg3d.onnx`` (hg3d)."""
    name = "detector_hg3d.onnx" if method == "hg3d" else "detector_fast.onnx"
    return weights_dir() / name


def default_orient_path(body_cues: bool = True) -> Path:
    """The shipped orientation network: ``orient_net.onnx`` (with the body cues, which need
    the floor height) or, with ``body_cues=False``, ``orient_net_paper.onnx`` (the paper's 72
    features, for captures without a known floor)."""
    return weights_dir() / ("orient_net.onnx" if body_cues else "orient_net_paper.onnx")


@dataclass(frozen=True)
class FloorConfig:
    """Leg lengths from the floor (egovip addition; docs/pipeline.md).

    The downward cameras almost never see the legs well enough to measure them, and the
    rest lengths scaled by the spine miss bodies with other proportions by up to 10 cm. While
    a foot stands on the floor, the hip height, the leg bones' directions (IMUs) and the
    ankle's height above the floor fix the leg's length: per frame, the lower foot gives
    ``s = (z_hip - floor_z - ankle_height) / (vertical drop of the leg per unit length)``; a
    low quantile over a window (a foot in the air only makes ``s`` larger) scales both legs.
    """

    floor_z: float | None = 0.0
    """Floor height in the world (VSLAM's ground plane; the synthetic world's is 0). None:
    off (the paper's scaled rest lengths)."""
    ankle_height_m: float = 0.08
    """Height of the ankle joint over the floor when standing (anny adults: 0.072-0.085)."""
    quantile: float = 0.2
    window: int = 600
    min_frames: int = 15
    scale_range: tuple[float, float] = (0.7, 1.4)
    leg_prior_weight: float = 0.33
    """Share of the body model's leg length in the legs' length, the floor's share being
    the rest; the hips then move vertically so that the lower foot still stands on the floor
    (egovip addition, docs/pipeline.md). The body model's length is the bone prior's given
    the stature cue's spine alone (``Reconstructor``; without the cue the multi-view step's
    lengths). 0: the floor's length, the hips where the detector put them (before session
    15). In inverse-variance terms ``s_floor^2 / (s_floor^2 + s_prior^2)``: per validation
    capture the floor's leg length was 2.43 cm RMS off and the stature prior's 3.47, which
    gives 0.33."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.leg_prior_weight <= 1.0:
            raise InputError("FloorConfig.leg_prior_weight",
                             f"must be in [0, 1], got {self.leg_prior_weight!r}")


@dataclass(frozen=True)
class BalanceConfig:
    """Static balance in quiet standing (egovip addition; docs/pipeline.md).

    While a person stands still, the body's centre of mass is over the feet. The orientation
    network's thighs carry a posture bias per clip (docs/results.md) that puts the unseen
    knees and ankles too far forward or back under a standing body. So while both ankle
    sensors are still (angular rate from their orientations below ``rate_max``, specific
    force within ``acc_tol`` of g, for ``still_frames`` frames), the mid-ankle point's
    horizontal offset from the upper body's centre of mass along the heading is pulled the
    share ``weight`` of the way to ``ankle_offset_m``, by turning both thighs about the
    hips' lateral axis (the lower legs keep their IMU rotations). The correction ramps in and
    out at ``ramp`` per frame. ``ours`` only: ``ours8``'s thighs are measured by IMUs.

    The upper-body centre of mass is the mass-weighted mean of head (above the neck), trunk
    (55 % hips, 45 % neck) and arm segments (de Leva's fractions, rounded: head 0.08, trunk
    0.50, upper arm 0.028, forearm and hand 0.022), from this frame's joints."""

    weight: float = 0.35
    """Share of the way from the estimated offset to ``ankle_offset_m`` (0: off). Chosen on
    the validation captures (docs/results.md)."""
    ankle_offset_m: float = -0.049
    """Mid-ankle minus upper-body centre of mass along the heading in quiet standing: the
    median over the still frames of the 200 training clips (a sixth random body each, the
    same detector of stillness; spread 5.5 cm), m. Negative: the ankles are behind it (the
    feet reach forward of the ankle joint)."""
    rate_max: float = 0.5
    """Largest angular rate of either ankle sensor, rad/s, for a still frame."""
    acc_tol: float = 0.8
    """Largest difference of either ankle sensor's specific force from g, m/s^2."""
    still_frames: int = 5
    """Consecutive still frames before the prior applies."""
    ramp: float = 0.3
    """Per-frame share by which the applied correction moves toward its target."""
    max_turn_deg: float = 15.0
    """Largest thigh turn the prior makes."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.weight <= 1.0:
            raise InputError("BalanceConfig.weight", f"must be in [0, 1], got {self.weight!r}")
        if not 0.0 < self.ramp <= 1.0:
            raise InputError("BalanceConfig.ramp", f"must be in (0, 1], got {self.ramp!r}")
        if not isinstance(self.still_frames, int) or self.still_frames < 1:
            raise InputError("BalanceConfig.still_frames",
                             f"must be a whole number of at least 1, got {self.still_frames!r}")
        for name in ("rate_max", "acc_tol", "max_turn_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"BalanceConfig.{name}", f"must be a positive number, got {v!r}")
        if not (isinstance(self.ankle_offset_m, (int, float))
                and math.isfinite(self.ankle_offset_m)):
            raise InputError("BalanceConfig.ankle_offset_m",
                             f"must be a finite number, got {self.ankle_offset_m!r}")


@dataclass(frozen=True)
class StatureConfig:
    """Hip depth from the wearer's stature (egovip addition; docs/pipeline.md).

    The detector's hip depth regresses to the mean body (tall bodies get hips too high). The
    headset's height over the floor (VSLAM) is a stature cue: the bone prior's
    ``spine_from_head`` gives the expected spine length for the 90th percentile of that height
    over the frames so far, and the multi-view step moves the hips along their rays toward it
    (``MultiViewConfig.hip_rescale_gain``). Needs ``FloorConfig.floor_z`` and the prior;
    ``ours`` and ``ours8`` only (``hg3d`` stays the paper's baseline)."""

    enabled: bool = True
    min_frames: int = 1
    """Frames of headset height before the cue is used (1: chosen on validation data for the
    detector's depth scale, egovip.vision.depth_scale.WearerHeightConfig)."""
    window: int = 1800
    """Frames kept for the quantile (60 s at 30 fps)."""
    depth_scale: bool = True
    """Also give the cue to the detector, whose card's ``depth_scale`` then corrects every
    range for the wearer's size (egovip.vision.depth_scale) before the multi-view step."""


@dataclass(frozen=True)
class ReconstructorConfig:
    """Everything a reconstruction depends on (saved in every result)."""

    method: str = "ours"
    detector: str | None = None
    """Detector ONNX file; None: the method's shipped one (``default_detector_path``)."""
    orient_net: str | None = None
    """Orientation network ONNX file; None: the shipped ``orient_net.onnx``."""
    orient_mirror: bool = False
    """Mirror test-time augmentation of the orientation network (egovip option,
    docs/orient_net.md): each window also goes in mirrored left to right and the output is the
    mean of the two, an exactly left-right symmetric estimator. Off by default: it gains
    0.06 cm on the validation captures (4.64 -> 4.58) for 0.2-0.9 ms more a frame, which can
    take the stages after the detector over the 5 ms budget on a busy machine."""
    orient_mirror_thighs: bool = False
    """The mirror pass for the thighs alone (egovip option, docs/orient_net.md;
    ``OrientationNetwork.mirror_thighs``): the mirrored window goes through the shipped
    file's thighs' branch only, and the thighs' outputs are the mean of the two. Better on
    the validation sets (their mean 3.823 -> 3.813 cm) for 0.4 ms more a frame in the
    pipeline, which the 5 ms budget after the detector cannot spare: off by default.
    Ignored with ``orient_mirror``, and by a network file of one network (the
    paper-feature one used without a floor, where it was 0.02 cm worse), which has no
    thighs' branch."""
    orient_hold_frames: int = 2
    """An upper bone seen and then lost by the detector keeps its last visual direction as
    the orientation network's input for up to this many frames (egovip addition,
    ``OrientFeatureBuilder.hold_frames``, docs/orient_net.md); chosen on the validation
    captures (with the mirror pass, 1 / 2 / 3 / 5 frames: 4.62 / 4.58 / 4.58 / 4.62 cm,
    outside the field of view 6.35 / 6.37 / 6.48 / 6.97; 0: 4.66 / 6.35; without the mirror
    pass 2 frames give 4.71 -> 4.64). 0: the paper's features."""
    detector_threads: int = 2
    multiview: MultiViewConfig = field(default_factory=MultiViewConfig)
    imu_calib: ImuCalibConfig = field(default_factory=ImuCalibConfig)
    body_fit: BodyFitConfig = field(default_factory=BodyFitConfig)
    floor: FloorConfig = field(default_factory=FloorConfig)
    stature: StatureConfig = field(default_factory=StatureConfig)
    balance: BalanceConfig = field(default_factory=BalanceConfig)
    wrist_track: WristTrackConfig = field(default_factory=WristTrackConfig)
    """``ours``: the wrist IMUs bridge the detector's gaps in the arms (egovip addition,
    ``egovip.fusion.wrist_track``, docs/pipeline.md)."""
    orient_refeature: bool = True
    """``ours`` (egovip addition, docs/orient_net.md): the orientation network's window
    recomputed every frame with the current IMU calibration (its rotation, angular-velocity
    and acceleration features), so that the window holds one ``R^W`` as the training windows
    do, instead of the calibration of the frame each row was made in."""
    arm_fusion: ArmFusionConfig = field(default_factory=ArmFusionConfig)
    """``ours``: a seen wrist (and its elbow) fused with the forearm IMU by least squares
    (egovip addition, ``egovip.fusion.arm_fusion``, docs/pipeline.md)."""
    out_of_view: OutOfViewConfig = field(default_factory=OutOfViewConfig)
    """``ours``: an undetected arm estimated at the edge of a camera's view is raised out of
    it (egovip addition, ``egovip.fusion.out_of_view``, docs/pipeline.md)."""
    infer_hidden_middle: bool = False
    """Where a wrist (ankle) is seen but its elbow (knee) is not, place the middle joint at
    ``tip - l_lower d(R_lower)`` from the lower bone's IMU rotation, so the upper bone has a
    visual direction (orientation network input, eq. 14) although the cameras never saw its
    tip (egovip option; docs/pipeline.md). ``ours`` and ``ours8`` only. Off by default: on the
    comparison clips it changed nothing that matters (5.27 vs 5.21 cm with the network's
    detections, 3.39 vs 3.40 cm with detections from the ground truth)."""
    ignore_detections: tuple[str, ...] = ("l_ankle", "r_ankle")
    """Joints whose detections ``ours`` and ``ours8`` do not use (egovip; docs/pipeline.md):
    they count as unseen, so forward kinematics from the IMUs places them, and they give no
    visual pairs to the calibration (4.4) nor eq. 14 corrections. The shipped detector's
    ankles are 11-18 cm off on the validation captures (its training images rarely show
    them), worse than the IMU leg chain: ignoring them took ``ours`` there from 4.63 to 4.54
    cm and ``ours8`` from 3.72 to 3.62. ``()`` uses every detection, as the paper does
    (``egovip reconstruct --ignore-detections none``)."""
    calibration: str | None = None
    """A saved IMU calibration (``Reconstructor.save_calibration``, ``egovip reconstruct
    --calibration-out``) to start from at every ``reset()`` instead of from nothing: the same
    sensors worn the same way in an earlier capture (egovip addition; docs/pipeline.md)."""
    calibration_passes: int = 1
    """Offline only (``run``; egovip addition, docs/pipeline.md): with 2, ``run`` first goes
    over the whole capture to learn the IMU calibration, then reconstructs it starting from
    that calibration, as ``calibration`` would from a saved file. The first seconds of a
    recording then get the offsets learnt from all of it, not those of a calibration that has
    seen nothing yet. 1 (the default) is the online estimate: ``run`` equals ``step`` frame by
    frame. Each further pass costs one more run over the capture."""
    fit_shape: bool = True
    """Fit the body shape (eq. 4) over the sequence at the end of ``run`` (needs anny)."""
    pose_params: bool = True
    """Compute the body model's pose parameters (anny local-bone poses) in ``run``."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError("--method", f"unknown method {self.method!r}; Reconstructor "
                             f"methods: {', '.join(METHODS)} (dip: egovip.baselines.dip)")
        if not isinstance(self.orient_hold_frames, int) or self.orient_hold_frames < 0:
            raise InputError("ReconstructorConfig.orient_hold_frames", "must be a whole number "
                             f"of at least 0, got {self.orient_hold_frames!r}")
        if not isinstance(self.ignore_detections, (tuple, list)) or not all(
                isinstance(n, str) for n in self.ignore_detections):
            raise InputError("ReconstructorConfig.ignore_detections", "must be a tuple of joint "
                             f"names, got {self.ignore_detections!r}")
        unknown = [n for n in self.ignore_detections if n not in sk.JOINTS]
        if unknown:
            raise InputError("ReconstructorConfig.ignore_detections", f"unknown joint(s) "
                             f"{', '.join(map(repr, unknown))}; joints: {', '.join(sk.JOINTS)}")
        torso = [n for n in self.ignore_detections if n in sk.TORSO_JOINTS]
        if torso:
            raise InputError("ReconstructorConfig.ignore_detections", f"{', '.join(torso)}: "
                             "torso joints anchor the body (every other joint hangs from "
                             "them) and cannot be ignored")
        object.__setattr__(self, "ignore_detections", tuple(self.ignore_detections))
        if not isinstance(self.calibration_passes, int) or self.calibration_passes < 1:
            raise InputError("--calibration-passes", "must be a whole number of at least 1, "
                             f"got {self.calibration_passes!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Frame:
    """One frame of sensor input.

    Attributes:
        t: time, s.
        T_world_head: (4, 4) headset pose (VSLAM).
        imu_quat_wxyz: (S, 4) reported sensor orientations ``R^I`` in capture site order.
        imu_acc: (S, 3) specific force in the sensor frames, m/s^2.
        images: (left, right) uint8 RGB images, or None when ``detection`` is given.
        detection: a ready ``egovip.vision.detector.StereoDetection`` (skips the network).
    """

    t: float
    T_world_head: np.ndarray
    imu_quat_wxyz: np.ndarray | None
    imu_acc: np.ndarray | None
    images: tuple[np.ndarray, np.ndarray] | None = None
    detection: object | None = None


@dataclass
class StepReport:
    """What one ``step`` did, beside the :class:`BodyState` it returned."""

    detection: object
    multiview: object
    imu: object | None
    upper_from_net: np.ndarray | None
    timings_ms: dict[str, float]
    latency_ms: float
    t: float = 0.0
    arm_imu_weight: tuple[float, float] = (0.0, 0.0)
    """The share of the wrist tracker's elbow in each upper arm (l, r; ``WristTrackConfig``)."""
    arm_raise_deg: tuple[float, float] = (0.0, 0.0)
    """How far the out-of-view step raised each upper arm (l, r; degrees, 0: not moved;
    ``OutOfViewConfig``)."""


@dataclass
class Result:
    """A reconstruction of T frames (the result file of docs/results.md)."""

    method: str
    fps: float
    t: np.ndarray
    joints: np.ndarray
    joint_observed: np.ndarray
    joint_conf: np.ndarray
    bone_rot: np.ndarray
    bone_valid: np.ndarray
    bone_rot_all: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray
    shape: np.ndarray
    bone_lengths: np.ndarray
    valid: np.ndarray
    latency_ms: np.ndarray
    pose: np.ndarray | None = None
    det_px: np.ndarray | None = None
    det_visible: np.ndarray | None = None
    det_conf: np.ndarray | None = None
    arm_imu_weight: np.ndarray | None = None
    arm_raise_deg: np.ndarray | None = None
    imu_R_W: np.ndarray | None = None
    """(T, S, 3, 3) the IMU calibration's offsets ``R^W`` after each frame (``ours``,
    ``ours8``), for the sensors ``imu_sites`` the method uses."""
    imu_sites: tuple[str, ...] | None = None
    stage_ms: dict[str, np.ndarray] = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(len(self.t))


_RESULT_ARRAYS = {
    "t": ("T",), "joints": ("T", sk.K, 3), "joint_observed": ("T", sk.K),
    "joint_conf": ("T", sk.K), "bone_rot": ("T", 8, 3, 3), "bone_valid": ("T", 8),
    "bone_rot_all": ("T", len(sk.BONES), 3, 3), "root_pos": ("T", 3), "root_rot": ("T", 3, 3),
    "shape": (6,), "bone_lengths": (len(sk.BONES),), "valid": ("T",), "latency_ms": ("T",),
}
_OPTIONAL_ARRAYS = {"pose": ("T", 31, 4, 4), "det_px": ("T", 2, sk.K, 2),
                    "det_visible": ("T", 2, sk.K), "det_conf": ("T", 2, sk.K),
                    "arm_imu_weight": ("T", 2), "arm_raise_deg": ("T", 2)}


def save_result(result: Result, path: str | Path) -> Path:
    """Write ``RESULT.npz`` (written to a temporary file first: a failed write never
    replaces a good result)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise InputError(path, "a result file must end in .npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "format": np.array(RESULT_FORMAT), "version": np.array(RESULT_VERSION),
        "method": np.array(result.method), "fps": np.array(float(result.fps)),
        "config": np.array(json.dumps(result.config, default=str)),
    }
    for name in (*_RESULT_ARRAYS, *_OPTIONAL_ARRAYS):
        a = getattr(result, name)
        if a is not None:
            arrays[name] = np.asarray(a)
    if result.imu_R_W is not None:
        arrays["imu_R_W"] = np.asarray(result.imu_R_W, dtype=float)
        arrays["imu_sites"] = np.array([str(x) for x in result.imu_sites or ()])
    for stage, ms in result.stage_ms.items():
        arrays[f"stage_ms_{stage}"] = np.asarray(ms, dtype=float)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def is_result_file(path: str | Path) -> bool:
    try:
        with np.load(path, allow_pickle=False) as z:
            return "format" in z.files and str(z["format"]) == RESULT_FORMAT
    except Exception:
        return False


def load_result(path: str | Path) -> Result:
    """Read a result file; InputError naming the file and the field for anything wrong."""
    path = Path(path)
    d = load_npz(path, "result file")
    if str(d.get("format", "")) != RESULT_FORMAT:
        raise InputError(path, "not an egovip result file (no format 'egovip-result'; a "
                         "detections file goes to egovip eval as DET.npz)")
    T = len(d.get("t", []))
    kw: dict = {}
    for name, shape in {**_RESULT_ARRAYS, **_OPTIONAL_ARRAYS}.items():
        if name not in d:
            if name in _RESULT_ARRAYS:
                raise InputError(path, f"missing field '{name}'")
            kw[name] = None
            continue
        want = tuple(T if s == "T" else s for s in shape)
        if d[name].shape != want:
            raise InputError(path, f"'{name}' has shape {d[name].shape}, expected {want}")
        kw[name] = d[name]
    try:
        config = json.loads(str(d.get("config", "{}")))
    except json.JSONDecodeError:
        raise InputError(path, "'config' is not valid JSON") from None
    stage_ms = {k[len("stage_ms_"):]: v for k, v in d.items() if k.startswith("stage_ms_")}
    kw["imu_R_W"] = kw["imu_sites"] = None
    if "imu_R_W" in d:  # optional (since session 23): the calibration's R^W per frame
        sites = tuple(str(x) for x in np.atleast_1d(d.get("imu_sites", np.array([]))))
        want = (T, len(sites), 3, 3)
        if "imu_sites" not in d or d["imu_R_W"].shape != want:
            raise InputError(path, f"'imu_R_W' has shape {d['imu_R_W'].shape}, expected {want} "
                             f"for 'imu_sites' {list(sites)}")
        kw["imu_R_W"], kw["imu_sites"] = d["imu_R_W"], sites
    return Result(method=str(d["method"]), fps=float(d["fps"]), stage_ms=stage_ms,
                  config=config, **kw)


def frame_from_capture(capture, i: int, detection=None, with_images: bool = True) -> Frame:
    """Frame ``i`` of a loaded capture (``egovip.capture.load``); the IMU sample nearest in
    time. Images are read (and turned RGB) unless a detection is given."""
    imu = capture.imu
    j = i if len(imu.t) == capture.n_frames else int(
        np.clip(np.searchsorted(imu.t, capture.t[i]), 0, len(imu.t) - 1))
    images = None
    if detection is None and with_images:
        images = tuple(np.ascontiguousarray(capture.image(v, i)[..., ::-1])
                       for v in ("left", "right"))
    return Frame(t=float(capture.t[i]), T_world_head=capture.T_world_head[i],
                 imu_quat_wxyz=imu.quat_wxyz[j], imu_acc=imu.acc[j], images=images,
                 detection=detection)


_HIPS = np.array([sk.J["l_hip"], sk.J["r_hip"]])
_ANKLES = np.array([sk.J["l_ankle"], sk.J["r_ankle"]])
_WRISTS = np.array([sk.J["l_wrist"], sk.J["r_wrist"]])
_ELBOWS = np.array([sk.J["l_elbow"], sk.J["r_elbow"]])
_SHOULDERS = np.array([sk.J["l_shoulder"], sk.J["r_shoulder"]])
_FOREARM_BONES = np.array([sk.B["l_forearm"], sk.B["r_forearm"]])
_UPPER_ARM_BONES = np.array([sk.B["l_upper_arm"], sk.B["r_upper_arm"]])
#: the upper arms and forearms in ``skeleton.LIMB_BONES`` (the order of ``bone_rot``)
_UPPER_ARM_LIMB = [sk.LIMB_BONES.index("l_upper_arm"), sk.LIMB_BONES.index("r_upper_arm")]
_FOREARM_LIMB = [sk.LIMB_BONES.index("l_forearm"), sk.LIMB_BONES.index("r_forearm")]
#: the ankle sensors among LOWER_SITES
_ANKLE_SITES = [LOWER_SITES.index("l_ankle"), LOWER_SITES.index("r_ankle")]
#: The joints that hang from the hips (moved with them by the floor's hip shift).
_BELOW_HIPS = [sk.J[n] for n in ("l_knee", "r_knee", "l_ankle", "r_ankle")]
#: Hip-centre height over the standing headset height of an upright adult, used for the body
#: cues only until the hips are first seen (median of the Bandai training sequences: 0.57).
_HIP_RATIO_STANDING = 0.57

#: Per lower limb bone (LOWER_LIMB_IDX order): the upper bone's base, the middle joint, the
#: tip, and the lower bone's index in skeleton.BONES (its length).
_CHAINS = [(int(sk.LIMB_BONE_BASE[u]), int(sk.LIMB_BONE_BASE[b]), int(sk.LIMB_BONE_TIP[b]),
            int(sk.LIMB_BONE_IDX[b])) for u, b in zip(UPPER_LIMB_IDX, LOWER_LIMB_IDX)]


def infer_hidden_middle_joints(joints: np.ndarray, valid: np.ndarray, R_lower: np.ndarray,
                               lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joints and validity with each unseen elbow / knee whose shoulder / hip and wrist /
    ankle were seen placed at ``tip - l_lower R_lower[:, 1]`` (``R_lower``: (4, 3, 3) world
    rotations of the forearms and lower legs in LOWER_BONES order); returns copies."""
    J = np.array(joints, dtype=float)
    ok = np.array(valid, dtype=bool)
    for k, (base, mid, tip, b) in enumerate(_CHAINS):
        R = R_lower[k]
        if valid[base] and valid[tip] and not valid[mid] and np.all(np.isfinite(R)):
            J[mid] = J[tip] - lengths[b] * R[:, 1]
            ok[mid] = True
    return J, ok


_LEGS = [(sk.J[f"{s}_hip"], sk.B[f"{s}_thigh"], sk.B[f"{s}_lower_leg"],
          sk.LIMB_BONES.index(f"{s}_thigh"), sk.LIMB_BONES.index(f"{s}_lower_leg")) for s in "lr"]


class LegLengthFromFloor:
    """Online leg-length scale from the floor contact (:class:`FloorConfig`), mixed with the
    body model's (``leg_prior_weight``), and the vertical hip move that keeps the lower foot
    on the floor with the mixed lengths (``hip_shift_m``; docs/pipeline.md)."""

    def __init__(self, config: FloorConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        from egovip.vision.depth_scale import RunningQuantile

        self._s = RunningQuantile(self.config.quantile, self.config.window)
        self.scale = 1.0
        #: the floor's own scale (``scale`` is it mixed with the prior's by
        #: ``FloorConfig.leg_prior_weight``)
        self.floor_scale = 1.0
        #: vertical move of the hips (m) that keeps the lower foot on the floor with
        #: ``scale`` instead of ``floor_scale``; 0 with ``leg_prior_weight`` 0
        self.hip_shift_m = 0.0
        self._drop = None

    def step(self, joints: np.ndarray, valid: np.ndarray, bone_rot: np.ndarray,
             bone_given: np.ndarray, lengths: np.ndarray,
             prior_lengths: np.ndarray | None = None) -> np.ndarray:
        """Update from one frame; returns ``lengths`` with the leg bones scaled.
        ``prior_lengths``: (16,) the body model's expected lengths, whose legs are the
        prior's share (``FloorConfig.leg_prior_weight``); None: ``lengths``' own legs."""
        cfg = self.config
        if cfg.floor_z is None:
            return lengths
        best = None
        for hip, b_th, b_ll, i_th, i_ll in _LEGS:
            if not (valid[hip] and bone_given[i_th] and bone_given[i_ll]):
                continue
            drop = -(lengths[b_th] * bone_rot[i_th, 2, 1] + lengths[b_ll] * bone_rot[i_ll, 2, 1])
            if drop < 0.3:
                continue
            ankle_z = joints[hip, 2] - self.floor_scale * drop
            if best is None or ankle_z < best[0]:
                best = (ankle_z, (joints[hip, 2] - cfg.floor_z - cfg.ankle_height_m) / drop, drop)
        if best is not None and np.isfinite(best[1]):
            self._s.push(best[1])
            self._drop = best[2]
        if len(self._s) >= cfg.min_frames:
            lo, hi = cfg.scale_range
            self.floor_scale = float(np.clip(self._s.value(), lo, hi))
            w = cfg.leg_prior_weight
            s_prior = 1.0
            if w > 0 and prior_lengths is not None:
                legs = [b for _, b_th, b_ll, _, _ in _LEGS for b in (b_th, b_ll)]
                s_prior = float(np.sum(prior_lengths[legs]) / np.sum(np.asarray(lengths)[legs]))
            self.scale = (1.0 - w) * self.floor_scale + w * s_prior
            if w > 0 and self._drop is not None:
                self.hip_shift_m = (self.scale - self.floor_scale) * self._drop
        out = np.array(lengths, dtype=float)
        for _, b_th, b_ll, _, _ in _LEGS:
            out[[b_th, b_ll]] *= self.scale
        return out


#: De Leva's segment masses (rounded), for the upper body's centre of mass (BalanceConfig).
_M_HEAD, _M_TRUNK, _M_UPPER_ARM, _M_FOREARM = 0.08, 0.50, 0.028, 0.022
_HEAD_ABOVE_NECK = np.array([0.0, 0.0, 0.12])
_LEG_JOINTS = [(sk.J[f"{s}_hip"], sk.J[f"{s}_knee"], sk.J[f"{s}_ankle"],
                sk.LIMB_BONES.index(f"{s}_thigh"), sk.B[f"{s}_thigh"]) for s in "lr"]


def _upper_body_weights() -> np.ndarray:
    """(13,) weights of the joints in the upper body's centre of mass (``upper_body_com``):
    head at the neck, trunk 55 % hips and 45 % neck, each arm segment at its midpoint."""
    w = np.zeros(sk.K)
    w[sk.J["neck"]] += _M_HEAD + 0.45 * _M_TRUNK
    w[_HIPS] += 0.55 * _M_TRUNK / 2
    for s in "lr":
        w[sk.J[f"{s}_shoulder"]] += 0.5 * _M_UPPER_ARM
        w[sk.J[f"{s}_elbow"]] += 0.5 * (_M_UPPER_ARM + _M_FOREARM)
        w[sk.J[f"{s}_wrist"]] += 0.5 * _M_FOREARM
    return w


_UPPER_W = _upper_body_weights()
_UPPER_M = float(_UPPER_W.sum())  # head + trunk + both arms


def upper_body_com(joints: np.ndarray) -> np.ndarray:
    """(3,) centre of mass of head (``_HEAD_ABOVE_NECK`` above the neck), trunk and arms from
    the 13 joints (``BalanceConfig``)."""
    J = np.asarray(joints, float)
    return (_UPPER_W @ J[:sk.K] + _M_HEAD * _HEAD_ABOVE_NECK) / _UPPER_M


def _axis_rotation(axis, phi: float) -> np.ndarray:
    """Rotation by ``phi`` about the unit ``axis`` (Rodrigues, in scalars: called per frame)."""
    x, y, z = (float(v) for v in axis)
    c, sn = math.cos(phi), math.sin(phi)
    t = 1.0 - c
    return np.array([[c + t * x * x, t * x * y - sn * z, t * x * z + sn * y],
                     [t * x * y + sn * z, c + t * y * y, t * y * z - sn * x],
                     [t * x * z - sn * y, t * y * z + sn * x, c + t * z * z]])


class QuietStandingBalance:
    """The static-balance prior of :class:`BalanceConfig`: ``step`` detects quiet standing
    from the ankle sensors and turns the unseen thighs of a :class:`BodyState` in place."""

    def __init__(self, config: BalanceConfig, fps: float) -> None:
        self.config = config
        self.fps = float(fps)
        self._stillness = StillnessTest(fps, config.rate_max, config.acc_tol,
                                        config.still_frames)
        self.reset()

    def reset(self) -> None:
        self._stillness.reset()
        #: the forward move of the ankles applied in the last frame (m)
        self.shift_m = 0.0
        #: the last frame counted as quiet standing
        self.standing = False

    def _is_still(self, R_I: np.ndarray, acc: np.ndarray | None) -> bool:
        """Both ankle sensors still for ``still_frames`` frames (``StillnessTest``)."""
        return bool(self._stillness.step(R_I, acc).all())

    def step(self, state: BodyState, R_I_ankles: np.ndarray, acc_ankles: np.ndarray | None,
             lengths: np.ndarray) -> None:
        """``R_I_ankles``: (2, 3, 3) the ankle sensors' reported orientations (l, r);
        ``acc_ankles``: (2, 3) their specific force. Moves ``state``'s knees, ankles and
        thigh rotations when the prior applies."""
        cfg = self.config
        self.standing = self._is_still(R_I_ankles, acc_ankles)
        J = state.joints_world
        legs_free = all(not state.observed[k] and not state.observed[a] and state.bone_valid[b]
                        for _, k, a, b, _ in _LEG_JOINTS)
        fx, fy = float(state.root_rot[0, 1]), float(state.root_rot[1, 1])
        n = math.hypot(fx, fy)
        if not (legs_free and n > 1e-6 and np.isfinite(J).all()):
            self.shift_m = 0.0
            return
        fx, fy = fx / n, fy / n
        target = 0.0
        if self.standing:  # this frame's joints carry the network's thighs, uncorrected
            d = 0.5 * (J[_ANKLES[0]] + J[_ANKLES[1]]) - upper_body_com(J)
            offset = float(d[0]) * fx + float(d[1]) * fy
            target = cfg.weight * (cfg.ankle_offset_m - offset)
        self.shift_m += cfg.ramp * (target - self.shift_m)
        if abs(self.shift_m) < 1e-6:
            return
        right = (fy, -fx, 0.0)
        limit = math.radians(cfg.max_turn_deg)
        for hip, knee, ankle, b, bl in _LEG_JOINTS:
            phi = min(max(self.shift_m / max(float(lengths[bl]), 0.1), -limit), limit)
            R = _axis_rotation(right, phi)
            shank = J[ankle] - J[knee]
            J[knee] = J[hip] + R @ (J[knee] - J[hip])
            J[ankle] = J[knee] + shank
            state.bone_rot[b] = R @ state.bone_rot[b]
            state.bone_rot_all[sk.LIMB_BONE_IDX[b]] = state.bone_rot[b]


class Reconstructor:
    """The online pipeline. ``reset()`` between sequences, ``step(frame) -> BodyState``.

    Args:
        rig: the capture's rig (cameras and IMU mounts).
        config: :class:`ReconstructorConfig`.
        fps: frame rate (the orientation network's angular velocities).
        detector: a ready detector (anything with ``detect_pair``), overriding
            ``config.detector``; None loads the ONNX file lazily, on the first frame that
            has images.
        orient_net: a ready ``OrientationNetwork`` overriding ``config.orient_net``.
        body_model: ``egovip.body.BodyModel`` for the shape fit and pose parameters in
            ``run`` (loaded there if None and needed).
    """

    def __init__(self, rig, config: ReconstructorConfig | None = None, fps: float = 30.0,
                 detector=None, orient_net=None, body_model=None) -> None:
        self.config = cfg = config or ReconstructorConfig()
        self.rig = rig
        self.fps = float(fps)
        self.method = cfg.method
        self._ignored = np.array([sk.J[n] for n in cfg.ignore_detections], dtype=int)
        self._detector = detector
        self.body_model = body_model
        sites = tuple(rig.sites)
        self.sites = sites
        if cfg.method == "hg3d":
            self.imu_sites: tuple[str, ...] = ()
        else:
            want = LOWER_SITES + (UPPER_SITES if cfg.method == "ours8" else ())
            missing = [s for s in want if s not in sites]
            if missing:
                raise InputError("capture rig", f"method {cfg.method!r} needs IMUs at "
                                 f"{', '.join(want)}; missing {', '.join(missing)}")
            self.imu_sites = want
        self._imu_idx = np.array([sites.index(s) for s in self.imu_sites], dtype=int)
        mounts = [rig.imu(s) for s in self.imu_sites]
        self.R_bone_sensor = (np.stack([np.asarray(m.R_bone_sensor, float) for m in mounts])
                              if mounts else np.zeros((0, 3, 3)))
        self.fusion = MultiViewFusion(rig, cfg.multiview)
        self.calib = ImuCalibration(mounts, cfg.imu_calib, fps=fps) if mounts else None
        self.body = BodyFit(None, cfg.body_fit)
        self.legs = LegLengthFromFloor(cfg.floor)
        self.balance = QuietStandingBalance(cfg.balance, fps)
        self.out_of_view = (ArmOutOfView(cfg.out_of_view, rig.cameras)
                            if cfg.method == "ours" and cfg.out_of_view.enabled else None)
        self.wrists = (WristTracker(cfg.wrist_track, mounts[:2], fps)
                       if cfg.method == "ours" and cfg.wrist_track.enabled else None)
        # WristTrackConfig.edge_std_m: the cameras' view, to weigh the track against the network
        self._views = (self.out_of_view or ArmOutOfView(OutOfViewConfig(), rig.cameras)
                       if self.wrists is not None and cfg.wrist_track.edge_std_m > 0 else None)
        if cfg.calibration and self.calib is None:
            raise InputError("--calibration-in", f"method {cfg.method!r} has no IMU calibration "
                             "to start from a saved one")
        if cfg.calibration_passes > 1 and self.calib is None:
            raise InputError("--calibration-passes", f"method {cfg.method!r} has no IMU "
                             "calibration to learn first")
        self._orient = orient_net
        if cfg.method == "ours" and self._orient is None:
            from egovip.fusion.orient_net import OrientationNetwork

            path = (Path(cfg.orient_net) if cfg.orient_net
                    else default_orient_path(body_cues=cfg.floor.floor_z is not None))
            if not path.is_file():
                raise InputError(path, "orientation network not found (train one with egovip "
                                 "train orient, or pass --orient-net)")
            self._orient = OrientationNetwork.from_file(path, mirror=cfg.orient_mirror,
                                                        mirror_thighs=cfg.orient_mirror_thighs)
        body_cues = bool(getattr(self._orient, "body_cues", False))
        if body_cues and cfg.floor.floor_z is None:
            raise InputError("orientation network", "takes body cues (head and hip heights), "
                             "which need the floor height FloorConfig.floor_z; without a floor "
                             "use a 72-feature network such as the shipped orient_net_paper.onnx")
        self.features = OrientFeatureBuilder(self.fps, body_cues=body_cues,
                                             hold_frames=cfg.orient_hold_frames)
        n_low = len(LOWER_SITES)
        self._R_sensor_bone_low = np.swapaxes(self.R_bone_sensor[:n_low], -1, -2)
        self.report: StepReport | None = None
        self.spine_oracle_m: float | None = None
        """A known spine length (m) for diagnostics (benchmarks/ablate_pipeline.py)."""
        st = self.config.stature
        prior = self.fusion.prior
        self._wearer = WearerHeight(WearerHeightConfig(
            quantile=prior.head_quantile if prior is not None else 0.9,
            window=max(st.window, 1), min_frames=max(st.min_frames, 1)))
        self.reset()

    # ------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """Start a new sequence: forget every frame, calibration and bone length (the
        calibration restarts from ``ReconstructorConfig.calibration`` when one is given)."""
        self.fusion.reset()
        if self.calib is not None:
            self.calib.reset()
            if self.config.calibration:
                self.calib.load(self.config.calibration)
        self.body.reset()
        self.features.reset()
        self._rf: dict | None = None  # orient_refeature's ring arrays
        self.legs.reset()
        self.balance.reset()
        if self.out_of_view is not None:
            self.out_of_view.reset()
        if self.wrists is not None:
            self.wrists.reset()
        self._wearer.reset()
        self._wearer_height: float | None = None
        self._standing_height: float | None = None
        self._hip_height: float | None = None
        if self._orient is not None:
            self._orient.reset()
        self._state: BodyState | None = None
        self._leg_prior_cache: tuple[float, np.ndarray] | None = None
        self._R_root = np.eye(3)
        self._root_known = False
        self.report = None

    @property
    def detector(self):
        if self._detector is None:
            from egovip.vision.detector import Detector

            path = Path(self.config.detector or default_detector_path(self.method))
            if not path.is_file():
                raise InputError(path, f"detector for method {self.method!r} not found (train "
                                 "one with egovip train detector, or pass --detector)")
            self._detector = Detector.from_file(path, threads=self.config.detector_threads)
            if self.method == "hg3d" and getattr(self._detector, "variant", "hg3d") != "hg3d":
                log.warning("method hg3d with a %r detector: its visibility is ignored",
                            self._detector.variant)
        return self._detector

    # ------------------------------------------------------------------------------ one frame
    def step(self, frame: Frame) -> BodyState:
        """Reconstruct one frame (online). The details go to ``self.report``."""
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        det = frame.detection
        self._wearer_height = self._update_wearer(frame)
        if det is None:
            if frame.images is None:
                raise InputError("frame", "needs images or a detection")
            left, right = frame.images
            cams = (self.rig.camera("left"), self.rig.camera("right"))
            if self.config.stature.depth_scale and getattr(self.detector, "depth_scale", None):
                det = self.detector.detect_pair(left, right, *cams,
                                                wearer_height=self._wearer_height)
            else:  # any object with detect_pair(left, right, cam_left, cam_right)
                det = self.detector.detect_pair(left, right, *cams)
        timings["detector"] = (time.perf_counter() - t0) * 1e3
        visible = np.asarray(det.visible, bool)
        if self.method == "hg3d":
            visible = np.ones_like(visible)
        elif self._ignored.size:
            visible = visible.copy()
            visible[:, self._ignored] = False
        dframe = DetectionFrame(px=det.px, depth=det.depth, conf=det.conf, visible=visible,
                                p_head=det.p_head)
        t1 = time.perf_counter()
        prev = None if self._state is None else self._prev_fusion
        self.fusion.spine_target_m = self._spine_target(frame)
        mv = self.fusion.step(dframe, frame.T_world_head, prev)
        timings["multiview"] = (time.perf_counter() - t1) * 1e3

        bone_rot = np.full((8, 3, 3), np.nan)
        bone_given = np.zeros(8, bool)
        arm_w = (0.0, 0.0)
        imu_res = None
        upper = None
        conf = np.where(visible, det.conf, 0.0).max(0)
        J = mv.joints_world
        fit_valid = mv.valid
        torso = [sk.J[n] for n in sk.TORSO_JOINTS]
        if np.all(mv.valid[torso]):
            self._R_root = sk.root_rotation(J)
            self._root_known = True
        elif self._state is not None and np.all(np.isfinite(self._state.root_rot)):
            self._R_root = self._state.root_rot
        if self.calib is not None:
            t2 = time.perf_counter()
            q = np.asarray(frame.imu_quat_wxyz, float)
            if q.shape != (len(self.sites), 4):
                raise InputError("frame imu_quat_wxyz", f"expected ({len(self.sites)}, 4) for "
                                 f"sites {list(self.sites)}, got {q.shape}")
            q = q[self._imu_idx]
            acc_all = None if frame.imu_acc is None else np.asarray(frame.imu_acc, float)
            acc_used = None if acc_all is None else acc_all[self._imu_idx]
            imu_res = self.calib.step(q, J, mv.valid, conf, mv.bone_lengths, acc=acc_used,
                                      root_rot=self._R_root if self._root_known else None)
            n_low = len(LOWER_SITES)
            bone_rot[LOWER_LIMB_IDX] = imu_res.R_world_bone[:n_low]
            bone_given[LOWER_LIMB_IDX] = True
            if self.config.infer_hidden_middle:
                J, fit_valid = infer_hidden_middle_joints(J, fit_valid, bone_rot[LOWER_LIMB_IDX],
                                                          mv.bone_lengths)
            timings["imu_calib"] = (time.perf_counter() - t2) * 1e3
            if self.method == "ours8":
                bone_rot[UPPER_LIMB_IDX] = imu_res.R_world_bone[n_low:]
                bone_given[UPPER_LIMB_IDX] = True
            else:
                t3 = time.perf_counter()
                acc = acc_used[:n_low]
                R_world_sensor = imu_res.R_W[:n_low] @ imu_res.R_I[:n_low]
                a_world = np.einsum("sij,sj->si", R_world_sensor, acc) + GRAVITY_WORLD
                seen = fit_valid[UPPER_TIP] & fit_valid[UPPER_BASE]
                d_up = normalize(np.where(seen[:, None], J[UPPER_TIP] - J[UPPER_BASE], 1.0))
                x = self.features.step(imu_res.R_world_bone[:n_low], a_world, self._R_root,
                                       d_up, seen, **self._body_cues(frame, J, mv.valid),
                                       imu_features=not self.config.orient_refeature)
                if self.config.orient_refeature:
                    upper = self._refeatured_step(x, imu_res, acc_used[:n_low])
                else:
                    upper = self._orient.step(x, self._R_root)
                bone_rot[UPPER_LIMB_IDX] = upper
                if self.wrists is not None:  # WristTrackConfig: the IMU over detector gaps
                    bl = mv.bone_lengths
                    bone_rot[UPPER_LIMB_IDX[:2]] = self.wrists.step(
                        a_world[:2], imu_res.R_world_bone[:2], J[_WRISTS], mv.valid[_WRISTS],
                        mv.valid[_ELBOWS], J[_SHOULDERS], bl[_FOREARM_BONES],
                        bl[_UPPER_ARM_BONES], upper[:2], in_view=self._in_view(frame))
                    arm_w = (float(self.wrists.weight[0]), float(self.wrists.weight[1]))
                bone_given[UPPER_LIMB_IDX] = True
                timings["orient_net"] = (time.perf_counter() - t3) * 1e3
        t4 = time.perf_counter()
        lengths = mv.bone_lengths
        arm_moved: list[tuple[int, np.ndarray]] = []
        if self.method == "ours" and upper is not None and self.config.arm_fusion.enabled:
            J, arm_moved = self._fuse_seen_arms(J, fit_valid, bone_rot, lengths,
                                                imu_res.n_samples[:2])
        shift = 0.0
        if bone_given.any():
            lengths = self.legs.step(J, mv.valid, bone_rot, bone_given, lengths,
                                     self._stature_leg_prior(lengths))
            shift = self.legs.hip_shift_m
            if shift and mv.valid[_HIPS].all():  # FloorConfig.leg_prior_weight
                J = J.copy()
                J[_HIPS, 2] += shift
            else:
                shift = 0.0
        state = self.body.step(J, fit_valid, bone_rot if bone_given.any() else None,
                               bone_given if bone_given.any() else None, lengths)
        state.observed = state.observed & mv.valid  # an inferred elbow / knee was not seen
        fused = state.joints_world
        if self.method == "ours" and imu_res is not None and self.config.balance.weight > 0:
            fused = state.joints_world.copy()  # BalanceConfig: quiet standing
            self.balance.step(state, imu_res.R_I[_ANKLE_SITES],
                              None if acc_used is None else acc_used[_ANKLE_SITES], lengths)
        raise_deg = (0.0, 0.0)
        if self.out_of_view is not None and upper is not None:
            if fused is state.joints_world:  # OutOfViewConfig: not fed back either
                fused = state.joints_world.copy()
            self.out_of_view.step(state, frame.T_world_head)
            raise_deg = (float(self.out_of_view.turn_deg[0]), float(self.out_of_view.turn_deg[1]))
        timings["body_fit"] = (time.perf_counter() - t4) * 1e3
        self._state = state
        # the multi-view step's previous frame without the floor's hip move (and without
        # the balance prior's leg turn), so that the hips it gives, and the floor scale
        # measured on them, stay the detector's
        self._prev_fusion = fused
        if shift:
            self._prev_fusion = fused.copy()
            moved = [*_HIPS, *(j for j in _BELOW_HIPS if not state.observed[j])]
            self._prev_fusion[moved, 2] -= shift
        if arm_moved:  # ArmFusionConfig: the seen arm joints go back as the detector had them
            if self._prev_fusion is fused:
                self._prev_fusion = fused.copy()
            for j, p in arm_moved:
                self._prev_fusion[j] = p
        latency = (time.perf_counter() - t0) * 1e3
        if frame.detection is not None:  # detections made elsewhere: count their own time
            latency += float(getattr(frame.detection, "latency_ms", 0.0))
            timings["detector"] = float(getattr(frame.detection, "latency_ms", 0.0))
        self.report = StepReport(det, mv, imu_res, upper, timings, latency, float(frame.t),
                                 arm_w, raise_deg)
        return state

    def _refeatured_step(self, x: np.ndarray, imu_res, acc: np.ndarray) -> np.ndarray:
        """``orient_refeature``: this frame's features ``x`` join the window, whose rotation,
        angular-velocity and acceleration blocks are then recomputed from each frame's
        ``R^I (R^SI)^-1``, ``R^I acc`` and root with this frame's ``R^W`` (the rest, visual
        directions and body cues, as made), and the network runs on it. The last
        ``window + 1`` frames are kept in ring arrays (the extra one for the first row's
        angular velocity)."""
        n_low = len(LOWER_SITES)
        win = self._orient.window
        W1 = win + 1
        if self._rf is None:
            self._rf = {"M": np.zeros((W1, n_low, 3, 3)), "u": np.zeros((W1, n_low, 3)),
                        "P": np.zeros((W1, 3, 3)), "X": np.zeros((W1, len(x)), np.float32),
                        "n": 0}
        rf = self._rf
        R_I = imu_res.R_I[:n_low]
        k = rf["n"] % W1
        rf["M"][k] = R_I @ self._R_sensor_bone_low
        rf["u"][k] = (R_I @ acc[:, :, None])[..., 0]
        rf["P"][k] = self._R_root.T
        rf["X"][k] = x
        rf["n"] += 1
        n = min(rf["n"], W1)
        order = (np.arange(rf["n"] - n, rf["n"])) % W1  # oldest first
        A = rf["P"][order][:, None] @ imu_res.R_W[:n_low][None]  # (n, 4, 3, 3): R_root^T R^W
        R_N = A @ rf["M"][order]  # eq. 11 with this frame's R^W
        a_N = (A @ rf["u"][order][..., None])[..., 0] + (rf["P"][order] @ GRAVITY_WORLD)[:, None]
        omega = matrix_to_rotvec(R_N[1:] @ np.swapaxes(R_N[:-1], -1, -2)) * self.fps
        first_ever = rf["n"] <= win  # then the window starts at the first frame: no velocity
        m = min(n, win)
        X = rf["X"][order[n - m:]].copy()
        X[:, ROT] = R_N[n - m:].reshape(m, 36)
        if first_ever:
            X[0, OMEGA] = 0.0
            X[1:, OMEGA] = omega.reshape(-1, 12)
        else:
            X[:, OMEGA] = omega.reshape(m, 12)
        X[:, ACC] = a_N[n - m:].reshape(m, 12)
        self._orient.load_window(X)
        return self._orient.predict(self._R_root)

    def _fuse_seen_arms(self, J: np.ndarray, fit_valid: np.ndarray, bone_rot: np.ndarray,
                        lengths: np.ndarray, calib_samples: np.ndarray
                        ) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
        """``ArmFusionConfig``: each arm whose wrist the multi-view step has, its elbow and
        wrist (or, with the elbow unseen, its upper arm in ``bone_rot``, in place) fused with
        the forearm IMU, whose std follows its calibration's ``calib_samples`` (l, r).
        Returns the new joints and the seen joints moved, with their multi-view positions
        (so that the next multi-view step starts from those)."""
        moved: list[tuple[int, np.ndarray]] = []
        out = J
        cfg = self.config.arm_fusion
        for i in range(2):
            s, e, w = _SHOULDERS[i], _ELBOWS[i], _WRISTS[i]
            if not fit_valid[w] or not np.isfinite(J[s]).all():
                continue
            ua, fa = _UPPER_ARM_LIMB[i], _FOREARM_LIMB[i]
            e_new, w_new, U = fuse_seen_arm(
                cfg, J[s], J[e], J[w], bool(fit_valid[e]), bone_rot[ua],
                bone_rot[fa][:, 1], float(lengths[_UPPER_ARM_BONES[i]]),
                float(lengths[_FOREARM_BONES[i]]), int(calib_samples[i]))
            if out is J:
                out = J.copy()
            moved.append((w, J[w].copy()))
            out[w] = w_new
            if fit_valid[e]:
                moved.append((e, J[e].copy()))
                out[e] = e_new
            else:
                bone_rot[ua] = U
        return out, moved

    def _update_wearer(self, frame: Frame) -> float | None:
        """This frame's stature cue: the running quantile of the headset height over the
        floor (None for hg3d, without a floor, with the cue off or before
        ``StatureConfig.min_frames``). The quantile itself is kept as ``_standing_height``
        for the orientation network's body cues either way."""
        cfg, floor_z = self.config.stature, self.config.floor.floor_z
        if self.method == "hg3d" or floor_z is None:
            return None  # the paper's visual-only baseline stays as it was
        self._standing_height = self._wearer.step(float(frame.T_world_head[2, 3]) - floor_z)
        return self._standing_height if cfg.enabled else None

    def _in_view(self, frame):
        """``ArmOutOfView.in_view`` for this frame's camera poses (None without
        ``WristTrackConfig.edge_std_m`` or a finite headset pose). The poses are computed at
        the first call only: most frames have no arm in a gap and make none."""
        if self._views is None:
            return None
        T = np.asarray(frame.T_world_head, float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            return None
        views, Ts = self._views, []

        def in_view(P):
            if not Ts:
                Ts.extend(T @ np.asarray(c.T_head_cam, float) for c in views.cameras)
            return views.in_view(Ts, P)

        return in_view

    def _body_cues(self, frame: Frame, joints: np.ndarray, valid: np.ndarray) -> dict:
        """The orientation network's body cues of this frame (``OrientFeatureBuilder.step``):
        the headset position, its drop below the standing height and the hip centre's height
        over the floor over the standing height (the last known when the hips are missing)."""
        if not self.features.body_cues:
            return {}
        floor_z = float(self.config.floor.floor_z)
        p_head = np.asarray(frame.T_world_head, float)[:3, 3]
        H = self._standing_height if self._standing_height else p_head[2] - floor_z
        if not H > 0.2:
            raise InputError("FloorConfig.floor_z", f"the headset is {H:.2f} m over the floor "
                             f"z = {floor_z}: the body cues need the real floor height")
        if valid[_HIPS].all():
            self._hip_height = float(joints[_HIPS, 2].mean()) - floor_z
        hip = self._hip_height if self._hip_height is not None else _HIP_RATIO_STANDING * H
        return {"p_world_head": p_head, "head_drop_m": p_head[2] - floor_z - H,
                "hip_ratio": hip / H}

    def _stature_leg_prior(self, lengths: np.ndarray) -> np.ndarray | None:
        """The bone prior's lengths given the stature cue's spine alone (the floor's partner
        in ``LegLengthFromFloor``: their per-capture leg errors run opposite, -0.88
        correlated on the validation captures, since the detector's hip height and the
        stature both regress to the mean body); None without the cue."""
        prior, L = self.fusion.prior, self.fusion.spine_target_m
        if prior is None or L is None or self.config.floor.leg_prior_weight <= 0:
            return None
        if self._leg_prior_cache is None or self._leg_prior_cache[0] != L:
            self._leg_prior_cache = (L, prior.conditional_on_bone(sk.B["spine"], L))
        return self._leg_prior_cache[1]

    def _spine_target(self, frame: Frame) -> float | None:
        """The spine length the hips are pulled to (``MultiViewFusion.spine_target_m``)."""
        prior = self.fusion.prior
        if self.method == "hg3d":
            return None
        if self.spine_oracle_m is not None:
            return float(self.spine_oracle_m)
        H = self._wearer_height
        if H is None or prior is None or prior.spine_from_head is None:
            return None
        return prior.spine_from_head_height(H)

    def _load_calibration_state(self, states: list[dict]) -> None:
        for c, st in zip(self.calib.calibrators, states, strict=True):
            c.load_state_dict(st)

    def save_calibration(self, path: str | Path) -> Path:
        """Write the IMU calibration learnt so far (``ReconstructorConfig.calibration`` of a
        later capture of the same wearer and sensors starts from it)."""
        if self.calib is None:
            raise InputError("--calibration-out", f"method {self.method!r} has no IMU calibration")
        return self.calib.save(path)

    # ------------------------------------------------------------------------------ a capture
    def run(self, capture, detections=None, progress: bool = True,
            on_frame: Callable[[int, BodyState, StepReport], None] | None = None) -> Result:
        """``reset()``, then ``step`` over every frame of a loaded capture, then the shape
        fit and the pose parameters. ``detections``: an ``egovip.vision.Detections`` of the
        capture (``egovip detect``) to skip the network. ``on_frame(i, state, report)`` is
        called after each step (streaming)."""
        from tqdm import tqdm

        T = capture.n_frames
        if detections is not None and detections.n_frames != T:
            raise InputError("detections", f"{detections.n_frames} frames, the capture has {T}")
        learnt = None
        passes = self.config.calibration_passes if self.calib is not None else 1
        for p in range(passes - 1):  # calibration passes (offline): only R^W is kept
            self.reset()
            if learnt is not None:
                self._load_calibration_state(learnt)
            for i in tqdm(range(T), desc=f"calibrate {self.method} ({p + 1}/{passes - 1})",
                          unit="frame", disable=not progress, leave=False):
                self.step(frame_from_capture(capture, i,
                                             None if detections is None else detections.frame(i)))
            learnt = [c.state_dict() for c in self.calib.calibrators]
        self.reset()
        if learnt is not None:
            self._load_calibration_state(learnt)
        states: list[BodyState] = []
        reports: list[StepReport] = []
        for i in tqdm(range(T), desc=f"reconstruct {self.method}", unit="frame",
                      disable=not progress, leave=False):
            det = None if detections is None else detections.frame(i)
            state = self.step(frame_from_capture(capture, i, det))
            states.append(state)
            reports.append(self.report)
            if on_frame is not None:
                on_frame(i, state, self.report)
        return self._result(capture, states, reports)

    def _result(self, capture, states: list[BodyState], reports: list[StepReport]) -> Result:
        cfg = self.config
        T = len(states)
        joints = np.stack([s.joints_world for s in states])
        bone_rot_all = np.stack([s.bone_rot_all for s in states])
        root_pos = np.stack([s.root_pos for s in states])
        root_rot = np.stack([s.root_rot for s in states])
        valid = np.isfinite(joints).all((1, 2)) & np.isfinite(root_rot).all((1, 2))
        lengths = states[-1].bone_lengths if T else sk.DEFAULT_BONE_LENGTHS
        shape = np.full(6, 0.5)
        pose = None
        if cfg.fit_shape or cfg.pose_params:
            bm = self._body_model()
            if cfg.fit_shape and valid.sum() >= 10:
                from egovip.body import fit_shape_from_posed

                sub = np.flatnonzero(valid)[:: max(1, int(valid.sum()) // 300)]
                fit = fit_shape_from_posed(bm, joints[sub])
                shape = fit.shape.as_array()
            if cfg.pose_params and valid.any():
                from egovip.body import Shape

                rest = bm.rest(Shape.from_array(shape))
                pose = np.full((T, 31, 4, 4), np.nan)
                ok = np.flatnonzero(valid)
                posed = bm.pose_batch(rest, root_pos[ok], root_rot[ok], bone_rot_all[ok],
                                      chunk=64, with_vertices=False)
                pose[ok] = posed.anny_pose
        dets = [r.detection for r in reports]
        stage_ms = {s: np.array([r.timings_ms.get(s, np.nan) for r in reports]) for s in STAGES}
        return Result(
            method=self.method, fps=capture.fps, t=np.asarray(capture.t, float)[:T],
            joints=joints, joint_observed=np.stack([s.observed for s in states]),
            joint_conf=np.stack([np.where(d.visible, d.conf, 0.0).max(0) for d in dets]),
            bone_rot=np.stack([s.bone_rot for s in states]),
            bone_valid=np.stack([s.bone_valid for s in states]), bone_rot_all=bone_rot_all,
            root_pos=root_pos, root_rot=root_rot, shape=shape, bone_lengths=lengths,
            valid=valid, latency_ms=np.array([r.latency_ms for r in reports]), pose=pose,
            det_px=np.stack([d.px for d in dets]),
            det_visible=np.stack([np.asarray(d.visible, bool) for d in dets]),
            det_conf=np.stack([d.conf for d in dets]), stage_ms=stage_ms,
            arm_imu_weight=np.array([r.arm_imu_weight for r in reports], dtype=float),
            arm_raise_deg=np.array([r.arm_raise_deg for r in reports], dtype=float),
            imu_R_W=(np.stack([r.imu.R_W for r in reports])
                     if reports and all(r.imu is not None for r in reports) else None),
            imu_sites=(tuple(reports[0].imu.sites)
                       if reports and all(r.imu is not None for r in reports) else None),
            config={"reconstructor": cfg.to_dict(), "capture": str(capture.path),
                    "detector": getattr(self._detector, "name", None)})

    def _body_model(self):
        if self.body_model is None:
            from egovip.body import BodyModel

            self.body_model = BodyModel.load()
        return self.body_model


def reconstruct(capture, config: ReconstructorConfig | None = None, detections=None,
                progress: bool = True, **kwargs) -> Result:
    """One call: a :class:`Reconstructor` for the capture's rig and frame rate, run over it."""
    rec = Reconstructor(capture.rig, config, fps=capture.fps, **kwargs)
    return rec.run(capture, detections=detections, progress=progress)


__all__ = [
    "METHODS",
    "UPPER_BONES",
    "Frame",
    "Reconstructor",
    "ReconstructorConfig",
    "Result",
    "StepReport",
    "frame_from_capture",
    "is_result_file",
    "load_result",
    "reconstruct",
    "save_result",
]
