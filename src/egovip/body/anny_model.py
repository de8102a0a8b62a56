"""egovip's skeleton on the anny parametric body (paper 4.1, eq. 1-3).

The paper drives SMPL; egovip drives anny (``anny.Anny(rig="cmu_mb")``: 13,718 vertices,
27,420 triangles, 31 bones of the CMU hierarchy, 6 phenotypes in [0, 1]). This module is the
adapter between the two worlds, and the only place where anny's frame appears:

* **Axes.** anny's native axes are x = subject's left, y = backward, z = up. egovip's are
  x = right, y = forward, z = up (docs/conventions.md). A point of anny's model frame maps to
  the world by ``T_world_anny = [R_EGO_ANNY | (0, 0, floor)]``: a half turn about z, then a
  lift that puts the lowest rest-pose vertex on the floor z = 0 (``floor`` depends on the
  shape; about 0.82 m for the default body). Nothing outside this module sees anny's axes.
* **Joints.** The 17 joints of ``skeleton.EXT_JOINTS`` are anny bone heads and tails
  (``JOINT_SOURCES``; the root is the mean of the hips). Bone lengths and the rest bone
  rotations ``R0`` (the bind pose ``T^S_0`` of eq. 3) follow from the rest joints with the
  skeleton's rest twist rule.
* **Pose.** egovip gives world bone rotations ``R_b`` (eq. 1). The mesh pose of eq. 3 is the
  world delta ``R_b R0_b^T``; each anny bone takes the delta of the egovip bone that drives it
  (``ANNY_BONE_DRIVERS``: the spine and neck chains interpolating). By default
  (``PoseConfig.fit_torso_chains``) the torso chains are then fitted so that every posed joint
  lands on egovip's forward kinematics (``BodyModel._fit_torso_chains``), and the 31 world
  bone poses go to anny's ``"world"`` parameterization; anny skins the mesh by linear blend
  skinning. Without the fit, the heads follow their parents (anny's ``"world-orient"`` rule).

numpy outside, torch (float64) inside; every public array is numpy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.geometry import (
    angle_between,
    invert_T,
    make_T,
    matrix_to_rotvec,
    relative_angle,
    rotation_between,
    rotvec_to_matrix,
)

if TYPE_CHECKING:
    import scipy.sparse
    import torch

    from egovip.motion.base import Motion

log = logging.getLogger(__name__)

#: The anny rig egovip uses.
ANNY_RIG = "cmu_mb"
#: anny axes -> egovip axes: a half turn about z (anny x = subject's left, y = backward).
R_EGO_ANNY = np.diag([-1.0, -1.0, 1.0])

#: Where each joint of ``skeleton.EXT_JOINTS`` sits on anny's skeleton: (bone, "head"|"tail").
#: ``root`` is not listed: it is the mean of the two hips.
JOINT_SOURCES: dict[str, tuple[str, str]] = {
    "neck": ("Neck", "head"),
    "l_shoulder": ("LeftArm", "head"),
    "r_shoulder": ("RightArm", "head"),
    "l_elbow": ("LeftForeArm", "head"),
    "r_elbow": ("RightForeArm", "head"),
    "l_wrist": ("LeftHand", "head"),
    "r_wrist": ("RightHand", "head"),
    "l_hip": ("LeftUpLeg", "head"),
    "r_hip": ("RightUpLeg", "head"),
    "l_knee": ("LeftLeg", "head"),
    "r_knee": ("RightLeg", "head"),
    "l_ankle": ("LeftFoot", "head"),
    "r_ankle": ("RightFoot", "head"),
    "head": ("Head", "tail"),
    "l_toe": ("LeftToeBase", "head"),
    "r_toe": ("RightToeBase", "head"),
}


def _right(name: str) -> str:
    """The right-side twin of a left-side anny bone or egovip name."""
    for a, b in (("Left", "Right"), ("LHip", "RHip"), ("LThumb", "RThumb"), ("l_", "r_")):
        if name.startswith(a):
            return b + name[len(a) :]
    return name


def _with_right(left: dict[str, tuple]) -> dict[str, tuple]:
    out = dict(left)
    for k, v in left.items():
        out[_right(k)] = tuple(_right(x) if isinstance(x, str) else x for x in v)
    return out


#: Each anny bone's world delta rotation: ``slerp(delta[a], delta[b], t)``, where ``"root"``
#: is the delta of ``R_world_root`` and other names are egovip bones. The lumbar/thoracic
#: chain turns from the pelvis to the spine bone (1/3, 2/3, 1), the neck from the spine to
#: the head bone (1/3, 2/3), the hands and fingers with the forearm, the toes with the foot.
#: With ``PoseConfig.fit_torso_chains`` the chains' ends, the clavicles and the hip joints
#: are refitted (the fractions are kept).
ANNY_BONE_DRIVERS: dict[str, tuple[str, str, float]] = _with_right(
    {
        "Hips": ("root", "root", 1.0),
        "LowerBack": ("root", "spine", 1.0 / 3.0),
        "Spine": ("root", "spine", 2.0 / 3.0),
        "Spine1": ("spine", "spine", 1.0),
        "Neck": ("spine", "head", 1.0 / 3.0),
        "Neck1": ("spine", "head", 2.0 / 3.0),
        "Head": ("head", "head", 1.0),
        "LHipJoint": ("root", "root", 1.0),
        "LeftUpLeg": ("l_thigh", "l_thigh", 1.0),
        "LeftLeg": ("l_lower_leg", "l_lower_leg", 1.0),
        "LeftFoot": ("l_foot", "l_foot", 1.0),
        "LeftToeBase": ("l_foot", "l_foot", 1.0),
        "LeftShoulder": ("l_clavicle", "l_clavicle", 1.0),
        "LeftArm": ("l_upper_arm", "l_upper_arm", 1.0),
        "LeftForeArm": ("l_forearm", "l_forearm", 1.0),
        "LeftHand": ("l_forearm", "l_forearm", 1.0),
        "LThumb": ("l_forearm", "l_forearm", 1.0),
        "LeftFingerBase": ("l_forearm", "l_forearm", 1.0),
        "LeftHandFinger1": ("l_forearm", "l_forearm", 1.0),
    }
)

#: The anny bone whose rotation carries each egovip bone (its twist in the realised pose).
BONE_CARRIER: dict[str, str] = {
    k: v[0]
    for k, v in _with_right(
        {
            "spine": ("Spine1",),
            "head": ("Head",),
            "l_clavicle": ("LeftShoulder",),
            "l_pelvis": ("LHipJoint",),
            "l_upper_arm": ("LeftArm",),
            "l_forearm": ("LeftForeArm",),
            "l_thigh": ("LeftUpLeg",),
            "l_lower_leg": ("LeftLeg",),
            "l_foot": ("LeftFoot",),
        }
    ).items()
}

#: Body part (``skeleton.BODY_PARTS``) of the vertices each anny bone dominates.
ANNY_BONE_PART: dict[str, str] = {
    k: v[0]
    for k, v in _with_right(
        {
            "Hips": ("torso",),
            "LowerBack": ("torso",),
            "Spine": ("torso",),
            "Spine1": ("torso",),
            "LHipJoint": ("torso",),
            "LeftShoulder": ("torso",),
            "Neck": ("head",),
            "Neck1": ("head",),
            "Head": ("head",),
            "LeftArm": ("l_upper_arm",),
            "LeftForeArm": ("l_forearm",),
            "LeftHand": ("l_hand",),
            "LThumb": ("l_hand",),
            "LeftFingerBase": ("l_hand",),
            "LeftHandFinger1": ("l_hand",),
            "LeftUpLeg": ("l_thigh",),
            "LeftLeg": ("l_lower_leg",),
            "LeftFoot": ("l_foot",),
            "LeftToeBase": ("l_foot",),
        }
    ).items()
}

#: anny's decimated no-toes topology used for ``lod="low"`` (a file shipped with anny).
LOW_LOD_FILE = "data/topology/notoes_collapse10pc.obj"


# ----------------------------------------------------------------------------- shape
@dataclass(frozen=True)
class Shape:
    """anny's six phenotypes, each in [0, 1] (anny's defaults are all 0.5).

    Attributes:
        gender: 0 male, 1 female.
        age: anny's age axis. Its blendshape anchors are baby (0), child (1/3), young (2/3)
            and old (1); anny's WHO-calibrated mapping (``anny/data/shape_calibration``) puts
            16 years at 0.67, 18 at 0.77, 64 at 0.83 and 110 at 1.0. The default 0.5 is an
            adolescent-proportioned body (about 13 years on that mapping).
        muscle: muscle tone, 0 minimum, 1 maximum.
        weight: 0 minimum, 1 maximum (does not change the stature).
        height: stature; for an adult it is close to affine, about 1.35 m (male) /
            1.22 m (female) at 0 and 2.44 m / 2.31 m at 1.
        proportions: 0 ideal, 1 uncommon proportions.
    """

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5

    LABELS: ClassVar[tuple[str, ...]] = (
        "gender",
        "age",
        "muscle",
        "weight",
        "height",
        "proportions",
    )
    #: Adult ranges of :meth:`random` (age 0.75-0.89 is about 17-80 years; the height
    #: ranges give statures of about 1.50-1.95 m, the wider end for males).
    RANDOM_RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "gender": (0.0, 1.0),
        "age": (0.75, 0.89),
        "muscle": (0.1, 0.9),
        "weight": (0.1, 0.9),
        "proportions": (0.25, 0.75),
    }
    RANDOM_HEIGHT_MALE: ClassVar[tuple[float, float]] = (0.15, 0.55)
    RANDOM_HEIGHT_FEMALE: ClassVar[tuple[float, float]] = (0.25, 0.62)

    def __post_init__(self) -> None:
        for name in self.LABELS:
            v = getattr(self, name)
            if not (
                isinstance(v, int | float | np.floating) and np.isfinite(v) and 0.0 <= v <= 1.0
            ):
                raise InputError("shape", f"phenotype {name!r} = {v!r} must be a number in [0, 1]")

    def as_array(self) -> np.ndarray:
        """The phenotypes as a (6,) float array in ``LABELS`` order (anny's order)."""
        return np.array([getattr(self, n) for n in self.LABELS], dtype=float)

    @classmethod
    def from_array(cls, values, source: str = "shape") -> Shape:
        a = np.asarray(values, dtype=float).reshape(-1)
        if a.shape != (len(cls.LABELS),):
            raise InputError(
                source, f"expected {len(cls.LABELS)} phenotypes {cls.LABELS}, got {a.shape[0]}"
            )
        try:
            return cls(**{n: float(v) for n, v in zip(cls.LABELS, a)})
        except InputError as e:
            raise InputError(source, e.problem) from None

    def to_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in self.LABELS}

    @classmethod
    def random(cls, rng: np.random.Generator, ranges: Mapping[str, Sequence[float]] | None = None
               ) -> Shape:
        """An adult over a wide range of stature, weight, gender and age (``RANDOM_RANGES``).

        ``ranges`` narrows (or moves) phenotypes to ``{name: (lo, hi)}``, e.g. ``{"weight":
        (0.75, 0.9)}`` for heavy bodies (``check_shape_ranges``). A ``height`` range replaces
        the gender-dependent one. The random draws are the same in number and order with or
        without ``ranges``, so a phenotype left out is the one the same seed gives without."""
        ranges = check_shape_ranges(ranges)
        v = {}
        for n, (lo, hi) in cls.RANDOM_RANGES.items():
            lo, hi = ranges.get(n, (lo, hi))
            v[n] = float(rng.uniform(lo, hi))
        g = v["gender"]
        lo = (1 - g) * cls.RANDOM_HEIGHT_MALE[0] + g * cls.RANDOM_HEIGHT_FEMALE[0]
        hi = (1 - g) * cls.RANDOM_HEIGHT_MALE[1] + g * cls.RANDOM_HEIGHT_FEMALE[1]
        lo, hi = ranges.get("height", (lo, hi))
        v["height"] = float(rng.uniform(lo, hi))
        return cls(**v)


