"""Motion import: BVH (bvhio) and ASF/AMC readers, mapping presets, retargeting, errors.

Known answers come from small files written here (a CMU-layout ASF/AMC pair whose joint
positions are worked out by hand, BVH files in three naming schemes); bvhio's own scene
graph is the oracle for the BVH forward kinematics; the 245 Bandai clips (skipped when
``../shared/data/bandai_bvh`` is absent) check bone lengths, floor contact, heading and twist.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.geometry import relative_angle, rotation_angle
from egovip.motion.asf_amc import INCH_M, read_asf_amc
from egovip.motion.base import Motion
from egovip.motion.bvh import read_bvh
from egovip.motion.importer import R_ZUP_YUP, load_motion, motion_info, read_source, retarget
from egovip.motion.mapping import MAPPED_JOINTS, mapped_points, resolve_mapping
from egovip.motion.procedural import FOOT_REST_PITCH
from egovip.paths import shared_data_dir

# --------------------------------------------------------------------------------------------
# Small BVH files: a T-pose skeleton (Y up, facing +Z, the subject's left at +X), in cm.

CMU_NAMES = {
    "hips": "Hips", "lhip": "LeftUpLeg", "lknee": "LeftLeg", "lankle": "LeftFoot",
    "ltoe": "LeftToeBase", "rhip": "RightUpLeg", "rknee": "RightLeg", "rankle": "RightFoot",
    "rtoe": "RightToeBase", "spine": "Spine", "chest": "Spine1", "neck": "Neck", "head": "Head",
    "lclav": "LeftShoulder", "lsho": "LeftArm", "lelb": "LeftForeArm", "lwri": "LeftHand",
    "rclav": "RightShoulder", "rsho": "RightArm", "relb": "RightForeArm", "rwri": "RightHand",
}  # fmt: skip
MIXAMO_NAMES = {k: "mixamorig:" + v for k, v in CMU_NAMES.items()} | {
    "chest": "mixamorig:Spine2", "extra": "mixamorig:HeadTop_End",
}  # fmt: skip
ODD_NAMES = {k: f"j_{k}" for k in CMU_NAMES}

#: (key, parent key, offset in cm). "extra" is Mixamo's HeadTop_End, only in files whose
#: names have it; without it the head has an End Site at the same place.
TPOSE = [
    ("hips", None, (0, 0, 0)),
    ("lhip", "hips", (10, 0, 0)), ("lknee", "lhip", (0, -42, 0)),
    ("lankle", "lknee", (0, -42, 0)), ("ltoe", "lankle", (0, -5, 12)),
    ("rhip", "hips", (-10, 0, 0)), ("rknee", "rhip", (0, -42, 0)),
    ("rankle", "rknee", (0, -42, 0)), ("rtoe", "rankle", (0, -5, 12)),
    ("spine", "hips", (0, 10, 0)), ("chest", "spine", (0, 30, 0)),
    ("neck", "chest", (0, 12, 0)), ("head", "neck", (0, 10, 0)),
    ("lclav", "chest", (3, 10, 0)), ("lsho", "lclav", (15, 0, 0)),
    ("lelb", "lsho", (28, 0, 0)), ("lwri", "lelb", (25, 0, 0)),
    ("rclav", "chest", (-3, 10, 0)), ("rsho", "rclav", (-15, 0, 0)),
    ("relb", "rsho", (-28, 0, 0)), ("rwri", "relb", (-25, 0, 0)),
    ("extra", "head", (0, 15, 0)),
]  # fmt: skip
END_SITES = {"ltoe": (0, 0, 5), "rtoe": (0, 0, 5), "lwri": (8, 0, 0), "rwri": (-8, 0, 0),
             "extra": (0, 5, 0), "head": (0, 15, 0)}  # fmt: skip
HIP_HEIGHT_CM = 94.0


def bvh_text(names: dict, frames: np.ndarray, unit: float = 1.0, fps: float = 30.0) -> str:
    """A BVH file of the T-pose skeleton with the joints ``names`` has. ``frames``
    (T, 6 + 3 * 21): the root's Xposition Yposition Zposition Zrotation Xrotation Yrotation,
    then each other joint's Zrotation Xrotation Yrotation (degrees), in ``TPOSE`` order."""
    kids: dict = {}
    for key, par, _ in TPOSE:
        if key in names:
            kids.setdefault(par, []).append(key)
    offsets = {k: o for k, _, o in TPOSE}
    out = ["HIERARCHY"]

    def joint(key: str, depth: int) -> None:
        pad = "  " * depth
        kind = "ROOT" if depth == 0 else "JOINT"
        out.append(f"{pad}{kind} {names[key]}")
        out.append(pad + "{")
        o = np.array(offsets[key], dtype=float) * unit
        out.append(f"{pad}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        if depth == 0:
            out.append(
                f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            )
        else:
            out.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for kid in kids.get(key, []):
            joint(kid, depth + 1)
        if key in END_SITES and not kids.get(key):
            e = np.array(END_SITES[key], dtype=float) * unit
            out.extend(
                [
                    f"{pad}  End Site",
                    pad + "  {",
                    f"{pad}    OFFSET {e[0]} {e[1]} {e[2]}",
                    pad + "  }",
                ]
            )
        out.append(pad + "}")

    joint("hips", 0)
    out += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {1.0 / fps:.7f}"]
    f = np.array(frames, dtype=float)
    f[:, :3] *= unit
    keep = [c for c in range(f.shape[1]) if c < 6 or TPOSE[1 + (c - 6) // 3][0] in names]
    f = f[:, keep]
    out += [" ".join(f"{v:.6f}" for v in row) for row in f]
    return "\n".join(out) + "\n"


def tpose_frames(n: int = 4, drift_cm: float = 5.0) -> np.ndarray:
    """Frames of a subject standing in the T-pose, drifting ``drift_cm`` per frame along +Z."""
    f = np.zeros((n, 6 + 3 * (len(TPOSE) - 1)))
    f[:, 1] = HIP_HEIGHT_CM
    f[:, 2] = drift_cm * np.arange(n)
    return f


def col(key: str, axis: str) -> int:
    """Column of joint ``key``'s rotation channel ``axis`` (Z, X or Y) in ``tpose_frames``."""
    k = [t[0] for t in TPOSE].index(key)
    return 3 + "ZXY".index(axis) if k == 0 else 6 + 3 * (k - 1) + "ZXY".index(axis)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def world_points(motion, clip, mapping) -> np.ndarray:
    """The mapped source points in egovip's world, by the placement ``meta`` records."""
    R = np.array(motion.meta["R_world_file"])
    t = np.array(motion.meta["t_world_m"])
    s = motion.meta["metres_per_unit"]
    return (
        s * np.einsum("ij,tnj->tni", R, mapped_points(clip.positions, clip.rotations, mapping)) + t
    )


# --------------------------------------------------------------------------------------------
# BVH: reading, presets, placement, units, twist.


def test_bvh_position_channels_replace_the_offset(tmp_path):
    """A joint's position channels replace its OFFSET (bvhio's reading, which the Bandai
    files need): a child whose channels say (0, 20, 0) sits 20 above its parent, not 20 + 7."""
    text = """HIERARCHY
ROOT A
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT B
  {
    OFFSET 0 7 0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 4 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
10 0 0 0 0 0 0 20 0 0 0 0
10 0 0 90 0 0 0 20 0 0 0 0
"""
    clip = read_bvh(write(tmp_path / "ab.bvh", text))
    assert clip.joint_names == ["A", "B", "B.end"]
    assert clip.fps == pytest.approx(10.0)
    np.testing.assert_allclose(clip.positions[0], [[10, 0, 0], [10, 20, 0], [10, 24, 0]], atol=1e-5)
    # Frame 2: A turned +90 degrees about Z (x -> y, y -> -x): B at A + Rz (0, 20, 0).
    np.testing.assert_allclose(clip.positions[1], [[10, 0, 0], [-10, 0, 0], [-14, 0, 0]], atol=1e-5)
    # The zero pose uses the OFFSETs.
    np.testing.assert_allclose(clip.rest_positions, [[1, 2, 3], [1, 9, 3], [1, 13, 3]])


def test_bvh_forward_kinematics_matches_bvhio_scene_graph():
    """Oracle: bvhio's own hierarchy (readAsHierarchy + loadPose) on a real Bandai clip."""
    folder = shared_data_dir()
    if folder is None:
        pytest.skip("Bandai BVH folder ../shared/data/bandai_bvh not found (set EGOVIP_BANDAI)")
    import bvhio

    path = folder / "dataset-1_bow_active_001.bvh"
    clip = read_bvh(path)
    root = bvhio.readAsHierarchy(str(path))
    joints = [j for j, _, _ in root.layout()]
    for frame in (0, 40, 90):
        root.loadPose(frame)
        for j in joints:
            k = clip.joint_names.index(j.Name)
            np.testing.assert_allclose(clip.positions[frame, k], list(j.PositionWorld), atol=2e-3)


@pytest.mark.parametrize(
    ("names", "preset", "head"),
    [(CMU_NAMES, "cmu", "Head.end"), (MIXAMO_NAMES, "mixamo", "mixamorig:HeadTop_End")],
)
def test_bvh_preset_chosen_from_joint_names(tmp_path, names, preset, head):
    path = write(tmp_path / "a.bvh", bvh_text(names, tpose_frames()))
    m = load_motion(path)
    assert m.preset == preset
    assert m.meta["mapping"]["head"] == head
    assert m.meta["mapping"]["l_shoulder"] == names["lsho"]
    info = motion_info(path)
    assert info["preset"] == preset and info["frames"] == 4 and info["fps"] == pytest.approx(30.0)
    assert names["lwri"] in info["source_joints"]


def test_mixamo_names_without_prefix_choose_mixamo(tmp_path):
    names = {k: v.split(":")[1] for k, v in MIXAMO_NAMES.items()}
    m = load_motion(write(tmp_path / "a.bvh", bvh_text(names, tpose_frames())))
    assert m.preset == "mixamo" and m.meta["mapping"]["head"] == "HeadTop_End"


def test_bvh_tpose_placement_units_and_known_joints(tmp_path):
    """The T-pose file imports facing +y, root at the origin, lowest foot point (the toes,
    5 cm above the ankles) on the floor, in metres: joint positions known by hand."""
    m = load_motion(write(tmp_path / "t.bvh", bvh_text(CMU_NAMES, tpose_frames())), fps=None)
    assert m.meta["units"] == "cm" and m.meta["metres_per_unit"] == pytest.approx(0.01)
    assert m.meta["twist_reference"] == "zero_pose"
    J = m.joints()
    # Facing +Z in the file, so a half turn about z: the subject's left (file +X) is world -x.
    assert abs(abs(m.meta["heading_deg"]) - 180.0) < 1e-6
    np.testing.assert_allclose(m.root_rot[0], np.eye(3), atol=1e-9)
    root0 = np.array([0.0, 0.0, (HIP_HEIGHT_CM - 5) / 100])  # the toes 89 cm below the hips
    np.testing.assert_allclose(J[0, sk.ROOT], root0, atol=1e-9)
    np.testing.assert_allclose(J[0, sk.J["l_hip"]], root0 + np.array([-0.10, 0, 0]), atol=1e-9)
    np.testing.assert_allclose(J[0, sk.J["l_toe"]], [-0.10, 0.12, 0.0], atol=1e-9)
    np.testing.assert_allclose(J[0, sk.J["r_ankle"]], [0.10, 0.0, 0.05], atol=1e-9)
    np.testing.assert_allclose(
        J[0, sk.J["l_wrist"]], root0 + np.array([-(3 + 15 + 28 + 25) / 100, 0, 0.5]), atol=1e-9
    )
    np.testing.assert_allclose(
        J[0, sk.J["head"]], root0 + np.array([0, 0, 0.77]), atol=1e-9
    )  # Head.end
    # The file drifts +5 cm per frame along its +Z = the subject's forward = world +y.
    np.testing.assert_allclose(m.root_pos[:, 1], 0.05 * np.arange(4), atol=1e-9)
    # In the zero pose the bone frames are the rest rule itself.
    R_rest, _ = sk.inverse_kinematics(J[0])
    assert relative_angle(R_rest, m.bone_rot[0]).max() < 1e-9


def test_bvh_in_metres_gives_the_same_motion(tmp_path):
    frames = tpose_frames()
    frames[2, col("lelb", "Z")] = 40.0
    frames[3, col("lhip", "X")] = -30.0
    a = load_motion(write(tmp_path / "cm.bvh", bvh_text(CMU_NAMES, frames)))
    b = load_motion(write(tmp_path / "m.bvh", bvh_text(CMU_NAMES, frames, unit=0.01)))
    assert b.meta["units"] == "m"
    np.testing.assert_allclose(a.joints(), b.joints(), atol=1e-6)
    assert relative_angle(a.bone_rot, b.bone_rot).max() < 1e-6
    # A unit that makes no human leg needs scale=, which then applies as given.
    tiny = write(tmp_path / "tiny.bvh", bvh_text(CMU_NAMES, frames, unit=1e-5))
    with pytest.raises(InputError, match=r"tiny\.bvh: cannot infer the length unit"):
        load_motion(tiny)
    c = load_motion(tiny, scale=1e3)
    np.testing.assert_allclose(c.joints(), a.joints(), atol=1e-6)


def test_first_frame_heading_and_floor(tmp_path):
    """A subject turned 30 degrees about the vertical and raised 7 cm: the import turns it to
    face +y, puts its root at x = y = 0 and its lowest foot point at z = 0."""
    frames = tpose_frames(drift_cm=0.0)
    frames[1:, col("lsho", "Z")] = -60.0  # arms down after the first frame
    still = frames.copy()
    frames[:, col("hips", "Y")] = 30.0
    frames[:, 1] += 7.0
    frames[:, 0] = 50.0
    m = load_motion(write(tmp_path / "turned.bvh", bvh_text(CMU_NAMES, frames)), fps=None)
    # Facing file (sin 30, 0, cos 30) = world (0.5, -0.87, 0), 60 deg below +x: turn by 150.
    assert m.meta["heading_deg"] == pytest.approx(150.0, abs=1e-6)
    np.testing.assert_allclose(m.root_rot[0][:, 1], [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(m.root_pos[0, :2], 0.0, atol=1e-9)
    feet = [sk.J[n] for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")]
    assert m.joints()[:, feet, 2].min() == pytest.approx(0.0, abs=1e-12)
    # The same subject not turned gives the same motion.
    ref = load_motion(write(tmp_path / "straight.bvh", bvh_text(CMU_NAMES, still)), fps=None)
    np.testing.assert_allclose(m.joints(), ref.joints(), atol=1e-6)
    assert relative_angle(m.bone_rot, ref.bone_rot).max() < 1e-6


def test_forearm_twist_follows_the_source(tmp_path):
    """The twist of the forearm about its axis is the source's, whether the file stores it on
    the forearm joint (Bandai) or on the wrist (CMU); an elbow bend keeps the upper arm."""
    frames = tpose_frames(4)
    frames[1, col("lwri", "X")] = 60.0  # the hand turned 60 deg about the forearm (file +X)
    frames[2, col("lelb", "X")] = 45.0  # the forearm joint turned 45 deg about its own axis
    frames[3, col("lelb", "Z")] = 50.0  # an elbow bend
    m = load_motion(write(tmp_path / "tw.bvh", bvh_text(CMU_NAMES, frames)), fps=None)
    fa, ua = sk.B["l_forearm"], sk.B["l_upper_arm"]
    R = m.bone_rot
    # bvhio turns the channels into float32 quaternions: angles good to ~1e-5 degrees.
    assert np.degrees(relative_angle(R[0, fa], R[1, fa])) == pytest.approx(60.0, abs=1e-4)
    assert np.degrees(relative_angle(R[0, fa], R[2, fa])) == pytest.approx(45.0, abs=1e-4)
    for t in (1, 2):  # a pure twist: the bone direction is unchanged
        np.testing.assert_allclose(R[t, fa][:, 1], R[0, fa][:, 1], atol=1e-6)
    assert relative_angle(R[0, ua], R[3, ua]) < 1e-6
    assert np.degrees(relative_angle(R[0, fa], R[3, fa])) == pytest.approx(50.0, abs=1e-4)


# --------------------------------------------------------------------------------------------
# ASF/AMC: a CMU-layout skeleton with known lengths (file units; 1 unit = 0.0254 / 0.45 m).

ASF = """# a small CMU-layout skeleton
:version 1.10
:name TEST
:units
  mass 1.0
  length 0.45
  angle deg
:documentation
  known lengths for the import test
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
{bones}:hierarchy
  begin
    root lhipjoint rhipjoint lowerback
    lhipjoint lfemur
    lfemur ltibia
    ltibia lfoot
    lfoot ltoes
    rhipjoint rfemur
    rfemur rtibia
    rtibia rfoot
    rfoot rtoes
    lowerback upperback
    upperback thorax
    thorax lowerneck lclavicle rclavicle
    lowerneck upperneck
    upperneck head
    lclavicle lhumerus
    lhumerus lradius
    lradius lwrist
    rclavicle rhumerus
    rhumerus rradius
    rradius rwrist
  end
"""
#: name, direction, length, axis, dofs
BONES = [
    ("lhipjoint", (1, 0, 0), 2, (0, 0, 0), ""),
    ("lfemur", (0, -1, 0), 8, (0, 0, 20), "rx ry rz"),
    ("ltibia", (0, -1, 0), 8, (0, 0, 20), "rx"),
    ("lfoot", (0, 0, 1), 3, (0, 0, 0), "rx rz"),
    ("ltoes", (0, 0, 1), 1, (0, 0, 0), "rx"),
    ("rhipjoint", (-1, 0, 0), 2, (0, 0, 0), ""),
    ("rfemur", (0, -1, 0), 8, (0, 0, -20), "rx ry rz"),
    ("rtibia", (0, -1, 0), 8, (0, 0, -20), "rx"),
    ("rfoot", (0, 0, 1), 3, (0, 0, 0), "rx rz"),
    ("rtoes", (0, 0, 1), 1, (0, 0, 0), "rx"),
    ("lowerback", (0, 1, 0), 4, (0, 0, 0), "rx ry rz"),
    ("upperback", (0, 1, 0), 4, (0, 0, 0), "rx ry rz"),
    ("thorax", (0, 1, 0), 4, (0, 0, 0), "rx ry rz"),
    ("lowerneck", (0, 1, 0), 2, (0, 0, 0), "rx ry rz"),
    ("upperneck", (0, 1, 0), 1, (0, 0, 0), "rx ry rz"),
    ("head", (0, 1, 0), 3, (0, 0, 0), "rx ry rz"),
    ("lclavicle", (1, 0, 0), 3, (0, 0, 0), "ry rz"),
    ("lhumerus", (1, 0, 0), 5, (0, 0, 90), "rx ry rz"),
    ("lradius", (1, 0, 0), 5, (0, 0, 90), "rx"),
    ("lwrist", (1, 0, 0), 1, (0, 0, 90), "ry"),
    ("rclavicle", (-1, 0, 0), 3, (0, 0, 0), "ry rz"),
    ("rhumerus", (-1, 0, 0), 5, (0, 0, -90), "rx ry rz"),
    ("rradius", (-1, 0, 0), 5, (0, 0, -90), "rx"),
    ("rwrist", (-1, 0, 0), 1, (0, 0, -90), "ry"),
]
UNIT_M = INCH_M / 0.45
ROOT_Y = 17.0  # hips 17 units up, ankles 16 below, feet horizontal: ankles and toes at y = 1


def asf_text(drop: str | None = None) -> str:
    blocks = []
    for i, (name, d, length, axis, dof) in enumerate(BONES):
        if name == drop:
            continue
        lines = ["  begin", f"     id {i + 1}", f"     name {name}",
                 f"     direction {d[0]} {d[1]} {d[2]}", f"     length {length}",
                 f"     axis {axis[0]} {axis[1]} {axis[2]}  XYZ"]  # fmt: skip
        if dof:
            lines.append(f"    dof {dof}")
            lines.append(
                "    limits " + "\n           ".join("(-180.0 180.0)" for _ in dof.split())
            )
        lines.append("  end")
        blocks.append("\n".join(lines) + "\n")
    text = ASF.format(bones="".join(blocks))
    if drop:  # take the bone out of the hierarchy too
        head, hier = text.split(":hierarchy")
        lines = [[t for t in ln.split() if t != drop] for ln in hier.splitlines()]
        text = head + ":hierarchy" + "\n".join("    " + " ".join(t) for t in lines) + "\n"
    return text


def amc_text(frames: list[dict]) -> str:
    """An AMC file; each frame is {bone: values}, missing dof bones are zero."""
    out = ["#!OML:ASF TEST.asf", ":FULLY-SPECIFIED", ":DEGREES"]
    for k, vals in enumerate(frames, start=1):
        out.append(str(k))
        out.append("root " + " ".join(str(v) for v in vals.get("root", (0, ROOT_Y, 0, 0, 0, 0))))
        for name, _, _, _, dof in BONES:
            if dof:
                v = vals.get(name, [0] * len(dof.split()))
                out.append(name + " " + " ".join(str(x) for x in v))
    return "\n".join(out) + "\n"


#: Frame 1 rest; 2 root moved and turned, femur bent; 3 arm raised and forearm twisted;
#: 4 the femur's dofs in order rx then ry (fixed axes, rx applied first).
AMC_FRAMES = [
    {},
    {"root": (1, ROOT_Y, 2, 0, 90, 0), "lfemur": (-90, 0, 0)},
    {"lhumerus": (90, 0, 0), "lradius": (90,), "lwrist": (90,)},
    {"lfemur": (-90, 90, 0)},
]


def expected_cmu_positions() -> dict[int, dict[str, np.ndarray]]:
    """Joint positions (file axes, file units) worked out by hand for AMC_FRAMES."""
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    rest = {"root": (0, 17, 0), "lfemur": (2, 17, 0), "ltibia": (2, 9, 0), "lfoot": (2, 1, 0),
            "ltoes": (2, 1, 3), "ltoes.end": (2, 1, 4), "lowerneck": (0, 29, 0),
            "lhumerus": (3, 29, 0), "lradius": (8, 29, 0), "lwrist": (13, 29, 0),
            "lwrist.end": (14, 29, 0), "head.end": (0, 35, 0)}  # fmt: skip
    f2_hip = np.array([1, 17, 2]) + np.array([0, 0, -2])  # root turned 90 deg about y: +x -> -z
    # Femur: rx = -90 about C's x axis (cos 20, sin 20, 0) (Rodrigues by hand), then the
    # root's Ry(90): (x, y, z) -> (z, y, -x).
    bent = np.array([-c * s, -s * s, c])
    f2_knee = f2_hip + 8 * np.array([bent[2], bent[1], -bent[0]])
    # Frame 3: humerus rx = 90 about C's x = world y: (1, 0, 0) -> (0, 0, -1); the radius
    # adds another 90 deg about y: (-1, 0, 0); the wrist's ry twists about the forearm.
    f3 = {"lradius": (3, 29, -5), "lwrist": (-2, 29, -5), "lwrist.end": (-3, 29, -5)}
    # Frame 4: the bent femur then turned +90 deg about C's y axis (-s, c, 0) (Rodrigues
    # by hand: bent is orthogonal to it, so the result is axis x bent).
    f4_knee = np.array([2, 17, 0]) + 8 * np.array([c * c, c * s, s])
    return {
        0: {k: np.array(v, float) for k, v in rest.items()},
        1: {"root": np.array([1.0, 17, 2]), "lfemur": f2_hip, "ltibia": f2_knee},
        2: {k: np.array(v, float) for k, v in f3.items()},
        3: {"ltibia": f4_knee},
    }


@pytest.fixture
def cmu_files(tmp_path):
    write(tmp_path / "07.asf", asf_text())
    amc = write(tmp_path / "07_01.amc", amc_text(AMC_FRAMES))
    return tmp_path, amc


def test_asf_amc_joint_positions_known_by_hand(cmu_files):
    _, amc = cmu_files
    clip = read_asf_amc(amc)  # finds 07.asf beside 07_01.amc
    assert clip.metres_per_unit == pytest.approx(0.0254 / 0.45)
    assert clip.fps == 120.0
    for frame, joints in expected_cmu_positions().items():
        for name, p in joints.items():
            got = clip.positions[frame, clip.joint_names.index(name)]
            np.testing.assert_allclose(got, p, atol=1e-9, err_msg=f"frame {frame} {name}")


def test_asf_amc_imports_with_cmu_preset(cmu_files):
    _, amc = cmu_files
    m = load_motion(amc, fps=None)
    assert m.preset == "cmu" and m.meta["twist_reference"] == "zero_pose"
    assert m.meta["mapping"]["l_shoulder"] == "lhumerus" and m.meta["mapping"]["head"] == "head.end"
    # The standing skeleton: ankle to head top 34 units = 1.92 m.
    J = m.joints()
    height = J[0, sk.J["head"], 2] - J[0, sk.J["l_ankle"], 2]
    assert height == pytest.approx(34 * UNIT_M, abs=1e-9) and 1.5 < height < 2.1
    # Every hand-computed point, through the placement the motion records.
    R = np.array(m.meta["R_world_file"])
    t = np.array(m.meta["t_world_m"])
    egovip_of = {"lfemur": "l_hip", "ltibia": "l_knee", "lfoot": "l_ankle", "ltoes": "l_toe",
                 "lowerneck": "neck", "lhumerus": "l_shoulder", "lradius": "l_elbow",
                 "lwrist": "l_wrist", "head.end": "head"}  # fmt: skip
    checked = 0
    for frame, joints in expected_cmu_positions().items():
        for name, p in joints.items():
            if name in egovip_of:
                want = UNIT_M * R @ p + t
                np.testing.assert_allclose(J[frame, sk.J[egovip_of[name]]], want, atol=1e-6)
                checked += 1
    assert checked >= 14
    # The twist of lwrist (ry, about the forearm in CMU's skeleton) turns the forearm.
    fa = sk.B["l_forearm"]
    bend_only = load_motion(
        write(
            amc.parent / "07_02.amc",
            amc_text([{}, {}, {"lhumerus": (90, 0, 0), "lradius": (90,)}, {}]),
        ),
        fps=None,
    )
    assert np.degrees(
        relative_angle(m.bone_rot[2, fa], bend_only.bone_rot[2, fa])
    ) == pytest.approx(90.0, abs=1e-6)


def test_amc_resampled_120_to_30_keeps_positions(cmu_files):
    """Every 4th frame at 120 fps is a frame at 30 fps: the same joints and bone frames."""
    folder, _ = cmu_files
    frames = []
    for k in range(41):
        a = np.sin(2 * np.pi * k / 40)
        frames.append({"root": (0.1 * k, ROOT_Y + a, 0, 5 * a, 10 * a, 0),
                       "lfemur": (-40 * a, 5, 3), "ltibia": (60 * a * a,),
                       "lhumerus": (30 * a, 10, 0), "lradius": (45 * a,), "lwrist": (20 * a,),
                       "thorax": (5 * a, 0, 2)})  # fmt: skip
    amc = write(folder / "07_03.amc", amc_text(frames))
    full = load_motion(amc, fps=None)
    low = load_motion(amc, fps=30.0)
    assert full.fps == 120.0 and low.fps == 30.0 and low.n_frames == 11
    np.testing.assert_allclose(low.joints(), full.joints()[::4], atol=1e-9)
    assert relative_angle(low.bone_rot, full.bone_rot[::4]).max() < 1e-9
    mid = load_motion(amc, fps=60.0)
    assert mid.n_frames == 21
    assert np.abs(mid.joints() - full.joints()[::2]).max() < 1e-9


def test_user_mapping_file(tmp_path):
    """A JSON mapping gives the joints of a skeleton no preset knows."""
    frames = tpose_frames()
    path = write(tmp_path / "odd.bvh", bvh_text(ODD_NAMES, frames))
    with pytest.raises(InputError) as e:
        load_motion(path)
    msg = str(e.value)
    assert "odd.bvh" in msg and "l_shoulder" in msg and "j_lsho" in msg
    keys = {"neck": "neck", "l_shoulder": "lsho", "r_shoulder": "rsho", "l_elbow": "lelb",
            "r_elbow": "relb", "l_wrist": "lwri", "r_wrist": "rwri", "l_hip": "lhip",
            "r_hip": "rhip", "l_knee": "lknee", "r_knee": "rknee", "l_ankle": "lankle",
            "r_ankle": "rankle", "l_toe": "ltoe", "r_toe": "rtoe"}  # fmt: skip
    mapping = {j: ODD_NAMES[k] for j, k in keys.items()}
    mapping["head"] = {"joint": "j_head", "offset": [0, 15, 0]}  # the head top, in cm
    mfile = write(tmp_path / "map.json", json.dumps(mapping))
    m = load_motion(path, mapping=mfile)
    ref = load_motion(write(tmp_path / "cmu.bvh", bvh_text(CMU_NAMES, frames)))
    np.testing.assert_allclose(m.joints(), ref.joints(), atol=1e-9)
    # The provenance survives a save and load (it is plain JSON).
    m.save(tmp_path / "m.npz")
    back = Motion.load(tmp_path / "m.npz")
    assert back.meta == m.meta and back.source_joints == m.source_joints
    np.testing.assert_allclose(back.joints(), m.joints())
    assert m.preset is None and m.meta["mapping"]["head"] == "j_head+(0, 15, 0)"
    # A partial mapping completes from a preset; a bad one names the mapping file and key.
    part = load_motion(
        write(tmp_path / "c2.bvh", bvh_text(CMU_NAMES, frames)), mapping={"neck": "Spine1"}
    )
    assert part.preset == "cmu" and part.meta["mapping"]["neck"] == "Spine1"
    bad = write(tmp_path / "bad.json", json.dumps({"l_shoulder": "nope"}))
    with pytest.raises(InputError, match=r"bad\.json: joint 'l_shoulder' is mapped to 'nope'"):
        load_motion(path, mapping=bad)
    with pytest.raises(InputError, match=r"bad2\.json: unknown egovip joint 'elbow'"):
        load_motion(path, mapping=write(tmp_path / "bad2.json", '{"elbow": "x"}'))


# --------------------------------------------------------------------------------------------
# Malformed input: one line naming the file and the line or joint.


@pytest.fixture
def good_bvh(tmp_path) -> str:
    return bvh_text(CMU_NAMES, tpose_frames(3))


def _raises(path: Path, pattern: str, **kw) -> InputError:
    with pytest.raises(InputError) as e:
        load_motion(path, **kw)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    assert __import__("re").search(pattern, msg), msg
    return e.value


def test_missing_file(tmp_path):
    _raises(tmp_path / "nope.bvh", r"motion file not found")


def test_truncated_bvh(tmp_path, good_bvh):
    lines = good_bvh.splitlines()
    p = write(tmp_path / "trunc.bvh", "\n".join(lines[:-1]) + "\n")
    e = _raises(p, r"truncated: 'Frames:' says 3 frames but the file has 2 frame lines")
    assert e.line == len(lines)


def test_bvh_short_frame_line(tmp_path, good_bvh):
    lines = good_bvh.splitlines()
    lines[-2] = " ".join(lines[-2].split()[:-5])
    p = write(tmp_path / "short.bvh", "\n".join(lines) + "\n")
    e = _raises(p, r"line \d+: frame 2 has 61 values, the channels need 66")
    assert e.line == len(lines) - 1


def test_bvh_wrong_channel_count_on_frame_line(tmp_path, good_bvh):
    lines = good_bvh.splitlines()
    lines[-1] += " 1.0 2.0"
    p = write(tmp_path / "long.bvh", "\n".join(lines) + "\n")
    e = _raises(p, r"frame 3 has 68 values, the channels need 66")
    assert e.line == len(lines)


def test_bvh_channel_header_mismatch(tmp_path, good_bvh):
    p = write(
        tmp_path / "hdr.bvh", good_bvh.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation", 1)
    )
    line = next(i for i, ln in enumerate(p.read_text().splitlines(), 1) if "CHANNELS 4" in ln)
    e = _raises(p, r"joint 'LeftUpLeg': CHANNELS says 4 but lists 3 channels")
    assert e.line == line


@pytest.mark.parametrize(
    ("value", "pattern"), [("nan", r"value 7 is 'nan'"), ("abc", r"non-numeric value 'abc'")]
)
def test_bvh_nan_or_non_numeric(tmp_path, good_bvh, value, pattern):
    lines = good_bvh.splitlines()
    row = lines[-3].split()
    row[6] = value
    lines[-3] = " ".join(row)
    p = write(tmp_path / "nan.bvh", "\n".join(lines) + "\n")
    e = _raises(p, r"frame 1: " + pattern)
    assert e.line == len(lines) - 2


def test_bvh_unclosed_hierarchy(tmp_path, good_bvh):
    """A file cut inside the hierarchy (bvhio would loop forever on it)."""
    head = good_bvh.split("MOTION")[0].splitlines()[:30]
    p = write(tmp_path / "cut.bvh", "\n".join(head) + "\n")
    _raises(p, r"file ends early: expected")


def test_unknown_joints_without_mapping(tmp_path):
    p = write(tmp_path / "odd.bvh", bvh_text(ODD_NAMES, tpose_frames()))
    _raises(p, r"no mapping preset maps joint\(s\) neck, .*r_toe .*the file's joints: j_hips")


def test_amc_without_asf(tmp_path):
    p = write(tmp_path / "09_01.amc", amc_text([{}]))
    _raises(p, r"no skeleton file: looked for 09\.asf or 09_01\.asf")


def test_amc_uses_a_bone_the_asf_lacks(tmp_path):
    write(tmp_path / "07.asf", asf_text(drop="lwrist"))
    p = write(tmp_path / "07_01.amc", amc_text([{}]))
    line = next(i for i, ln in enumerate(p.read_text().splitlines(), 1) if ln.startswith("lwrist"))
    e = _raises(p, r"bone 'lwrist' is not in the skeleton file 07\.asf")
    assert e.line == line


def test_amc_wrong_dof_count_and_nan(tmp_path):
    write(tmp_path / "07.asf", asf_text())
    text = amc_text([{}, {}])
    bad = text.replace("lradius 0\n", "lradius 0 0\n", 1)
    p = write(tmp_path / "07_02.amc", bad)
    _raises(p, r"line \d+: bone 'lradius' \(dof line of 07\.asf\): expected 1 value\(s\), found 2")
    p = write(tmp_path / "07_03.amc", text.replace("ltibia 0\n", "ltibia nan\n", 1))
    _raises(p, r"bone 'ltibia' .*not finite")


def test_explicit_skeleton_and_unknown_preset(cmu_files, tmp_path):
    folder, amc = cmu_files
    other = write(tmp_path / "renamed.amc", amc.read_text())
    _raises(other, r"no skeleton file")
    m = load_motion(other, skeleton_file=folder / "07.asf", fps=None)
    assert m.n_frames == 4
    _raises(amc, r"unknown mapping preset 'bvh'; presets: bandai, cmu, mixamo", preset="bvh")
    _raises(amc, r"preset 'bandai' does not map joint\(s\) neck", preset="bandai")


# --------------------------------------------------------------------------------------------
# The 245 Bandai clips.

WALKING = ("walk",)
FOOT_POINTS = [sk.J[n] for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")]
LEG_JOINTS = [sk.J[n] for n in ("root", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle",
                                "r_ankle", "l_toe", "r_toe")]  # fmt: skip
#: Bones whose tip point is fixed in the driver joint's frame: their frame must be rigid in it.
RIGID_BONES = ("l_pelvis", "r_pelvis", "l_upper_arm", "r_upper_arm", "l_thigh",
               "r_thigh", "l_lower_leg", "r_lower_leg", "l_foot", "r_foot")  # fmt: skip


@dataclass
class ClipStats:
    name: str
    frames: int
    preset: str | None
    reference: str
    source_length_range_m: float  # max over the source's bones below Hips of (max - min)
    fk_error_m: np.ndarray  # (17,) max over frames of |FK(Motion) - mapped source|
    fk_bound_excess_m: float  # max of error - sum of |length - median| along the chain
    fk_per_frame_lengths_m: float  # FK with each frame's lengths vs mapped source
    lowest_foot_m: np.ndarray  # (T,) per frame the min height over the four foot points
    root_end_xy: np.ndarray
    rigid_twist_drift: float  # max over RIGID_BONES of the angle of K(t) K(0)^T
    rest_rule_error: float  # angle between frame-0 bone frames and the rest rule
    stance_foot_pitch_deg: np.ndarray  # foot bone pitch (down) in frames its ankle is still


def _clip_stats(path: Path) -> ClipStats:
    clip = read_source(path)
    jm = resolve_mapping(clip.joint_names, clip.path)
    m = retarget(clip, jm)
    hips = clip.joint_names.index("Hips")
    below = [j for j in range(len(clip.parents)) if clip.parents[j] >= 0 and j != hips]
    seg = np.linalg.norm(clip.positions[:, below] - clip.positions[:, clip.parents[below]], axis=-1)
    src = world_points(m, clip, jm)
    J = m.joints()
    err = np.linalg.norm(J - src, axis=-1)
    _, lengths = sk.inverse_kinematics(src)
    dev = np.abs(lengths - m.bone_lengths)
    chain = np.zeros_like(err)  # sum of |length - median| from the root to each joint
    for b in range(len(sk.BONES)):
        chain[:, sk.BONE_TIP[b]] = chain[:, sk.BONE_BASE[b]] + dev[:, b]
    J_pf = sk.forward_kinematics(m.root_pos, m.bone_rot, lengths)
    R_world_file = np.array(m.meta["R_world_file"])
    drift = 0.0
    for bone in RIGID_BONES:
        d = clip.joint_names.index(m.meta["twist_drivers"][bone])
        D = R_world_file @ clip.rotations[:, d]
        K = np.swapaxes(D, -1, -2) @ m.bone_rot[:, sk.B[bone]]
        drift = max(drift, float(relative_angle(K[:1], K).max()))
    rest = sk.frame_from_direction(sk.bone_vectors(J[0]), sk.default_twist_ref(m.root_rot[0]))
    return ClipStats(
        name=path.name,
        frames=clip.n_frames,
        preset=m.preset,
        reference=m.meta["twist_reference"],
        source_length_range_m=float(np.ptp(seg, axis=0).max() * m.meta["metres_per_unit"]),
        fk_error_m=err.max(axis=0),
        fk_bound_excess_m=float((err - chain).max()),
        fk_per_frame_lengths_m=float(np.abs(J_pf - src).max()),
        lowest_foot_m=J[:, FOOT_POINTS, 2].min(axis=1),
        root_end_xy=m.root_pos[-1, :2],
        rigid_twist_drift=drift,
        rest_rule_error=float(relative_angle(rest, m.bone_rot[0]).max()),
        stance_foot_pitch_deg=_stance_foot_pitch(J, m.fps),
    )


def _stance_foot_pitch(J: np.ndarray, fps: float) -> np.ndarray:
    """Pitch below horizontal (degrees) of each foot bone in the frames where its ankle moves
    slower than 5 cm/s (a planted foot)."""
    out = []
    for s in ("l", "r"):
        a, t = J[:, sk.J[f"{s}_ankle"]], J[:, sk.J[f"{s}_toe"]]
        d = t - a
        pitch = np.degrees(np.arcsin(-d[:, 2] / np.linalg.norm(d, axis=-1)))
        speed = np.r_[np.inf, np.linalg.norm(np.diff(a, axis=0), axis=-1) * fps]
        out.append(pitch[speed < 0.05])
    return np.concatenate(out)


@pytest.fixture(scope="module")
def bandai() -> list[ClipStats]:
    """Every Bandai clip imported once (about 10 s for all 245 on one core)."""
    folder = shared_data_dir()
    if folder is None:
        pytest.skip("Bandai BVH folder ../shared/data/bandai_bvh not found (set EGOVIP_BANDAI)")
    files = sorted(folder.glob("*.bvh"))
    return [_clip_stats(p) for p in files]


def test_all_bandai_clips_import(bandai):
    assert len(bandai) == 245
    assert sum(s.frames for s in bandai) == 41219
    assert {s.preset for s in bandai} == {"bandai"}
    assert {s.reference for s in bandai} == {"first_frame"}  # its zero pose is not a T-pose


def test_bandai_bone_lengths_constant(bandai):
    """Source bones (joint to parent, below the Hips, which carries the trajectory) stay
    within 1 mm over every clip: the position channels replace the offsets."""
    worst = max(s.source_length_range_m for s in bandai)
    assert worst < 1e-3, worst


def test_bandai_fk_reproduces_the_source_joints(bandai):
    """With each frame's lengths, FK of the retargeted bones gives back every mapped source
    joint; with the Motion's median lengths the legs stay exact and the upper body is off
    only by the stretch of the composite bones (spine, clavicles, head), never more."""
    assert max(s.fk_per_frame_lengths_m for s in bandai) < 1e-6
    assert max(s.fk_error_m[LEG_JOINTS].max() for s in bandai) < 1e-6
    assert max(s.fk_bound_excess_m for s in bandai) < 1e-9


def test_bandai_twist_follows_the_driver_joint(bandai):
    """Bones rigid in their driver joint keep one fixed frame in it all clip long, and the
    reference (first) frame's bone frames are the rest rule."""
    assert max(s.rigid_twist_drift for s in bandai) < 1e-9
    assert max(s.rest_rule_error for s in bandai) < 1e-9


def test_bandai_floor(bandai):
    """The floor is the lowest ankle or toe joint centre of the clip. In walking clips the
    lowest foot point of each frame stays within 3 cm of it, except at heel-only or toe-only
    contact, where the stance foot's joint centres all sit higher: measured over the 90
    walking clips (18,281 frames), 31 frames in 8 clips exceed 3 cm, at most 4.32 cm
    (dataset-1_walk-back_tired_001). The test holds 3 cm for 99.5 % of walking frames and
    5 cm for all of them."""
    assert max(abs(s.lowest_foot_m.min()) for s in bandai) < 1e-12
    walking = [s for s in bandai if any(w in s.name for w in WALKING)]
    assert len(walking) == 90
    low = np.concatenate([s.lowest_foot_m for s in walking])
    assert np.mean(low <= 0.03) >= 0.995
    assert low.max() < 0.05


def test_bandai_flat_foot_is_egovip_flat_foot(bandai):
    """A planted Bandai foot points 39.6 degrees down from the ankle to its Toes joint; the
    preset's toe point (``mapping.BANDAI_FOOT_FLAT_PITCH_DEG``) makes it egovip's flat foot,
    ``FOOT_REST_PITCH`` (16.5 degrees), so synthetic bodies stand on their soles, not on
    their toes. Measured over the 90 walking clips: median 16.49, quartiles 16.49 / 16.49,
    5th percentile 15.9 degrees (the toe joint mapped to Toes_*: 39.6 degrees)."""
    walking = [s for s in bandai if any(w in s.name for w in WALKING)]
    pitch = np.concatenate([s.stance_foot_pitch_deg for s in walking])
    assert len(pitch) > 5000
    flat = np.degrees(-FOOT_REST_PITCH)
    assert abs(np.median(pitch) - flat) < 0.2
    q25, q75 = np.percentile(pitch, [25, 75])
    assert flat - 1.0 < q25 and q75 < flat + 1.0


def test_bandai_walks_the_right_way(bandai):
    """Facing +y at the start: forward walks end at +y, backward at -y, sideways walks to the
    subject's left end at -x (egovip's x is the subject's right)."""
    by = {s.name: s.root_end_xy for s in bandai}

    def ends(tag):
        return np.array([xy for n, xy in by.items() if f"_{tag}_" in n])

    assert (ends("walk")[:, 1] > 1.0).all()
    assert (ends("walk-back")[:, 1] < -1.0).all()
    assert (ends("walk-left")[:, 0] < -0.5).all()
    assert (ends("walk-right")[:, 0] > 0.5).all()


def test_motion_info_on_a_bandai_clip():
    folder = shared_data_dir()
    if folder is None:
        pytest.skip("Bandai BVH folder ../shared/data/bandai_bvh not found (set EGOVIP_BANDAI)")
    info = motion_info(folder / "dataset-2_walk_normal_001.bvh")
    assert info["preset"] == "bandai" and info["fps"] == 30.0 and info["frames"] == 273
    assert info["duration_s"] == pytest.approx(273 / 30)
    assert info["mapping"]["head"] == "Head+(10, 0, 0)" and len(info["source_joints"]) == 27
    assert set(info["mapping"]) == set(MAPPED_JOINTS)


def test_y_up_to_z_up_is_a_proper_rotation():
    assert np.linalg.det(R_ZUP_YUP) == pytest.approx(1.0)
    np.testing.assert_allclose(R_ZUP_YUP.T @ R_ZUP_YUP, np.eye(3))
    np.testing.assert_allclose(R_ZUP_YUP @ [0, 1, 0], [0, 0, 1])
    assert rotation_angle(R_ZUP_YUP) == pytest.approx(np.pi / 2)
