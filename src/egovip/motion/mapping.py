"""Source skeletons and how their joints map onto egovip's extended joints.

A motion file (BVH, ASF/AMC) is first read into a :class:`SourceClip`: the positions and
world frames of the *source's* joints, in the file's own axes and length unit. A
:class:`JointMapping` then says which source point gives each egovip joint of
``skeleton.EXT_JOINTS`` (the root is not mapped: it is the mean of the two hips).

A source point is a source joint's position, or a point fixed in a source joint's frame
(:class:`Point` with an ``offset`` in file units): the Bandai head top is
``Point("Head", (10, 0, 0))``, the value the ten Bandai files with a non-zero head End Site
give it. Leaf joints are followed by a pseudo-joint ``<name>.end`` (a BVH ``End Site``, the
tip of an ASF leaf bone), so a mapping can also name a tip as ``head.end``.

Mappings come from presets (``PRESETS``: ``bandai``, ``cmu``, ``mixamo``), chosen
automatically from the file's joint names, or from a user mapping: a JSON object
``{"<egovip joint>": "<source joint>" | {"joint": "<source joint>", "offset": [x, y, z]}}``
(docs/motion.md). Names match exactly, else case-insensitively, else without a
``namespace:`` prefix.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_json, require_file
from egovip.motion.procedural import FOOT_REST_PITCH

log = logging.getLogger(__name__)

#: egovip joints a mapping must give, in ``EXT_JOINTS`` order without the root.
MAPPED_JOINTS: tuple[str, ...] = tuple(j for j in sk.EXT_JOINTS if j != "root")


@dataclass
class SourceClip:
    """A motion as its file describes it, before mapping and retargeting.

    Attributes:
        path: the motion file.
        format: ``"bvh"`` or ``"asf/amc"``.
        joint_names: the N source joints (with ``<leaf>.end`` pseudo-joints).
        parents: (N,) index of each joint's parent, -1 for the root.
        positions: (T, N, 3) joint positions in the file's axes and length unit.
        rotations: (T, N, 3, 3) ``R_file_joint``: each joint's frame in the file's axes
            (it moves the joint's children).
        fps: the file's frame rate.
        metres_per_unit: the file's length unit in metres, or None when the format does not
            say (BVH: the importer infers it).
        rest_positions: (N, 3) the zero pose (all channels or dofs zero), if the format has one.
        rest_rotations: (N, 3, 3) the joint frames in the zero pose.
        up_axis: the file's up axis (``"y"`` for BVH and ASF).
        units: a name for the length unit when the format states it (``"inch/0.45"``).
    """

    path: Path
    format: str
    joint_names: list[str]
    parents: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    fps: float
    metres_per_unit: float | None = None
    rest_positions: np.ndarray | None = None
    rest_rotations: np.ndarray | None = None
    up_axis: str = "y"
    units: str | None = None

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class Point:
    """A point fixed in a source joint's frame: ``p_joint + R_file_joint @ offset``
    (``offset`` in file units)."""

    joint: str
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


Candidate = str | Point


@dataclass(frozen=True)
class Preset:
    """A name mapping: per egovip joint, candidate source points (the first present wins).

    ``signature`` names joints typical of the source, to choose between presets that all
    resolve (CMU-BVH and Mixamo share most names).
    """

    name: str
    joints: dict[str, tuple[Candidate, ...]]
    signature: tuple[str, ...] = ()


#: The Bandai foot: ``Toes_L`` / ``Toes_R`` sit 11.7543 cm along local +x / -x of
#: ``Foot_L`` / ``Foot_R``, and the line from the ankle to them points 39.6 degrees down
#: whenever a foot stands flat (median and 5th percentile of 6,897 flat-stance frames of 40
#: walking clips: the foot is rigid then). egovip's flat foot points ``FOOT_REST_PITCH``
#: (16.5 degrees) down, as anny's does, so mapping the toe to ``Toes_*`` stood every body on
#: its toes, the ankle 14-16 cm over the floor. The preset's toe is therefore a point fixed
#: in the ``Foot_*`` frame: the ``Toes_*`` offset turned up by the difference about the
#: foot's lateral axis (local y), so a flat Bandai foot is a flat egovip foot.
BANDAI_FOOT_FLAT_PITCH_DEG = 39.6
BANDAI_TOE_CM = 11.7543


def _bandai_toe(side: str) -> Point:
    a = np.radians(BANDAI_FOOT_FLAT_PITCH_DEG) + FOOT_REST_PITCH
    sign = 1.0 if side == "L" else -1.0
    off = sign * BANDAI_TOE_CM * np.array([np.cos(a), 0.0, np.sin(a)])
    return Point(f"Foot_{side}", tuple(float(v) for v in off))


#: Bandai-Namco-Research-Motiondataset (``/work/shared/data/bandai_bvh``). Its Head End
#: Site is (10, 0, 0) cm in 10 files and zero in the others; the preset uses the point
#: (10, 0, 0) of the Head frame in every file so all clips have the same head bone. The
#: toes are points of the foot frames (see ``BANDAI_FOOT_FLAT_PITCH_DEG``).
BANDAI = Preset(
    "bandai",
    {
        "neck": ("Neck",),
        "head": (Point("Head", (10.0, 0.0, 0.0)),),
        "l_shoulder": ("UpperArm_L",),
        "r_shoulder": ("UpperArm_R",),
        "l_elbow": ("LowerArm_L",),
        "r_elbow": ("LowerArm_R",),
        "l_wrist": ("Hand_L",),
        "r_wrist": ("Hand_R",),
        "l_hip": ("UpperLeg_L",),
        "r_hip": ("UpperLeg_R",),
        "l_knee": ("LowerLeg_L",),
        "r_knee": ("LowerLeg_R",),
        "l_ankle": ("Foot_L",),
        "r_ankle": ("Foot_R",),
        "l_toe": (_bandai_toe("L"),),
        "r_toe": (_bandai_toe("R"),),
    },
    signature=("Chest", "Shoulder_L", "Shoulder_R", "joint_Root"),
)

#: CMU motion-capture database: ASF/AMC bone names (a bone's joint is its base, so
#: ``lhumerus`` is the shoulder) and the names of its BVH conversions.
CMU = Preset(
    "cmu",
    {
        "neck": ("lowerneck", "Neck"),
        "head": ("head.end", "head"),
        "l_shoulder": ("lhumerus", "LeftArm"),
        "r_shoulder": ("rhumerus", "RightArm"),
        "l_elbow": ("lradius", "LeftForeArm"),
        "r_elbow": ("rradius", "RightForeArm"),
        "l_wrist": ("lwrist", "LeftHand"),
        "r_wrist": ("rwrist", "RightHand"),
        "l_hip": ("lfemur", "LeftUpLeg"),
        "r_hip": ("rfemur", "RightUpLeg"),
        "l_knee": ("ltibia", "LeftLeg"),
        "r_knee": ("rtibia", "RightLeg"),
        "l_ankle": ("lfoot", "LeftFoot"),
        "r_ankle": ("rfoot", "RightFoot"),
        "l_toe": ("ltoes", "LeftToeBase"),
        "r_toe": ("rtoes", "RightToeBase"),
    },
    signature=("lhipjoint", "lowerback", "upperneck", "LHipJoint", "LowerBack", "Neck1"),
)

#: Mixamo rigs (``mixamorig:LeftArm``; the namespace prefix is optional).
MIXAMO = Preset(
    "mixamo",
    {
        "neck": ("mixamorig:Neck",),
        "head": ("mixamorig:HeadTop_End", "mixamorig:Head"),
        "l_shoulder": ("mixamorig:LeftArm",),
        "r_shoulder": ("mixamorig:RightArm",),
        "l_elbow": ("mixamorig:LeftForeArm",),
        "r_elbow": ("mixamorig:RightForeArm",),
        "l_wrist": ("mixamorig:LeftHand",),
        "r_wrist": ("mixamorig:RightHand",),
        "l_hip": ("mixamorig:LeftUpLeg",),
        "r_hip": ("mixamorig:RightUpLeg",),
        "l_knee": ("mixamorig:LeftLeg",),
        "r_knee": ("mixamorig:RightLeg",),
        "l_ankle": ("mixamorig:LeftFoot",),
        "r_ankle": ("mixamorig:RightFoot",),
        "l_toe": ("mixamorig:LeftToeBase",),
        "r_toe": ("mixamorig:RightToeBase",),
    },
    signature=("Spine2", "HeadTop_End", "LeftToe_End", "LeftHandIndex1"),
)

PRESETS: dict[str, Preset] = {p.name: p for p in (BANDAI, CMU, MIXAMO)}


@dataclass
class JointMapping:
    """Which source point gives each egovip joint.

    Attributes:
        preset: the preset used (``None`` when a user mapping gave every joint).
        source_names: egovip joint -> source joint name (``"Head+(10, 0, 0)"`` for a point
            off the joint), for ``MAPPED_JOINTS``.
        indices: (16,) the source joint of each, in ``MAPPED_JOINTS`` order.
        offsets: (16, 3) the offset in that joint's frame, file units (zero: the joint).
        user: the egovip joints that came from the user mapping.
    """

    preset: str | None
    source_names: dict[str, str]
    indices: np.ndarray
    offsets: np.ndarray
    user: tuple[str, ...] = ()

    @property
    def has_offset(self) -> np.ndarray:
        """(16,) whether each point is off its joint (it then moves with that joint)."""
        return np.any(self.offsets != 0.0, axis=-1)


def mapped_points(
    positions: np.ndarray, rotations: np.ndarray, mapping: JointMapping
) -> np.ndarray:
    """egovip joints (..., 17, 3) from source joints (..., N, 3) and frames (..., N, 3, 3):
    each mapped point, and the root as the mean of the hips. Same axes and units as given."""
    idx = mapping.indices
    pts = positions[..., idx, :] + np.einsum(
        "...kij,kj->...ki", rotations[..., idx, :, :], mapping.offsets
    )
    out = np.zeros((*positions.shape[:-2], len(sk.EXT_JOINTS), 3))
    for k, j in enumerate(MAPPED_JOINTS):
        out[..., sk.J[j], :] = pts[..., k, :]
    out[..., sk.ROOT, :] = 0.5 * (out[..., sk.J["l_hip"], :] + out[..., sk.J["r_hip"], :])
    return out


def _strip_namespace(name: str) -> str:
    return name.rsplit(":", 1)[-1]


def _lookup(name: str, names: list[str]) -> int | None:
    """Index of ``name`` among ``names``: exact, else case-insensitive, else with any
    ``namespace:`` prefix removed on both sides."""
    if name in names:
        return names.index(name)
    low = [n.lower() for n in names]
    if name.lower() in low:
        return low.index(name.lower())
    bare = [_strip_namespace(n).lower() for n in names]
    key = _strip_namespace(name).lower()
    return bare.index(key) if key in bare else None


def _as_point(c: Candidate) -> Point:
    return c if isinstance(c, Point) else Point(c)


def _resolve_preset(preset: Preset, names: list[str], skip: set[str]):
    """(egovip joint -> (index, Point), exact name matches, missing joints) for one preset.
    Candidates are tried in their order; each may match loosely (see ``_lookup``)."""
    found: dict[str, tuple[int, Point]] = {}
    exact = 0
    missing = []
    for joint in MAPPED_JOINTS:
        if joint in skip:
            continue
        for cand in map(_as_point, preset.joints[joint]):
            i = _lookup(cand.joint, names)
            if i is not None:
                found[joint] = (i, cand)
                exact += names[i] == cand.joint
                break
        else:
            missing.append(joint)
    return found, exact, missing


def load_mapping_file(path: str | Path) -> dict[str, Point]:
    """Read a user mapping file (JSON, see :func:`check_mapping`)."""
    p = require_file(path, "mapping file")
    return check_mapping(load_json(p, "mapping file"), p)


def check_mapping(data, source: str | Path | None) -> dict[str, Point]:
    """Validate a user mapping: ``{egovip joint: "source joint"}`` or ``{egovip joint:
    {"joint": "source joint", "offset": [x, y, z]}}``; errors name ``source`` and the key."""
    if not isinstance(data, dict):
        raise InputError(source, "a mapping must be a JSON object {egovip joint: source joint}")
    out: dict[str, Point] = {}
    for key, value in data.items():
        if key == "root":
            raise InputError(source, "joint 'root' cannot be mapped: it is the mean of the hips")
        if key not in MAPPED_JOINTS:
            raise InputError(
                source, f"unknown egovip joint {key!r}; mappable joints: {', '.join(MAPPED_JOINTS)}"
            )
        if isinstance(value, Point):
            out[key] = value
        elif isinstance(value, str) and value:
            out[key] = Point(value)
        elif isinstance(value, dict) and isinstance(value.get("joint"), str):
            off = value.get("offset", [0.0, 0.0, 0.0])
            ok = isinstance(off, (list, tuple)) and len(off) == 3
            ok = ok and all(isinstance(v, (int, float)) and np.isfinite(v) for v in off)
            if not ok or set(value) - {"joint", "offset"}:
                raise InputError(
                    source, f"joint {key!r}: expected {{'joint': name, 'offset': [x, y, z]}}"
                )
            out[key] = Point(value["joint"], tuple(float(v) for v in off))
        else:
            raise InputError(source, f"joint {key!r}: the source joint must be a name (string)")
    return out


def _describe(name: str, point: Point) -> str:
    if not any(point.offset):
        return name
    return f"{name}+({', '.join(f'{v:g}' for v in point.offset)})"


def resolve_mapping(
    names: list[str],
    source: str | Path,
    preset: str | None = None,
    mapping: dict | str | Path | None = None,
) -> JointMapping:
    """Map egovip joints onto the source joints ``names`` of the file ``source``.

    ``mapping`` (a dict or a JSON file) gives joints explicitly; the others come from
    ``preset`` (a name in ``PRESETS``) or, when it is None, from the preset that resolves
    all of them (ties: most signature joints, then most exact name matches, then the order
    of ``PRESETS``). A joint left without a source joint is an InputError naming the file,
    the missing joints and the file's joints.
    """
    user: dict[str, Point] = {}
    mapping_src: str | Path | None = source
    if isinstance(mapping, (str, Path)):
        mapping_src = Path(mapping)
        user = load_mapping_file(mapping)
    elif mapping is not None:
        user = check_mapping(mapping, "mapping")

    found: dict[str, tuple[int, Point]] = {}
    for joint, point in user.items():
        i = _lookup(point.joint, names)
        if i is None:
            raise InputError(
                mapping_src,
                f"joint {joint!r} is mapped to {point.joint!r}, which {Path(source).name} does "
                f"not have; its joints: {', '.join(names)}",
            )
        found[joint] = (i, point)

    chosen: str | None = None
    if len(found) < len(MAPPED_JOINTS):
        if preset is not None:
            if preset not in PRESETS:
                raise InputError(
                    source, f"unknown mapping preset {preset!r}; presets: {', '.join(PRESETS)}"
                )
            candidates = [PRESETS[preset]]
        else:
            candidates = list(PRESETS.values())
        results = []
        for order, p in enumerate(candidates):
            got, exact, missing = _resolve_preset(p, names, set(found))
            sig = sum(_lookup(s, names) is not None for s in p.signature)
            results.append((p, got, exact, sig, order, missing))
        complete = [r for r in results if not r[5]]
        if not complete:
            best = min(results, key=lambda r: (len(r[5]), r[4]))
            what = f"preset {preset!r} does not map" if preset else "no mapping preset maps"
            raise InputError(
                source,
                f"{what} joint(s) {', '.join(best[5])} (closest preset {best[0].name!r}); "
                f"pass a mapping file; the file's joints: {', '.join(names)}",
            )
        p, got, *_ = max(complete, key=lambda r: (r[3], r[2], -r[4]))
        chosen = p.name
        found.update(got)
    idx = np.array([found[j][0] for j in MAPPED_JOINTS])
    offsets = np.array([found[j][1].offset for j in MAPPED_JOINTS], dtype=float)
    return JointMapping(
        preset=chosen,
        source_names={j: _describe(names[found[j][0]], found[j][1]) for j in MAPPED_JOINTS},
        indices=idx,
        offsets=offsets,
        user=tuple(user),
    )