def check_shape_ranges(ranges: Mapping[str, Sequence[float]] | None,
                       source: str = "shape ranges") -> dict[str, tuple[float, float]]:
    """``{phenotype: (lo, hi)}`` checked: known names (``Shape.LABELS``), 0 <= lo <= hi <= 1.
    None gives ``{}``. Lists (from JSON) become tuples."""
    out: dict[str, tuple[float, float]] = {}
    for name, r in (ranges or {}).items():
        if name not in Shape.LABELS:
            raise InputError(source, f"unknown phenotype {name!r}; choose from "
                             f"{', '.join(Shape.LABELS)}")
        try:
            lo, hi = (float(x) for x in r)
        except (TypeError, ValueError):
            raise InputError(source, f"{name}: expected two numbers (lo, hi), got {r!r}") from None
        if not (0.0 <= lo <= hi <= 1.0):
            raise InputError(source, f"{name}: need 0 <= lo <= hi <= 1, got {lo:g}:{hi:g}")
        out[name] = (lo, hi)
    return out


def parse_shape_ranges(items: Sequence[str] | None, source: str = "--shape-range"
                       ) -> dict[str, tuple[float, float]]:
    """``["weight=0.75:0.9", "muscle=0.1:0.4"]`` (the CLI's form) -> checked ranges."""
    out: dict[str, tuple[float, float]] = {}
    for item in items or ():
        name, eq, rest = str(item).partition("=")
        lo, colon, hi = rest.partition(":")
        if not eq or not colon:
            raise InputError(source, f"{item!r}: expected NAME=LO:HI, e.g. weight=0.75:0.9")
        if name.strip() in out:
            raise InputError(source, f"{name.strip()} is given twice")
        try:
            out[name.strip()] = (float(lo), float(hi))
        except ValueError:
            raise InputError(source, f"{item!r}: LO and HI must be numbers") from None
    return check_shape_ranges(out, source)


