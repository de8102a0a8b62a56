"""The egovip skeleton: joints, bones, bone frames, forward kinematics and its reverse.

Conventions (docs/conventions.md):

* The 13 output joints are ``JOINTS`` in the order of DESIGN.md. The kinematic tree adds four
  internal joints after them (``EXT_JOINTS``): ``root`` (hip centre, the mean of the hips),
  ``head`` (top of the head), ``l_toe`` and ``r_toe``.
* A bone joins a base joint to a tip joint. Its world rotation ``R_world_bone`` (paper eq. 1)
  has columns ``[s_x, s_y, s_z]``; ``s_y`` is the bone direction from base to tip (eq. 2).
  ``s_z`` fixes the twist: in the rest pose (standing, facing +y) it is the body's forward
  axis projected orthogonally to ``s_y`` (for the feet, which point forward, the up axis);
  ``s_x = s_y x s_z``.
* Forward kinematics: ``J_tip = J_base + length * R_world_bone[:, 1]``, starting at the root.
* The root frame ``R_world_root`` has columns (right, forward, up) of the pelvis.

Everything here is numpy and accepts any leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

from egovip.geometry import cross, normalize

#: The 13 joints every result carries, in this order (DESIGN.md).
JOINTS: tuple[str, ...] = (
    "neck",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
)
K = len(JOINTS)

#: Joints of the kinematic tree: the 13 output joints, then four internal ones.
EXT_JOINTS: tuple[str, ...] = (*JOINTS, "root", "head", "l_toe", "r_toe")
J = {name: i for i, name in enumerate(EXT_JOINTS)}
ROOT = J["root"]

#: Joints labelled visible regardless of occlusion (paper 3.2).
TORSO_JOINTS: tuple[str, ...] = ("neck", "l_shoulder", "r_shoulder", "l_hip", "r_hip")
ARM_JOINTS: tuple[str, ...] = ("l_elbow", "r_elbow", "l_wrist", "r_wrist")
LEG_JOINTS: tuple[str, ...] = ("l_knee", "r_knee", "l_ankle", "r_ankle")

#: Every bone of the tree as (name, base joint, tip joint), parents before children.
BONE_DEFS: tuple[tuple[str, str, str], ...] = (
    ("spine", "root", "neck"),
    ("head", "neck", "head"),
    ("l_clavicle", "neck", "l_shoulder"),
    ("r_clavicle", "neck", "r_shoulder"),
    ("l_pelvis", "root", "l_hip"),
    ("r_pelvis", "root", "r_hip"),
    ("l_upper_arm", "l_shoulder", "l_elbow"),
    ("r_upper_arm", "r_shoulder", "r_elbow"),
    ("l_forearm", "l_elbow", "l_wrist"),
    ("r_forearm", "r_elbow", "r_wrist"),
    ("l_thigh", "l_hip", "l_knee"),
    ("r_thigh", "r_hip", "r_knee"),
    ("l_lower_leg", "l_knee", "l_ankle"),
    ("r_lower_leg", "r_knee", "r_ankle"),
    ("l_foot", "l_ankle", "l_toe"),
    ("r_foot", "r_ankle", "r_toe"),
)
BONES: tuple[str, ...] = tuple(b[0] for b in BONE_DEFS)
B = {name: i for i, name in enumerate(BONES)}
BONE_BASE = np.array([J[b[1]] for b in BONE_DEFS])
BONE_TIP = np.array([J[b[2]] for b in BONE_DEFS])

#: The 8 limb bones of DESIGN.md (orientation errors are reported for these), in this order.
LIMB_BONES: tuple[str, ...] = (
    "l_upper_arm",
    "r_upper_arm",
    "l_forearm",
    "r_forearm",
    "l_thigh",
    "r_thigh",
    "l_lower_leg",
    "r_lower_leg",
)
LIMB_BONE_IDX = np.array([B[b] for b in LIMB_BONES])
#: A limb bone's tip joint among the 13 (its visibility class is the tip's, DESIGN.md).
LIMB_BONE_TIP = np.array([J[BONE_DEFS[B[b]][2]] for b in LIMB_BONES])
LIMB_BONE_BASE = np.array([J[BONE_DEFS[B[b]][1]] for b in LIMB_BONES])

#: IMU sites and the bone each sensor is strapped to.
IMU_SITES_4: tuple[str, ...] = ("l_wrist", "r_wrist", "l_ankle", "r_ankle")
IMU_SITES_8: tuple[str, ...] = (*IMU_SITES_4, "l_upper_arm", "r_upper_arm", "l_thigh", "r_thigh")
IMU_SITE_BONE: dict[str, str] = {
    "l_wrist": "l_forearm",
    "r_wrist": "r_forearm",
    "l_ankle": "l_lower_leg",
    "r_ankle": "r_lower_leg",
    "l_upper_arm": "l_upper_arm",
    "r_upper_arm": "r_upper_arm",
    "l_thigh": "l_thigh",
    "r_thigh": "r_thigh",
}


#: Body parts of the rendered mesh (per-pixel part ids index this tuple; -1 is background).
BODY_PARTS: tuple[str, ...] = (
    "torso",
    "head",
    "l_upper_arm",
    "r_upper_arm",
    "l_forearm",
    "r_forearm",
    "l_hand",
    "r_hand",
    "l_thigh",
    "r_thigh",
    "l_lower_leg",
    "r_lower_leg",
    "l_foot",
    "r_foot",
)
P = {name: i for i, name in enumerate(BODY_PARTS)}
#: The parts that count as a joint's own limb when labelling visibility (paper 3.2): the
#: first surface along the joint's ray must be one of these, near the joint.
JOINT_OWN_PARTS: dict[str, tuple[str, ...]] = {
    "neck": ("torso", "head"),
    "l_shoulder": ("torso", "l_upper_arm"),
    "r_shoulder": ("torso", "r_upper_arm"),
    "l_elbow": ("l_upper_arm", "l_forearm"),
    "r_elbow": ("r_upper_arm", "r_forearm"),
    "l_wrist": ("l_forearm", "l_hand"),
    "r_wrist": ("r_forearm", "r_hand"),
    "l_hip": ("torso", "l_thigh"),
    "r_hip": ("torso", "r_thigh"),
    "l_knee": ("l_thigh", "l_lower_leg"),
    "r_knee": ("r_thigh", "r_lower_leg"),
    "l_ankle": ("l_lower_leg", "l_foot"),
    "r_ankle": ("r_lower_leg", "r_foot"),
}


def _mirror_name(name: str) -> str:
    if name.startswith("l_"):
        return "r_" + name[2:]
    if name.startswith("r_"):
        return "l_" + name[2:]
    return name


#: Index of each joint's left/right counterpart (itself for centre joints).
JOINT_MIRROR = np.array([J[_mirror_name(n)] for n in EXT_JOINTS])
BONE_MIRROR = np.array([B[_mirror_name(n)] for n in BONES])
LIMB_BONE_MIRROR = np.array([LIMB_BONES.index(_mirror_name(n)) for n in LIMB_BONES])
JOINT13_MIRROR = JOINT_MIRROR[:K]
PART_MIRROR = np.array([P[_mirror_name(n)] for n in BODY_PARTS])

#: Bone lengths (m) of anny's default body (all phenotypes 0.5), for motions made without a body.
DEFAULT_BONE_LENGTHS = np.array(
    [0.5207, 0.2448, 0.1863, 0.1863, 0.1019, 0.1019, 0.2525, 0.2525,
     0.2271, 0.2271, 0.3917, 0.3917, 0.4023, 0.4023, 0.1444, 0.1444]
)
#: Height of the root over the floor in anny's default rest pose (m).
DEFAULT_ROOT_HEIGHT = 0.835

#: Body axes in the root frame (right, forward, up).
RIGHT = np.array([1.0, 0.0, 0.0])
FORWARD = np.array([0.0, 1.0, 0.0])
UP = np.array([0.0, 0.0, 1.0])
#: The rest-pose twist reference of each bone, in the root frame (see module docstring).
REST_TWIST_REF = np.stack([UP if n.endswith("_foot") else FORWARD for n in BONES])


def joint_index(name: str) -> int:
    """Index of a joint in ``EXT_JOINTS``; a clear error for an unknown name."""
    try:
        return J[name]
    except KeyError:
        raise ValueError(f"unknown joint {name!r}; known joints: {', '.join(EXT_JOINTS)}") from None


def bone_index(name: str) -> int:
    """Index of a bone in ``BONES``; a clear error for an unknown name."""
    try:
        return B[name]
    except KeyError:
        raise ValueError(f"unknown bone {name!r}; known bones: {', '.join(BONES)}") from None


def frame_from_direction(direction: np.ndarray, twist_ref: np.ndarray) -> np.ndarray:
    """Bone rotation whose y axis is ``direction`` and whose z axis is ``twist_ref``
    made orthogonal to it (Gram-Schmidt). Shapes (..., 3) -> (..., 3, 3).

    Where ``twist_ref`` is (nearly) parallel to the direction, a fallback reference
    (world +x, or +y) is used so the result is always a rotation.
    """
    y = normalize(direction)
    z = twist_ref - np.sum(twist_ref * y, axis=-1, keepdims=True) * y
    n = np.linalg.norm(z, axis=-1, keepdims=True)
    bad = n[..., 0] < 1e-6
    if np.any(bad):
        fb = np.where(np.abs(y[..., :1]) < 0.9, RIGHT, FORWARD)
        zf = fb - np.sum(fb * y, axis=-1, keepdims=True) * y
        z = np.where(bad[..., None], zf, z)
        n = np.linalg.norm(z, axis=-1, keepdims=True)
    z = z / n
    x = cross(y, z)
    return np.stack([x, y, z], axis=-1)


def root_rotation(joints: np.ndarray) -> np.ndarray:
    """``R_world_root`` from joint positions (..., 17, 3) or (..., 13, 3): x from the left
    to the right hip, z the spine direction made orthogonal to x, y = z x x (forward)."""
    lh, rh, neck = joints[..., J["l_hip"], :], joints[..., J["r_hip"], :], joints[..., J["neck"], :]
    x = normalize(rh - lh)
    up = neck - 0.5 * (lh + rh)
    z = up - np.sum(up * x, axis=-1, keepdims=True) * x
    z = normalize(z)
    y = cross(z, x)
    return np.stack([x, y, z], axis=-1)


def forward_kinematics(
    root_pos: np.ndarray, bone_rot: np.ndarray, bone_lengths: np.ndarray
) -> np.ndarray:
    """Joint positions of the tree (..., 17, 3) from the root position (..., 3), the world
    bone rotations (..., 16, 3, 3) and the bone lengths (..., 16) or (16,)."""
    root_pos = np.asarray(root_pos, dtype=float)
    bone_rot = np.asarray(bone_rot, dtype=float)
    if bone_rot.shape[-3:] != (len(BONES), 3, 3):
        raise ValueError(f"bone_rot must end in ({len(BONES)}, 3, 3), got {bone_rot.shape}")
    lengths = np.broadcast_to(np.asarray(bone_lengths, dtype=float), bone_rot.shape[:-2])
    joints = np.zeros((*bone_rot.shape[:-3], len(EXT_JOINTS), 3))
    joints[..., ROOT, :] = root_pos
    offsets = bone_rot[..., :, :, 1] * lengths[..., None]
    for b in range(len(BONES)):  # parents come first in BONE_DEFS
        joints[..., BONE_TIP[b], :] = joints[..., BONE_BASE[b], :] + offsets[..., b, :]
    return joints


def bone_vectors(joints: np.ndarray) -> np.ndarray:
    """Tip minus base of every bone, (..., 17, 3) -> (..., 16, 3)."""
    return joints[..., BONE_TIP, :] - joints[..., BONE_BASE, :]


def inverse_kinematics(
    joints: np.ndarray, twist_ref: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The reverse of :func:`forward_kinematics`: world bone rotations (..., 16, 3, 3) and
    lengths (..., 16) from joint positions (..., 17, 3).

    ``twist_ref`` (..., 16, 3) gives, per bone, a world vector that the bone's z axis is
    turned toward. Without it the rest-pose rule is applied to the root frame computed from
    the hips and the neck (``root_rotation``): good for the torso, approximate for bent limbs.
    """
    joints = np.asarray(joints, dtype=float)
    if joints.shape[-2:] != (len(EXT_JOINTS), 3):
        raise ValueError(f"joints must end in ({len(EXT_JOINTS)}, 3), got {joints.shape}")
    vec = bone_vectors(joints)
    lengths = np.linalg.norm(vec, axis=-1)
    if twist_ref is None:
        twist_ref = default_twist_ref(root_rotation(joints))
    return frame_from_direction(vec, twist_ref), lengths


