"""The eyeglasses headset: two downward fisheye cameras, an optional forward camera, and
the IMU mounts on the limbs (paper 3.1, figures 2 and 8a).

Frames (docs/conventions.md): the headset frame ``head`` has its origin at the nose bridge,
x = wearer's right, y = forward, z = up. Cameras use OpenCV axes (x image right, y image down,
z optical axis); ``T_head_cam`` maps camera to headset coordinates. The downward cameras sit
at the lower outer corners of the frame, look down and a little back toward the torso and a
little outward, with image "down" (y_cam) toward the front: the torso is near the top of the
image, the legs further down and smaller (paper fig. 2b). The right camera is the exact mirror
of the left one across the headset's x = 0 plane (:func:`mirror_T_head_cam`), so the right
image flipped left-right is what a left camera would see of a mirrored body (paper 4.2).

IMU mounts (paper eq. 8, fig. 8a): each sensor has a nominal wear pose on its bone,
``R^SI = R_bone_sensor``. An Xsens MTw on a strap has its x axis along the bone toward the
bone's tip and its z axis out of the limb surface, so ``R_bone_sensor`` follows from the
side of the limb it is strapped to (:func:`strap_R_bone_sensor`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_json
from egovip.geometry import make_T, matrix_to_quat_wxyz, normalize, rot_x, rot_y
from egovip.rig.fisheye import (
    FisheyeCamera,
    field_array,
    field_number,
    field_value,
    rotation_from_dict,
)

#: Version of the rig block written by :meth:`Rig.to_dict`.
RIG_FORMAT_VERSION = 1
_ROT_TOL = 1e-6


# -- cameras -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class HeadsetConfig:
    """Geometry of the default headset. Lengths in metres (headset frame), angles in degrees."""

    cam_x: float = 0.07
    """Lateral offset of each downward camera from the nose bridge (left at -x, right at +x)."""
    cam_y: float = 0.01
    """Forward offset of the downward cameras (they sit on the front of the frame)."""
    cam_z: float = -0.02
    """Height of the downward cameras (below the nose bridge: the frame's lower corners)."""
    pitch_back_deg: float = 20.0
    """Tilt of the downward optical axis from straight down toward the back (the torso)."""
    toe_out_deg: float = 10.0
    """Tilt of the downward optical axis outward (left camera to -x, right camera to +x)."""
    image_size: int = 320
    """Downward image width and height (the paper's m = 320)."""
    fov_deg: float = 160.0
    """Downward field of view; its circle touches the image border."""
    distortion: tuple[float, float, float, float] = (0.0035, 0.0007, -0.0021, 0.0002)
    """k1..k4 of the downward lenses: small, of the size real fisheye calibrations have."""
    forward_x: float = 0.07
    """Lateral offset of the optional forward camera (top outer corner, wearer's right)."""
    forward_y: float = 0.01
    """Forward offset of the forward camera."""
    forward_z: float = 0.02
    """Height of the forward camera (above the nose bridge: the frame's top corner)."""
    forward_fov_deg: float = 121.0
    """Field of view of the forward camera (paper 3.1: 121 deg)."""
    forward_size: tuple[int, int] = (640, 480)
    """Forward image (width, height); its FoV circle touches the top and bottom borders."""


def downward_R_head_cam(pitch_back_deg: float, toe_out_deg: float) -> np.ndarray:
    """Rotation ``R_head_cam`` of the LEFT downward camera.

    Start looking straight down (z_cam = -z_head) with image down toward the front
    (y_cam = +y_head, hence image right x_cam = -x_head, the wearer's left), pitch the axis
    back about the headset x axis by ``pitch_back_deg``, then toe it out (toward -x) about
    the headset y axis by ``toe_out_deg``. The right camera is the mirror of this one.
    """
    R0 = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    return rot_y(math.radians(toe_out_deg)) @ rot_x(-math.radians(pitch_back_deg)) @ R0


def forward_R_head_cam() -> np.ndarray:
    """Rotation of a camera looking forward (z_cam = +y_head) with image down = -z_head."""
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def default_cameras(
    config: HeadsetConfig | None = None, forward_camera: bool = False
) -> list[FisheyeCamera]:
    """The "left" and "right" downward cameras (and "forward" if asked) of ``config``."""
    c = config or HeadsetConfig()
    R_head_left = downward_R_head_cam(c.pitch_back_deg, c.toe_out_deg)
    T_left = make_T(R_head_left, [-c.cam_x, c.cam_y, c.cam_z])
    left = FisheyeCamera.equidistant("left", c.image_size, c.fov_deg, T_left, c.distortion)
    # The right camera is the left one mirrored; its image is the left image of a mirrored
    # world, flipped left-right (cx' = W - 1 - cx).
    cams = [left, left.flipped("right")]
    if forward_camera:
        T_fwd = make_T(forward_R_head_cam(), [c.forward_x, c.forward_y, c.forward_z])
        cams.append(FisheyeCamera.equidistant("forward", c.forward_size, c.forward_fov_deg, T_fwd,
                                              c.distortion))
    return cams


# -- IMU mounts ----------------------------------------------------------------------------------
def strap_R_bone_sensor(radial_dir_bone: np.ndarray) -> np.ndarray:
    """``R_bone_sensor`` of a sensor strapped on the limb side ``radial_dir_bone`` (a unit
    vector of the bone frame orthogonal to the bone's y axis): sensor x along the bone
    (bone +y, toward the tip), sensor z out of the limb surface (``radial_dir_bone``),
    sensor y = z x x."""
    sx = np.array([0.0, 1.0, 0.0])
    sz = normalize(np.asarray(radial_dir_bone, dtype=float))
    return np.stack([sx, np.cross(sz, sx), sz], axis=-1)


def mirror_R_bone_sensor(R_bone_sensor: np.ndarray) -> np.ndarray:
    """The physically mirrored mount (a right-side sensor worn like a left-side one):
    ``S R diag(1, -1, 1)``, S = diag(-1, 1, 1). The mirrored bone frame has its x axis
    negated (``S R S`` of the skeleton); the sensor keeps x along the bone and z out of the
    limb, so its y axis flips. (``S R S`` would turn the sensor's x against the bone.)"""
    R = np.asarray(R_bone_sensor, dtype=float)
    return np.diag([-1.0, 1.0, 1.0]) @ R @ np.diag([1.0, -1.0, 1.0])


#: Nominal mounts of the left-side sites: (fraction along the bone from its base, radial
#: offset in m, side of the limb in the bone frame). The bone frame's z is the body's forward
#: direction in the rest pose and x = y cross z points to the wearer's right on both sides,
#: so bone -x is the lateral side of a left limb. Right sites are the mirror.
_LEFT_MOUNTS: dict[str, tuple[float, float, tuple[float, float, float]]] = {
    # a watch-like strap on the back of the wrist (lateral with the palm facing the thigh)
    "l_wrist": (0.85, 0.03, (-1.0, 0.0, 0.0)),
    # on the shin just above the ankle, front side
    "l_ankle": (0.85, 0.04, (0.0, 0.0, 1.0)),
    # Xsens placement: the lateral side of the upper arm and of the thigh, mid-bone
    "l_upper_arm": (0.5, 0.045, (-1.0, 0.0, 0.0)),
    "l_thigh": (0.5, 0.07, (-1.0, 0.0, 0.0)),
}


@dataclass(frozen=True, eq=False)
class ImuMount:
    """Where and how one IMU is worn on its bone (nominal; the real offset R^W is estimated
    online, paper 4.4).

    Attributes:
        site: one of ``skeleton.IMU_SITES_8``.
        bone: the bone it is strapped to; must be ``skeleton.IMU_SITE_BONE[site]``.
        R_bone_sensor: (3, 3) nominal wear pose ``R^SI`` (paper fig. 8a): sensor axes in the
            bone frame.
        offset_frac: position along the bone from its base joint, as a fraction of its length.
        radial_offset_m: distance of the sensor from the bone axis (m).
        radial_dir_bone: (3,) unit direction of that offset in the bone frame (orthogonal to y).
    """

    site: str
    bone: str
    R_bone_sensor: np.ndarray
    offset_frac: float
    radial_offset_m: float
    radial_dir_bone: np.ndarray

    def __post_init__(self) -> None:
        if self.site not in sk.IMU_SITES_8:
            raise InputError("imu", f"site: unknown IMU site {self.site!r}; known sites: "
                             f"{', '.join(sk.IMU_SITES_8)}")
        src = f"imu {self.site!r}"
        if self.bone != sk.IMU_SITE_BONE[self.site]:
            raise InputError(src, f"bone: the {self.site} site is on the "
                             f"{sk.IMU_SITE_BONE[self.site]}, got {self.bone!r}")
        R = _array(src, "R_bone_sensor", self.R_bone_sensor, (3, 3))
        if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
            raise InputError(src, "R_bone_sensor is not a proper rotation")
        d = _array(src, "radial_dir_bone", self.radial_dir_bone, (3,))
        if abs(np.linalg.norm(d) - 1.0) > 1e-6 or abs(d[1]) > 1e-6:
            raise InputError(src, f"radial_dir_bone must be a unit vector orthogonal to the bone "
                             f"(y) axis, got {d.tolist()}")
        for key, lo, hi in (("offset_frac", 0.0, 1.0), ("radial_offset_m", 0.0, 0.5)):
            v = getattr(self, key)
            number = not isinstance(v, bool) and isinstance(v, int | float | np.floating)
            if not (number and lo <= v <= hi):
                raise InputError(src, f"{key} must be a number in [{lo}, {hi}], got {v!r}")
            object.__setattr__(self, key, float(v))
        object.__setattr__(self, "R_bone_sensor", R)
        object.__setattr__(self, "radial_dir_bone", d)

    def p_bone(self, bone_length: float) -> np.ndarray:
        """The sensor's position (3,) in its bone frame for a bone of ``bone_length`` m."""
        along = np.array([0.0, self.offset_frac * bone_length, 0.0])
        return along + self.radial_offset_m * self.radial_dir_bone

    def to_dict(self) -> dict:
        return {
            "site": self.site,
            "bone": self.bone,
            "R_bone_sensor": {
                "quat_wxyz": [float(v) for v in matrix_to_quat_wxyz(self.R_bone_sensor)]
            },
            "offset_frac": self.offset_frac,
            "radial_offset_m": self.radial_offset_m,
            "radial_dir_bone": [float(v) for v in self.radial_dir_bone],
        }

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "imu", where: str = "") -> ImuMount:
        pre = f"{where}." if where else ""
        site = field_value(d, "site", source, pre)
        if site not in sk.IMU_SITES_8:
            raise InputError(source, f"field {pre}site: unknown IMU site {site!r}; known sites: "
                             f"{', '.join(sk.IMU_SITES_8)}")
        R = rotation_from_dict(field_value(d, "R_bone_sensor", source, pre), source,
                               f"{pre}R_bone_sensor")
        try:
            return cls(
                site=site,
                bone=str(field_value(d, "bone", source, pre)),
                R_bone_sensor=R,
                offset_frac=field_number(d, "offset_frac", source, pre),
                radial_offset_m=field_number(d, "radial_offset_m", source, pre),
                radial_dir_bone=field_array(d, "radial_dir_bone", (3,), source, pre),
            )
        except InputError as e:
            raise InputError(source, f"{where or 'imu'}: {e.problem}") from None