def age_in_years(age: float) -> float:
    """anny's morphological age in years for an ``age`` phenotype, by anny's own calibration
    (piecewise linear between its anchors, ``anny/data/shape_calibration/boys.pth``)."""
    import torch
    from anny.paths import get_anny_root_dir

    d = torch.load(
        get_anny_root_dir() / "data" / "shape_calibration" / "boys.pth",
        weights_only=True,
        map_location="cpu",
    )["morphological_age_mapping"]
    return float(
        np.interp(age, d["anny_age_anchors"].numpy(), d["morphological_age_anchors"].numpy())
    )


# ----------------------------------------------------------------------------- results
@dataclass
class RestBody:
    """A shaped body in its rest pose (anny's A-pose, facing +y, feet on the floor).

    World arrays are in egovip axes; ``anny_*`` arrays are in anny's model frame
    (``p_world = T_world_anny @ p_anny``).

    Attributes:
        shape: the phenotypes.
        vertices: (V, 3) rest vertices in the world.
        joints: (17, 3) rest joints of ``skeleton.EXT_JOINTS``.
        bone_lengths: (16,) lengths of ``skeleton.BONES``.
        bone_rot: (16, 3, 3) rest bone rotations ``R0`` (skeleton frames, rest twist rule).
        root_pos: (3,) rest hip centre.
        root_rot: (3, 3) rest ``R_world_root`` (``skeleton.root_rotation`` of the rest joints).
        T_world_anny: (4, 4) anny's model frame in the world (half turn about z, floor lift).
        anny_rest_bone_poses: (31, 4, 4) anny's rest bone poses (its frame).
        anny_rest_bone_heads, anny_rest_bone_tails: (31, 3) in anny's frame.
        anny_rest_vertices: (V, 3) in anny's frame.
        T_headbone_head: (4, 4) the headset frame in anny's ``Head`` bone frame (fixed per shape).
        T_world_head: (4, 4) the headset pose at rest (axes = world axes).
        eye_centres: (2, 3) centres of the left and right eyeballs in the world.
        stature: height of the highest rest vertex over the floor, m.
    """

    shape: Shape
    vertices: np.ndarray
    joints: np.ndarray
    bone_lengths: np.ndarray
    bone_rot: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray
    T_world_anny: np.ndarray
    anny_rest_bone_poses: np.ndarray
    anny_rest_bone_heads: np.ndarray
    anny_rest_bone_tails: np.ndarray
    anny_rest_vertices: np.ndarray
    T_headbone_head: np.ndarray
    T_world_head: np.ndarray
    eye_centres: np.ndarray
    stature: float


@dataclass
class PosedBody:
    """A posed body. :meth:`BodyModel.pose` gives one frame; :meth:`BodyModel.pose_batch`
    gives the same fields with a leading frame axis T.

    Attributes:
        vertices: (V, 3) posed vertices in the world (None when not asked for).
        joints: (17, 3) posed joints of ``skeleton.EXT_JOINTS`` (from anny's posed bones).
        root_pos: (3,) the posed hip centre, the mean of the hips (the input ``root_pos``
            unless the two pelvis bones are asymmetric).
        root_rot: (3, 3) ``R_world_root`` as given (the pelvis turns with it exactly).
        bone_rot: (16, 3, 3) bone rotations as realised by the mesh: the direction from the
            posed joints, the twist from the bone's anny carrier (``BONE_CARRIER``). The limb,
            foot and head bones equal the input; with the chain fit the spine, clavicles and
            pelvis bones keep their direction and differ by a twist of a few degrees (without
            it, the spine and head directions lag too).
        bone_rot_error: (16,) angle between the input and the realised bone rotations, rad.
        T_world_head: (4, 4) the headset pose (``T_world_bone[Head] @ T_headbone_head``).
        T_world_annybone: (31, 4, 4) anny's posed bone poses in the world.
        anny_pose: (31, 4, 4) anny's pose parameters, ``"local-bone"`` parameterization in
            anny's model frame: ``anny(anny_pose, phenotypes, pose_parameterization=
            "local-bone")`` gives vertices ``v_anny`` with ``v_world = T_world_anny v_anny``.
    """

    vertices: np.ndarray | None
    joints: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray
    bone_rot: np.ndarray
    bone_rot_error: np.ndarray
    T_world_head: np.ndarray
    T_world_annybone: np.ndarray
    anny_pose: np.ndarray


@dataclass
class MeshTopology:
    """Faces and body-part labels of one level of detail.

    Attributes:
        lod: ``"full"`` or ``"low"``.
        faces: (F, 3) int32 triangle vertex indices.
        vertex_part: (V,) int index into ``skeleton.BODY_PARTS``.
        face_part: (F,) int index into ``skeleton.BODY_PARTS``.
    """

    lod: str
    faces: np.ndarray
    vertex_part: np.ndarray
    face_part: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.vertex_part)


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class PoseConfig:
    """How egovip's 16 bone rotations become anny's 31 bone orientations."""

    fit_torso_chains: bool = True
    """Fit anny's torso chains to egovip's joints (``BodyModel._fit_torso_chains``): every
    posed joint then equals egovip's forward kinematics. Without it, the plain interpolation
    of ``ANNY_BONE_DRIVERS`` with anny's "world-orient" rule is used, whose chains lag: the
    neck misses by 12 cm (the spine direction by 12 degrees) in a 29-degree backward bend."""
    spine_fractions: tuple[float, float, float, float] = (0.25, 0.5, 0.75, 1.0)
    """With the fit: how far anny's Hips, LowerBack, Spine and Spine1 turn from the pelvis
    (``root_rot``) toward the fitted chest. anny's trunk bends about points 8-18 cm above and
    3 cm behind the hip centre, egovip's spine bone about the hip centre, so bending the
    spine relative to the pelvis shortens anny's chord; giving the Hips bone (the lowest 10
    cm of the trunk) a quarter halves that (a 46-degree forward bend: 10 % instead of 20 %
    with (0, 1/3, 2/3, 1)). The shortfall is stretched out (see ``_fit_torso_chains``)."""
    chain_iterations: int = 30
    """Most swing corrections per chain."""
    chain_tolerance: float = 1e-6
    """Stop when every chord is within this angle of its target, rad."""
    torch_threads: int | None = 1
    """torch threads inside the adapter (restored after each call); its tensors are small,
    and one thread is 5-9 times faster than two on a busy 2-core machine. None: torch's."""