def default_twist_ref(root_rot: np.ndarray) -> np.ndarray:
    """The rest-pose twist references turned with the root: (..., 3, 3) -> (..., 16, 3)."""
    return np.einsum("...ij,bj->...bi", root_rot, REST_TWIST_REF)


def mirror_matrix() -> np.ndarray:
    """The reflection ``S = diag(-1, 1, 1)`` across the sagittal plane (x = 0)."""
    return np.diag([-1.0, 1.0, 1.0])


def mirror_points(points: np.ndarray, joint_axis: int = -2) -> np.ndarray:
    """Mirror joint positions across x = 0 and swap left and right.

    ``points`` is (..., N, 3) with N = 13 or 17 joints along ``joint_axis``.
    """
    n = points.shape[joint_axis]
    perm = {K: JOINT13_MIRROR, len(EXT_JOINTS): JOINT_MIRROR}.get(n)
    if perm is None:
        raise ValueError(f"expected 13 or {len(EXT_JOINTS)} joints, got {n}")
    out = points * np.array([-1.0, 1.0, 1.0])
    return np.take(out, perm, axis=joint_axis)


def mirror_rotations(rot: np.ndarray) -> np.ndarray:
    """Mirror bone rotations (..., N, 3, 3), N = 16 bones or 8 limb bones: ``S R S`` with left
    and right swapped. ``S R S`` keeps the y axis the mirrored bone direction and z the
    mirrored twist reference, and stays a proper rotation."""
    n = rot.shape[-3]
    perm = {len(BONES): BONE_MIRROR, len(LIMB_BONES): LIMB_BONE_MIRROR}.get(n)
    if perm is None:
        raise ValueError(f"expected {len(BONES)} or {len(LIMB_BONES)} bones, got {n}")
    S = mirror_matrix()
    out = S @ rot @ S
    return np.take(out, perm, axis=-3)


def mirror_root_rotation(root_rot: np.ndarray) -> np.ndarray:
    """Mirror ``R_world_root`` (..., 3, 3). Its x axis points left to right, so after the
    reflection the right axis is ``-S x``: ``S R S`` again."""
    S = mirror_matrix()
    return S @ root_rot @ S