def default_imu_mount(site: str) -> ImuMount:
    """The nominal mount of an IMU site (left sites from ``_LEFT_MOUNTS``, right sites their
    mirror: the radial side's x flips, ``R_bone_sensor`` by :func:`mirror_R_bone_sensor`)."""
    if site not in sk.IMU_SITES_8:
        raise InputError(
            "imu", f"site: unknown IMU site {site!r}; known sites: {', '.join(sk.IMU_SITES_8)}"
        )
    left = "l_" + site[2:]
    frac, radial, side = _LEFT_MOUNTS[left]
    d = np.asarray(side, dtype=float)
    R = strap_R_bone_sensor(d)
    if site.startswith("r_"):
        d = np.array([-1.0, 1.0, 1.0]) * d + 0.0  # (+ 0.0: no negative zero in files)
        R = mirror_R_bone_sensor(R)
    return ImuMount(site, sk.IMU_SITE_BONE[site], R, frac, radial, d)


# -- the rig ---------------------------------------------------------------------------------------
@dataclass(eq=False)
class Rig:
    """The headset's cameras and the body-worn IMUs: the ``rig`` block of ``capture.json``."""

    cameras: list[FisheyeCamera]
    imus: list[ImuMount] = field(default_factory=list)
    name: str = "egovip-glasses"

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise InputError(f"rig {self.name!r}", f"cameras: duplicate camera names {names}")
        sites = [m.site for m in self.imus]
        if len(set(sites)) != len(sites):
            raise InputError(f"rig {self.name!r}", f"imus: duplicate IMU sites {sites}")

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def sites(self) -> tuple[str, ...]:
        return tuple(m.site for m in self.imus)

    def camera(self, name: str) -> FisheyeCamera:
        """The camera called ``name``; a ValueError listing the rig's cameras otherwise."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise ValueError(
            f"rig {self.name!r} has no camera {name!r}; cameras: {', '.join(self.camera_names)}"
        )

    def imu(self, site: str) -> ImuMount:
        """The IMU mount at ``site``; a ValueError listing the rig's sites otherwise."""
        for m in self.imus:
            if m.site == site:
                return m
        raise ValueError(
            f"rig {self.name!r} has no IMU at {site!r}; sites: {', '.join(self.sites)}"
        )

    def to_dict(self) -> dict:
        """JSON-friendly rig block (see docs/rig.md)."""
        return {
            "version": RIG_FORMAT_VERSION,
            "name": self.name,
            "units": "metres",
            "head_frame": "origin nose bridge; x wearer's right, y forward, z up",
            "cameras": [c.to_dict() for c in self.cameras],
            "imus": [m.to_dict() for m in self.imus],
        }

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "rig") -> Rig:
        """Read :meth:`to_dict`'s block; InputError naming ``source`` and the field."""
        if not isinstance(d, Mapping):
            raise InputError(source, "the rig block must be a JSON object")
        version = field_value(d, "version", source)
        if version != RIG_FORMAT_VERSION:
            raise InputError(source, f"field version: unsupported rig format {version!r} "
                             f"(this egovip reads {RIG_FORMAT_VERSION})")
        cams = field_value(d, "cameras", source)
        imus = field_value(d, "imus", source)
        for key, v in (("cameras", cams), ("imus", imus)):
            if not isinstance(v, list):
                raise InputError(source, f"field {key} must be a list")
        name = d.get("name", "rig")
        if not isinstance(name, str):
            raise InputError(source, f"field name must be a string, got {name!r}")
        try:
            return cls(
                cameras=[
                    FisheyeCamera.from_dict(c, source, f"cameras[{i}]") for i, c in enumerate(cams)
                ],
                imus=[ImuMount.from_dict(m, source, f"imus[{i}]") for i, m in enumerate(imus)],
                name=name,
            )
        except InputError as e:
            if e.source == source:
                raise
            raise InputError(source, e.problem) from None

    def save_json(self, path: str | Path) -> Path:
        """Write the rig block as a JSON file."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load_json(cls, path: str | Path) -> Rig:
        """Read a rig file, or the ``rig`` block of a ``capture.json``."""
        path = Path(path)
        d = load_json(path, "rig file")
        if isinstance(d, Mapping) and "rig" in d:
            d = d["rig"]
        return cls.from_dict(d, source=str(path))


def default_rig(
    imus: int = 4, forward_camera: bool = False, config: HeadsetConfig | None = None
) -> Rig:
    """The prototype of paper 3.1: two 160 deg downward cameras ("left", "right"), optionally
    the 121 deg "forward" camera, and 4 IMUs (wrists, ankles) or 8 (plus upper arms, thighs)."""
    sites = {4: sk.IMU_SITES_4, 8: sk.IMU_SITES_8}.get(imus)
    if sites is None:
        raise InputError("rig", f"imus must be 4 or 8, got {imus!r}")
    return Rig(default_cameras(config, forward_camera), [default_imu_mount(s) for s in sites])


# -- what the cameras see of a standing body ------------------------------------------------
def canonical_standing_joints(
    bone_lengths: np.ndarray | None = None, arm_abduction_deg: float = 10.0
) -> np.ndarray:
    """Joints (17, 3) of ``skeleton.EXT_JOINTS`` of a neutral standing pose in the world:
    root at ``DEFAULT_ROOT_HEIGHT`` above the origin, facing +y, spine and head vertical,
    clavicles and pelvis horizontal, arms hanging, turned out from the body by
    ``arm_abduction_deg`` (so the hands clear the hips), legs vertical, feet forward."""
    lengths = sk.DEFAULT_BONE_LENGTHS if bone_lengths is None else np.asarray(bone_lengths, float)
    a = math.radians(arm_abduction_deg)
    down, up = -sk.UP, sk.UP
    dirs = {
        "spine": up, "head": up,
        "l_clavicle": -sk.RIGHT, "r_clavicle": sk.RIGHT,
        "l_pelvis": -sk.RIGHT, "r_pelvis": sk.RIGHT,
        "l_foot": sk.FORWARD, "r_foot": sk.FORWARD,
    }
    for side, sx in (("l", -1.0), ("r", 1.0)):
        arm = np.array([sx * math.sin(a), 0.0, -math.cos(a)])
        dirs |= {f"{side}_upper_arm": arm, f"{side}_forearm": arm,
                 f"{side}_thigh": down, f"{side}_lower_leg": down}
    d = np.stack([dirs[b] for b in sk.BONES])
    R = sk.frame_from_direction(d, sk.REST_TWIST_REF)
    return sk.forward_kinematics(np.array([0.0, 0.0, sk.DEFAULT_ROOT_HEIGHT]), R, lengths)


def canonical_T_world_head(
    joints_world: np.ndarray, forward_m: float = 0.10, below_top_m: float = 0.15
) -> np.ndarray:
    """Headset pose for a body facing +y: level, ``forward_m`` in front of and ``below_top_m``
    below the top of the head (the ``head`` joint)."""
    top = joints_world[sk.J["head"]]
    return make_T(np.eye(3), top + np.array([0.0, forward_m, -below_top_m]))


@dataclass
class ViewReport:
    """Where the 13 joints of a pose fall in each camera.

    Attributes:
        cameras: camera names, C of them.
        joints: the 13 joint names.
        angle_deg: (C, 13) angle of each joint from the optical axis, degrees.
        pixel: (C, 13, 2) projected pixel.
        distance_m: (C, 13) distance from the optical centre.
        in_fov: (C, 13) inside the field of view (angle and image).
    """

    cameras: tuple[str, ...]
    joints: tuple[str, ...]
    angle_deg: np.ndarray
    pixel: np.ndarray
    distance_m: np.ndarray
    in_fov: np.ndarray

    def markdown(self) -> str:
        """A table: one row per joint, per camera "in/out", angle and pixel."""
        cols = " | ".join(f"{c}: in FoV, angle, pixel (x, y)" for c in self.cameras)
        head = f"| joint | {cols} |"
        rows = [head, "|---" * (1 + len(self.cameras)) + "|"]
        for j, name in enumerate(self.joints):
            cells = []
            for c in range(len(self.cameras)):
                x, y = self.pixel[c, j]
                tag = "**in**" if self.in_fov[c, j] else "out"
                cells.append(f"{tag}, {self.angle_deg[c, j]:.0f} deg, ({x:.0f}, {y:.0f})")
            rows.append(f"| {name} | " + " | ".join(cells) + " |")
        return "\n".join(rows)


def expected_view_report(
    rig: Rig | None = None,
    bone_lengths: np.ndarray | None = None,
    arm_abduction_deg: float = 10.0,
    forward_m: float = 0.10,
    below_top_m: float = 0.15,
) -> ViewReport:
    """Project the canonical standing pose (:func:`canonical_standing_joints`, headset placed
    by :func:`canonical_T_world_head`) into every camera of ``rig`` (the default rig if None)
    and report which joints fall inside each field of view. Body occlusion is not modelled:
    that needs the body mesh (``egovip.sim``)."""
    rig = rig or default_rig()
    joints17_world = canonical_standing_joints(bone_lengths, arm_abduction_deg)
    T_world_head = canonical_T_world_head(joints17_world, forward_m, below_top_m)
    joints_world = joints17_world[: sk.K]
    angle, pixel, dist, inside = [], [], [], []
    for cam in rig.cameras:
        T_cam_world = np.linalg.inv(T_world_head @ cam.T_head_cam)
        p_cam = joints_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        angle.append(np.degrees(cam.angle_from_axis(p_cam)))
        pixel.append(cam.project(p_cam))
        dist.append(np.linalg.norm(p_cam, axis=-1))
        inside.append(cam.in_fov(p_cam))
    return ViewReport(rig.camera_names, sk.JOINTS, np.array(angle), np.array(pixel), np.array(dist),
                      np.array(inside))


def _array(source: str, key: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, f"{key} must be a numeric array of shape {shape}") from None
    if a.shape != shape:
        raise InputError(source, f"{key} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(source, f"{key} holds a non-finite value")
    a.flags.writeable = False
    return a