# ----------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    from egovip import paths

    return paths.cache_dir() / "anny"


def _compact_files(cache_dir: Path) -> list[Path]:
    return sorted(cache_dir.glob("v*/build_compact_model_data_*.safetensors"))


def remove_intermediate_files(cache_dir: Path) -> int:
    """Delete anny's big intermediate cache files (everything but the compact model data
    ``build_compact_model_data_*.safetensors``, which is all egovip loads). Returns the bytes
    freed. Only anny's own ``v*/<builder>_<hash>.safetensors`` files are touched."""
    freed = 0
    for p in sorted(cache_dir.glob("v*/*.safetensors")):
        if p.name.startswith("build_compact_model_data_"):
            continue
        size = p.stat().st_size
        log.info("removing anny intermediate %s (%.0f MB)", p, size / 1e6)
        p.unlink()
        freed += size
    return freed


def _construct_anny(cache_dir: Path):
    import anny

    anny.paths.set_anny_cache_path(cache_dir)
    return anny.Anny(rig=ANNY_RIG, skinning_method="lbs")


def prepare_cache(cache_dir: str | Path | None = None) -> Path:
    """Build anny's model cache (about a minute and 830 MB of intermediates on a fresh
    machine), then delete the intermediates, keeping the ~49 MB compact model data. Returns
    the cache folder. Cheap when the cache is already there."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    cache_dir.mkdir(parents=True, exist_ok=True)
    if not _compact_files(cache_dir):
        log.info("building anny's model cache in %s (about a minute, once)", cache_dir)
    _construct_anny(cache_dir)
    freed = remove_intermediate_files(cache_dir)
    kept = sum(p.stat().st_size for p in _compact_files(cache_dir))
    log.info("anny cache %s: kept %.0f MB, freed %.0f MB", cache_dir, kept / 1e6, freed / 1e6)
    return cache_dir


# ----------------------------------------------------------------------------- helpers
def _slerp_deltas(Ra: np.ndarray, Rb: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``Ra (Ra^T Rb)^t``: slerp from rotations Ra to Rb (..., 3, 3) by fractions ``t``
    broadcast against the leading dimensions."""
    rel = np.swapaxes(Ra, -1, -2) @ Rb
    return Ra @ rotvec_to_matrix(matrix_to_rotvec(rel) * np.asarray(t, dtype=float)[..., None])


def _fit_chain_end(
    base: np.ndarray,
    end0: np.ndarray,
    segments: np.ndarray,
    fractions: np.ndarray,
    target: np.ndarray,
    config: PoseConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The rotations (n, K, 3, 3) of a chain whose bones turn by ``slerp(base, E, f_k)``,
    with the end rotation E such that the chord ``sum_k R_k segments_k`` points along
    ``target``.

    base, end0: (n, 3, 3) world deltas of the chain's start and of its driving bone (the
    first guess of E); segments: (K, 3) rest vectors of the bones; fractions: (K,); target:
    (n, 3). E is found by swing corrections (no twist about the chord), each over-relaxed by
    the chain's gain (how far the chord turns per turn of its end); 4 to 6 corrections reach
    1e-6 rad. Returns the rotations and the remaining angle (n,) of the chord, rad.
    """
    chord0 = segments.sum(axis=0)
    gain = float(np.clip(fractions @ (segments @ chord0) / (chord0 @ chord0), 0.2, 1.0))
    E = end0
    for _ in range(config.chain_iterations + 1):
        R = _slerp_deltas(base[:, None], E[:, None], fractions)
        chord = np.einsum("nkij,kj->ni", R, segments)
        err = angle_between(chord, target)
        if err.max() < config.chain_tolerance:
            break
        swing = matrix_to_rotvec(rotation_between(chord, target)) / gain
        E = rotvec_to_matrix(swing) @ E
    return R, err


def _stretched_chain(
    start: np.ndarray, R: np.ndarray, segments: np.ndarray, end: np.ndarray
) -> np.ndarray:
    """The points (n, K, 3) after each segment of a chain from ``start`` (n, 3) along the
    turned segments ``R_k segments_k`` (R (n, K, 3, 3), segments (K, 3)), with the gap to
    ``end`` (n, 3) spread over them in proportion to rest arc length, so the last point is
    ``end``."""
    steps = np.einsum("nkij,kj->nki", R, segments)
    pts = start[:, None] + np.cumsum(steps, axis=1)
    L = np.linalg.norm(segments, axis=-1)
    w = np.cumsum(L) / L.sum()
    return pts + w[None, :, None] * (end - pts[:, -1])[:, None]


def _right_if(side: str, name: str) -> str:
    return _right(name) if side == "r" else name


def _check_array(a, shape: tuple, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        raise InputError(name, f"expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(name, "holds NaN or infinity")
    return a


def _eye_vertex_sets(faces: np.ndarray, vertices_anny: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertex indices of the left and right eyeballs: the two small closed components of
    the mesh off the sagittal plane (the third small one, on the plane, is the teeth)."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    V = len(vertices_anny)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    n, label = connected_components(adj, directed=False)
    sizes = np.bincount(label, minlength=n)
    main = np.argmax(sizes)
    left, right = None, None
    for c in range(n):
        if c == main or sizes[c] > 500:
            continue
        idx = np.flatnonzero(label == c)
        x = vertices_anny[idx, 0].mean()  # anny x = subject's left
        if x > 0.01:
            left = idx
        elif x < -0.01:
            right = idx
    if left is None or right is None:
        raise RuntimeError("anny mesh: could not find the two eyeball components")
    return left, right


def _low_lod(template_anny: np.ndarray, faces: np.ndarray, vertex_part: np.ndarray):
    """The decimated topology mapped onto the full mesh: each low vertex is the closest point
    of the full template surface, kept as barycentric weights of that triangle's vertices."""
    import anny
    import scipy.sparse
    import trimesh
    from scipy.spatial import cKDTree

    path = anny.paths.get_anny_root_dir() / LOW_LOD_FILE
    low = trimesh.load(path, process=False, force="mesh")
    # The file is y-up (Blender export): anny = (x, -z, y).
    p = np.stack([low.vertices[:, 0], -low.vertices[:, 2], low.vertices[:, 1]], axis=-1)
    full = trimesh.Trimesh(template_anny, faces, process=False)
    vf = full.vertex_faces  # (V, max_degree), -1 padded
    _, near = cKDTree(template_anny).query(p, k=6)
    cand = vf[near].reshape(len(p), -1)  # (N, 6 * max_degree)
    valid = cand >= 0
    cand_safe = np.where(valid, cand, 0)
    tri = full.triangles[cand_safe]  # (N, M, 3, 3)
    N, M = cand.shape
    pts = np.repeat(p, M, axis=0)
    cp = trimesh.triangles.closest_point(tri.reshape(-1, 3, 3), pts).reshape(N, M, 3)
    d = np.linalg.norm(cp - p[:, None], axis=-1)
    d[~valid] = np.inf
    best = np.argmin(d, axis=1)
    rows = np.arange(N)
    face_id = cand_safe[rows, best]
    bary = trimesh.triangles.points_to_barycentric(full.triangles[face_id], cp[rows, best])
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    cols = faces[face_id]  # (N, 3)
    W = scipy.sparse.csr_matrix(
        (bary.reshape(-1), (np.repeat(rows, 3), cols.reshape(-1))), shape=(N, len(template_anny))
    )
    v_part = vertex_part[cols[rows, np.argmax(bary, axis=1)]]
    low_faces = np.asarray(low.faces, dtype=np.int32)
    return low_faces, W, v_part, float(d[rows, best].max())


def _face_part(faces: np.ndarray, vertex_part: np.ndarray) -> np.ndarray:
    """Majority part of each face's three vertices (ties: the first vertex's part)."""
    fp = vertex_part[faces]
    out = fp[:, 0].copy()
    two = (fp[:, 1] == fp[:, 2]) & (fp[:, 1] != fp[:, 0])
    out[two] = fp[two, 1]
    return out


# ----------------------------------------------------------------------------- the model
class BodyModel:
    """anny with egovip's skeleton. Load once with :meth:`load`, then ``rest(shape)`` and
    ``pose(rest, ...)``; the model holds no per-body state."""

    def __init__(self, anny_model, cache_dir: Path, config: PoseConfig | None = None):
        import anny.skinning.skinning as skinning
        import torch

        self._anny = anny_model
        self.cache_dir = cache_dir
        self.config = PoseConfig() if config is None else config
        labels = list(anny_model.phenotype_labels)
        if labels != list(Shape.LABELS):
            raise RuntimeError(f"anny phenotypes {labels} differ from egovip's {Shape.LABELS}")
        self.bone_labels: list[str] = list(anny_model.bone_labels)
        self.bone_parents: list[int] = [int(p) for p in anny_model.bone_parents]
        bl = {n: i for i, n in enumerate(self.bone_labels)}
        self._bone_index = bl
        # Joint extraction: index into concat(heads, tails) per joint (root handled apart).
        nb = len(self.bone_labels)
        src = []
        for name in sk.EXT_JOINTS:
            if name == "root":
                src.append(-1)
                continue
            bone, end = JOINT_SOURCES[name]
            src.append(bl[bone] + (nb if end == "tail" else 0))
        self._joint_src = np.array(src)
        # Drivers: index into [root delta, 16 bone deltas].
        sources = {"root": 0, **{b: 1 + i for i, b in enumerate(sk.BONES)}}
        drv = [ANNY_BONE_DRIVERS[n] for n in self.bone_labels]
        self._drv_a = np.array([sources[a] for a, _, _ in drv])
        self._drv_b = np.array([sources[b] for _, b, _ in drv])
        self._drv_t = np.array([t for _, _, t in drv], dtype=float)
        self._carrier = np.array([bl[BONE_CARRIER[b]] for b in sk.BONES])
        self._head_bone = bl["Head"]
        if any(p >= c for c, p in enumerate(self.bone_parents) if c > 0):
            raise RuntimeError("anny bones are not ordered parents first")
        # Topology and parts.
        self.faces = anny_model.get_triangular_faces().cpu().numpy().astype(np.int32)
        w = (
            skinning.dense_bone_weights(
                anny_model.vertex_bone_weights, anny_model.vertex_bone_indices, nb
            )
            .cpu()
            .numpy()
        )
        bone_part = np.array([sk.P[ANNY_BONE_PART[n]] for n in self.bone_labels])
        self.vertex_part = bone_part[np.argmax(w, axis=1)]
        self.face_part = _face_part(self.faces, self.vertex_part)
        template = anny_model.template_vertices.cpu().numpy()
        self._eyes = _eye_vertex_sets(self.faces, template)
        self._low: tuple | None = None
        self._torch_dtype = torch.float64

    # -- construction ----------------------------------------------------------------
    @classmethod
    def load(
        cls, cache_dir: str | Path | None = None, config: PoseConfig | None = None
    ) -> BodyModel:
        """Load anny (``rig="cmu_mb"``, LBS, float64) from egovip's cache folder, building
        the cache first if it is missing (:func:`prepare_cache`)."""
        cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        if not _compact_files(cache_dir):
            prepare_cache(cache_dir)
        model = _construct_anny(cache_dir)
        model.requires_grad_(False)
        return cls(model, cache_dir, config)

    @property
    def n_vertices(self) -> int:
        return len(self.vertex_part)

    @contextlib.contextmanager
    def torch_threads(self):
        """Run torch with ``PoseConfig.torch_threads`` threads inside the block."""
        import torch

        n, before = self.config.torch_threads, torch.get_num_threads()
        if n is None or n == before:
            yield
            return
        torch.set_num_threads(n)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    @property
    def anny(self):
        """The wrapped ``anny.Anny`` module (its native frame, see the module docstring)."""
        return self._anny

    # -- topology ----------------------------------------------------------------------
    def mesh(self, lod: str = "full") -> MeshTopology:
        """Faces and part labels for ``lod="full"`` (13,718 vertices, 27,420 triangles) or
        ``lod="low"`` (anny's decimated topology, 1,229 vertices, 2,454 triangles, no toes)."""
        if lod == "full":
            return MeshTopology("full", self.faces, self.vertex_part, self.face_part)
        if lod == "low":
            faces, _, v_part = self._low_data()
            return MeshTopology("low", faces, v_part, _face_part(faces, v_part))
        raise InputError("lod", f"unknown level of detail {lod!r}; expected 'full' or 'low'")

    def lod_vertices(self, vertices: np.ndarray, lod: str = "full") -> np.ndarray:
        """Full-mesh vertices (..., V, 3) at a level of detail (..., V_lod, 3)."""
        if lod == "full":
            return vertices
        if lod != "low":
            raise InputError("lod", f"unknown level of detail {lod!r}; expected 'full' or 'low'")
        _, W, _ = self._low_data()
        v = np.asarray(vertices)
        lead = v.shape[:-2]
        flat = np.moveaxis(v.reshape(-1, v.shape[-2], 3), 1, 0).reshape(v.shape[-2], -1)
        out = W @ flat
        return np.moveaxis(out.reshape(W.shape[0], -1, 3), 0, 1).reshape((*lead, W.shape[0], 3))

    def _low_data(self) -> tuple[np.ndarray, scipy.sparse.csr_matrix, np.ndarray]:
        if self._low is None:
            template = self._anny.template_vertices.cpu().numpy()
            faces, W, v_part, dmax = _low_lod(template, self.faces, self.vertex_part)
            log.info(
                "low LOD: %d vertices, %d faces, max distance to the full surface %.1f mm",
                W.shape[0],
                len(faces),
                dmax * 1e3,
            )
            self._low = (faces, W, v_part)
        return self._low

    # -- rest ----------------------------------------------------------------------------
    def _phenotypes(self, shape: Shape):
        import torch

        if not isinstance(shape, Shape):
            raise InputError("shape", f"expected a Shape, got {type(shape).__name__}")
        return torch.as_tensor(shape.as_array()[None], dtype=self._torch_dtype)

    def _joints_from_bone_ends(self, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
        """(..., 31, 3) heads and tails (any frame) -> (..., 17, 3) joints in that frame."""
        ends = np.concatenate([heads, tails], axis=-2)
        src = np.where(self._joint_src < 0, 0, self._joint_src)
        joints = ends[..., src, :]
        joints[..., sk.ROOT, :] = 0.5 * (
            joints[..., sk.J["l_hip"], :] + joints[..., sk.J["r_hip"], :]
        )
        return joints

    def rest(self, shape: Shape | None = None) -> RestBody:
        """The shaped body in its rest pose, in the world (feet on the floor, facing +y)."""
        import torch

        shape = Shape() if shape is None else shape
        with torch.no_grad(), self.torch_threads():
            out = self._anny(None, phenotype_kwargs=self._phenotypes(shape), return_bone_ends=True)
        v_anny = out["rest_vertices"][0].cpu().numpy()
        heads = out["rest_bone_heads"][0].cpu().numpy()
        tails = out["rest_bone_tails"][0].cpu().numpy()
        poses = out["rest_bone_poses"][0].cpu().numpy()
        floor = -float(v_anny[:, 2].min())
        T_world_anny = make_T(R_EGO_ANNY, np.array([0.0, 0.0, floor]))
        to_world = lambda p: p @ R_EGO_ANNY.T + T_world_anny[:3, 3]  # noqa: E731
        vertices = to_world(v_anny)
        joints = self._joints_from_bone_ends(to_world(heads), to_world(tails))
        bone_rot, lengths = sk.inverse_kinematics(joints)
        root_rot = sk.root_rotation(joints)
        # Headset: origin on the nose bridge between the eyes, axes = world axes at rest.
        eyes = np.stack([vertices[self._eyes[0]].mean(0), vertices[self._eyes[1]].mean(0)])
        p_head = self._nose_bridge(vertices, eyes)
        T_world_head = make_T(np.eye(3), p_head)
        T_world_headbone = T_world_anny @ poses[self._head_bone]
        T_headbone_head = invert_T(T_world_headbone) @ T_world_head
        return RestBody(
            shape=shape,
            vertices=vertices,
            joints=joints,
            bone_lengths=lengths,
            bone_rot=bone_rot,
            root_pos=joints[sk.ROOT].copy(),
            root_rot=root_rot,
            T_world_anny=T_world_anny,
            anny_rest_bone_poses=poses,
            anny_rest_bone_heads=heads,
            anny_rest_bone_tails=tails,
            anny_rest_vertices=v_anny,
            T_headbone_head=T_headbone_head,
            T_world_head=T_world_head,
            eye_centres=eyes,
            stature=float(vertices[:, 2].max()),
        )

    def _nose_bridge(self, vertices: np.ndarray, eyes: np.ndarray) -> np.ndarray:
        """The skin point between the eyes: at the eyes' height, on the sagittal plane
        through their midpoint, the most forward vertex of the face (the eyeballs excluded)."""
        mid = eyes.mean(axis=0)
        not_eye = np.ones(len(vertices), dtype=bool)
        not_eye[np.concatenate(self._eyes)] = False
        half_gap = 0.25 * abs(eyes[0, 0] - eyes[1, 0])
        for tol in (0.004, 0.008, 0.016):
            sel = (
                not_eye
                & (np.abs(vertices[:, 0] - mid[0]) < half_gap)
                & (np.abs(vertices[:, 2] - mid[2]) < tol)
                & (vertices[:, 1] > mid[1])
            )
            if sel.any():
                return np.array([mid[0], vertices[sel, 1].max(), mid[2]])
        raise RuntimeError("anny mesh: no skin vertex between the eyes")

    def rest_joints_torch(self, phenotypes: torch.Tensor) -> torch.Tensor:
        """Rest joints (B, 17, 3) relative to the root (hip centre), in egovip axes, from
        phenotypes (B, 6): differentiable, without the mesh (for shape fitting, eq. 4).

        Uses anny's blendshape coefficients (``_get_phenotype_blendshape_coefficients``, the
        step of ``Anny.forward`` before the rest model) and its bone head/tail blendshapes."""
        import anny.skinning.skinning as skinning
        import torch

        m = self._anny
        empty = phenotypes.new_zeros((phenotypes.shape[0], 0))
        coeffs = m._get_phenotype_blendshape_coefficients(phenotypes, empty, empty)
        heads = skinning.apply_linear_blendshape(
            m.template_bone_heads, m.bone_heads_blendshapes, coeffs
        )
        tails = skinning.apply_linear_blendshape(
            m.template_bone_tails, m.bone_tails_blendshapes, coeffs
        )
        ends = torch.cat([heads, tails], dim=1)
        src = torch.as_tensor(np.where(self._joint_src < 0, 0, self._joint_src))
        joints = ends[:, src]
        root = 0.5 * (joints[:, sk.J["l_hip"]] + joints[:, sk.J["r_hip"]])
        joints = torch.cat([joints[:, : sk.ROOT], root[:, None], joints[:, sk.ROOT + 1 :]], dim=1)
        R = torch.as_tensor(R_EGO_ANNY, dtype=joints.dtype)
        return (joints - root[:, None]) @ R.T

    # -- pose ------------------------------------------------------------------------------
    def pose(
        self, rest: RestBody, root_pos, root_rot, bone_rot, with_vertices: bool = True
    ) -> PosedBody:
        """Pose the body: root (hip centre) position (3,), ``R_world_root`` (3, 3) and world
        bone rotations (16, 3, 3) of ``skeleton.BONES`` (paper eq. 1; the mesh pose is eq. 3)."""
        root_pos = _check_array(root_pos, (3,), "pose root_pos")
        root_rot = _check_array(root_rot, (3, 3), "pose root_rot")
        bone_rot = _check_array(bone_rot, (len(sk.BONES), 3, 3), "pose bone_rot")
        out = self._pose_chunk(rest, root_pos[None], root_rot[None], bone_rot[None], with_vertices)
        return PosedBody(
            **{
                f.name: (None if getattr(out, f.name) is None else getattr(out, f.name)[0])
                for f in dataclasses.fields(PosedBody)
            }
        )

    def pose_batch(
        self,
        rest: RestBody,
        root_pos,
        root_rot,
        bone_rot,
        chunk: int = 8,
        with_vertices: bool = True,
    ) -> PosedBody:
        """:meth:`pose` for T frames: (T, 3), (T, 3, 3), (T, 16, 3, 3) -> fields with a
        leading T, computed ``chunk`` frames at a time (posed vertices take 330 kB a frame;
        small chunks are also the fastest: anny's dense skinning is memory-bound)."""
        root_pos = np.asarray(root_pos, dtype=float)
        if root_pos.ndim != 2 or root_pos.shape[1] != 3 or len(root_pos) < 1:
            raise InputError(
                "pose_batch root_pos", f"expected shape (T, 3) with T >= 1, got {root_pos.shape}"
            )
        T = len(root_pos)
        root_pos = _check_array(root_pos, (T, 3), "pose_batch root_pos")
        root_rot = _check_array(root_rot, (T, 3, 3), "pose_batch root_rot")
        bone_rot = _check_array(bone_rot, (T, len(sk.BONES), 3, 3), "pose_batch bone_rot")
        chunk = max(1, int(chunk))
        parts = [
            self._pose_chunk(
                rest,
                root_pos[s : s + chunk],
                root_rot[s : s + chunk],
                bone_rot[s : s + chunk],
                with_vertices,
            )
            for s in range(0, T, chunk)
        ]
        if len(parts) == 1:
            return parts[0]
        return PosedBody(
            **{
                f.name: (
                    None
                    if getattr(parts[0], f.name) is None
                    else np.concatenate([getattr(p, f.name) for p in parts])
                )
                for f in dataclasses.fields(PosedBody)
            }
        )

    def pose_motion(
        self,
        rest: RestBody,
        motion: Motion,
        frames=None,
        retarget: bool = True,
        with_vertices: bool = True,
    ) -> PosedBody:
        """Pose the body along a :class:`~egovip.motion.base.Motion` (all frames, or the
        given frame indices). With ``retarget`` the motion is first put on this body's bone
        lengths (``Motion.retarget``: rotations kept, root trajectory rescaled to the legs)."""
        if retarget:
            motion = motion.retarget(rest.bone_lengths)
        idx = (
            np.arange(motion.n_frames)
            if frames is None
            else np.asarray(frames, dtype=int).reshape(-1)
        )
        if idx.size == 0 or idx.min() < 0 or idx.max() >= motion.n_frames:
            raise InputError(
                f"motion {motion.name!r}", f"frame indices must lie in [0, {motion.n_frames})"
            )
        return self.pose_batch(
            rest,
            motion.root_pos[idx],
            motion.root_rot[idx],
            motion.bone_rot[idx],
            with_vertices=with_vertices,
        )

    def _fit_torso_chains(
        self, rest: RestBody, root_pos: np.ndarray, sources: np.ndarray, delta: np.ndarray
    ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Fit anny's torso to egovip's (``PoseConfig.fit_torso_chains``).

        ``sources`` (n, 17, 3, 3) holds the root and bone deltas, ``delta`` (n, 31, 3, 3) the
        per-anny-bone deltas of the plain interpolation. Returns new deltas and pinned world
        head positions {anny bone: (n, 3)} such that the neck, head top, shoulders and hips
        land on egovip's forward kinematics:

        * the lumbar/thoracic chain (Hips, LowerBack, Spine, Spine1) bends by slerp from the
          pelvis (fractions ``PoseConfig.spine_fractions``) to an end rotation fitted so that
          its chord follows the spine bone;
        * the skull (Head) turns with the head bone exactly, and the neck (Neck, Neck1) bends
          by slerp from the chest to an end fitted so that the head top lands on FK;
        * what a curved chain loses in chord length is spread along its heads in proportion
          to rest arc length (a stretch of the blend zones: 4 % of the trunk for a 23-degree
          forward bend of the spine against the pelvis, 10 % for 46 degrees; backward bends
          and twists about 1 %);
        * the clavicles (anny's start on Spine1 beside the neck) and the hip joints are aimed
          at the shoulders and hips, whose heads are pinned.
        """
        bi = self._bone_index
        C, t_floor = R_EGO_ANNY, rest.T_world_anny[:3, 3]
        head = rest.anny_rest_bone_heads @ C.T + t_floor  # rest heads, world
        tail = rest.anny_rest_bone_tails @ C.T + t_floor
        src = lambda b: sources[:, 1 + sk.B[b]]  # noqa: E731
        frac = lambda names: np.array([ANNY_BONE_DRIVERS[n][2] for n in names])  # noqa: E731
        delta = delta.copy()
        pins: dict[int, np.ndarray] = {}
        r0 = rest.root_pos
        # Lumbar/thoracic chain: Hips head -> LowerBack head -> ... -> neck, bending from the
        # pelvis by ``spine_fractions`` (anny's Hips bone is the trunk's lowest segment).
        spine = ["Hips", "LowerBack", "Spine", "Spine1"]
        seg = np.diff(np.stack([*(head[bi[n]] for n in spine), head[bi["Neck"]]]), axis=0)
        f = np.asarray(self.config.spine_fractions, dtype=float)
        D_spine = src("spine")
        neck = root_pos + D_spine @ (head[bi["Neck"]] - r0)
        start = root_pos - sources[:, 0] @ (r0 - head[bi["Hips"]])  # the posed Hips head
        R, _ = _fit_chain_end(sources[:, 0], D_spine, seg, f, neck - start, self.config)
        E = R[:, -1]  # the chest (Spine1)
        pts = _stretched_chain(start, R, seg, neck)
        for k, n in enumerate(spine):
            delta[:, bi[n]] = R[:, k]
        for k, n in enumerate(spine[1:]):
            pins[bi[n]] = pts[:, k]
        pins[bi["Neck"]] = neck
        # Neck chain: the skull (Head) turns with the head bone exactly; Neck and Neck1 bend
        # from the chest toward an end fitted so that the head top lands on FK.
        chain = ["Neck", "Neck1"]
        seg = np.diff(np.stack([*(head[bi[n]] for n in chain), head[bi["Head"]]]), axis=0)
        f = frac(chain)
        D_head = src("head")
        skull = D_head @ (tail[bi["Head"]] - head[bi["Head"]])
        top = neck + D_head @ (tail[bi["Head"]] - head[bi["Neck"]])
        R, _ = _fit_chain_end(E, D_head, seg, f, top - skull - neck, self.config)
        pts = _stretched_chain(neck, R, seg, top - skull)
        for k, n in enumerate(chain):
            delta[:, bi[n]] = R[:, k]
        delta[:, bi["Head"]] = D_head
        pins[bi["Neck1"]], pins[bi["Head"]] = pts[:, 0], pts[:, 1]
        # Clavicles and hip joints: aim from their (posed) heads at the FK joint.
        for side in ("l", "r"):
            cb, arm = _right_if(side, "LeftShoulder"), _right_if(side, "LeftArm")
            D = src(f"{side}_clavicle")
            start = pins[bi["Spine1"]] + E @ (head[bi[cb]] - head[bi["Spine1"]])
            shoulder = neck + D @ (head[bi[arm]] - head[bi["Neck"]])
            delta[:, bi[cb]] = (
                rotation_between(D @ (head[bi[arm]] - head[bi[cb]]), shoulder - start) @ D
            )
            pins[bi[arm]] = shoulder
            hj, leg = _right_if(side, "LHipJoint"), _right_if(side, "LeftUpLeg")
            D_root = sources[:, 0]
            start = root_pos + D_root @ (head[bi[hj]] - r0)
            hip = root_pos + src(f"{side}_pelvis") @ (head[bi[leg]] - r0)
            delta[:, bi[hj]] = (
                rotation_between(D_root @ (head[bi[leg]] - head[bi[hj]]), hip - start) @ D_root
            )
            pins[bi[leg]] = hip
        return delta, pins

    def _world_bone_poses(
        self, rest: RestBody, head0: np.ndarray, delta: np.ndarray, pins: dict[int, np.ndarray]
    ) -> np.ndarray:
        """anny's bone poses (n, 31, 4, 4) in the world from the per-bone world deltas: each
        head follows its parent (anny's ``"world-orient"`` rule) unless pinned."""
        C, t_floor = R_EGO_ANNY, rest.T_world_anny[:3, 3]
        head = rest.anny_rest_bone_heads @ C.T + t_floor
        n = len(delta)
        p = np.empty((n, len(self.bone_labels), 3))
        p[:, 0] = head0
        for c in range(1, len(self.bone_labels)):  # parents come first (checked at load)
            if c in pins:
                p[:, c] = pins[c]
            else:
                par = self.bone_parents[c]
                p[:, c] = p[:, par] + delta[:, par] @ (head[c] - head[par])
        return make_T(delta @ (C @ rest.anny_rest_bone_poses[:, :3, :3]), p)

    def _local_bone_pose(self, rest: RestBody, W_anny: np.ndarray) -> np.ndarray:
        """anny's ``"local-bone"`` pose parameters (n, 31, 4, 4) of bone poses W (anny frame):
        the root's world pose, then each bone's pose relative to its parent's divided by the
        same in the rest pose (what ``get_pose_parameterization`` computes, with rigid
        inverses instead of anny's general 4x4 inverse, 3 ms a call)."""
        par = np.array(self.bone_parents[1:])
        P = rest.anny_rest_bone_poses
        rel_rest = invert_T(P[par]) @ P[1:]
        rel = invert_T(W_anny[:, par]) @ W_anny[:, 1:]
        return np.concatenate([W_anny[:, :1], invert_T(rel_rest) @ rel], axis=1)

    def _pose_chunk(
        self, rest: RestBody, root_pos, root_rot, bone_rot, with_vertices: bool
    ) -> PosedBody:
        import torch

        n = len(root_pos)
        C = R_EGO_ANNY
        t_floor = rest.T_world_anny[:3, 3]
        # World deltas (eq. 3): the root's and each bone's, then one per anny bone.
        delta_root = root_rot @ rest.root_rot.T
        delta_bone = bone_rot @ np.swapaxes(rest.bone_rot, -1, -2)
        sources = np.concatenate([delta_root[:, None], delta_bone], axis=1)  # (n, 17, 3, 3)
        delta = _slerp_deltas(sources[:, self._drv_a], sources[:, self._drv_b], self._drv_t)
        pins: dict[int, np.ndarray] = {}
        if self.config.fit_torso_chains:
            delta, pins = self._fit_torso_chains(rest, root_pos, sources, delta)
        # Root head so that the posed hip centre lands on root_pos.
        h0 = C @ rest.anny_rest_bone_heads[0] + t_floor
        head0 = root_pos - np.einsum("nij,j->ni", delta_root, rest.root_pos - h0)
        T_world_annybone = self._world_bone_poses(rest, head0, delta, pins)
        # Into anny's frame for its skinning: T_anny_world @ T_world_bone.
        W = invert_T(rest.T_world_anny) @ T_world_annybone
        m = self._anny
        tt = lambda a: torch.as_tensor(a, dtype=self._torch_dtype)  # noqa: E731
        rest_poses = tt(rest.anny_rest_bone_poses[None])
        with torch.no_grad(), self.torch_threads():
            transforms, poses = m.get_bone_transforms(
                tt(W), rest_poses, pose_parameterization="world"
            )
            heads, tails = m.get_bone_ends(
                tt(rest.anny_rest_bone_heads[None]),
                tt(rest.anny_rest_bone_tails[None]),
                rest_poses,
                poses,
            )
            vertices = None
            if with_vertices:
                v = m.get_skinned_vertices(
                    tt(rest.anny_rest_vertices[None]).expand(n, -1, -1), transforms
                )
                vertices = v.cpu().numpy() @ C.T + t_floor
        to_world = lambda p: p @ C.T + t_floor  # noqa: E731
        joints = self._joints_from_bone_ends(
            to_world(heads.cpu().numpy()), to_world(tails.cpu().numpy())
        )
        # Realised bone rotations: direction from the joints, twist from the carrier bone.
        twist_ref = np.einsum("nbij,bj->nbi", delta[:, self._carrier], rest.bone_rot[:, :, 2])
        realised = sk.frame_from_direction(sk.bone_vectors(joints), twist_ref)
        return PosedBody(
            vertices=vertices,
            joints=joints,
            root_pos=joints[:, sk.ROOT].copy(),
            root_rot=root_rot.copy(),
            bone_rot=realised,
            bone_rot_error=relative_angle(bone_rot, realised),
            T_world_head=T_world_annybone[:, self._head_bone] @ rest.T_headbone_head,
            T_world_annybone=T_world_annybone,
            anny_pose=self._local_bone_pose(rest, W),
        )
