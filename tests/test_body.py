"""The anny body adapter: rest body, posing, parts, headset mount, shape fit, contact sheet."""

import dataclasses

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from egovip import skeleton as sk
from egovip.body import (
    BodyModel,
    PoseConfig,
    Shape,
    ShapeFitConfig,
    age_in_years,
    fit_shape,
    fit_shape_from_posed,
    measured_bone_lengths,
    remove_intermediate_files,
    render_contact_sheet,
    render_sheet_image,
)
from egovip.body.anny_model import R_EGO_ANNY
from egovip.body.render_sheet import HEADER_PX, PART_COLOURS
from egovip.errors import InputError
from egovip.geometry import (
    axis_angle,
    invert_T,
    make_T,
    relative_angle,
    rot_x,
    rot_z,
    rotvec_to_matrix,
)
from egovip.motion.base import Motion


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def rest(model):
    return model.rest(Shape())


@pytest.fixture(scope="module")
def adult(model):
    return model.rest(Shape(gender=0.3, age=0.8, muscle=0.6, weight=0.4, height=0.45))


def flexed_elbow(rest, side="l", angle=np.pi / 2, R=None):
    """Rotations (default: the rest ones) with one forearm turned about its upper arm's x."""
    R = (rest.bone_rot if R is None else R).copy()
    ua = R[sk.B[f"{side}_upper_arm"]]
    R[sk.B[f"{side}_forearm"]] = axis_angle(ua[:, 0], angle) @ R[sk.B[f"{side}_forearm"]]
    return R


def torso_pose(rest, pelvis, spine, head, clav=0.0):
    """R_world_root and bone rotations with the pelvis, spine (with arms), head and the left
    clavicle turned by the given rotation vectors."""
    Rr, Rs, Rh = rotvec_to_matrix(np.array([pelvis, spine, head]))
    R = rest.bone_rot.copy()
    for b in ("spine", "l_clavicle", "r_clavicle", *[b for b in sk.BONES if "arm" in b]):
        R[sk.B[b]] = Rs @ R[sk.B[b]]
    R[sk.B["head"]] = Rh @ R[sk.B["head"]]
    R[sk.B["l_clavicle"]] = rot_x(clav) @ R[sk.B["l_clavicle"]]
    for b in (
        "l_pelvis",
        "r_pelvis",
        "l_thigh",
        "r_thigh",
        "l_lower_leg",
        "r_lower_leg",
        "l_foot",
        "r_foot",
    ):
        R[sk.B[b]] = Rr @ R[sk.B[b]]
    return Rr @ rest.root_rot, R


# ----------------------------------------------------------------------------- rest
def test_rest_joints_reproduce_default_bone_lengths(rest):
    assert rest.joints.shape == (len(sk.EXT_JOINTS), 3)
    assert np.abs(rest.bone_lengths - sk.DEFAULT_BONE_LENGTHS).max() < 1e-3
    # The bind pose is the skeleton's own: FK of R0 and the lengths gives the rest joints.
    fk = sk.forward_kinematics(rest.root_pos, rest.bone_rot, rest.bone_lengths)
    assert np.abs(fk - rest.joints).max() < 1e-9


def test_rest_feet_on_floor_facing_forward(model, rest, adult):
    for body in (rest, adult):
        assert abs(body.vertices[:, 2].min()) < 1e-12
        feet = body.joints[[sk.J[n] for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")], 2]
        assert np.all((feet > 0.005) & (feet < 0.12))
        # Facing +y: toes ahead of the ankles, the nose bridge ahead of the eyes.
        assert body.joints[sk.J["l_toe"], 1] > body.joints[sk.J["l_ankle"], 1] + 0.05
        assert np.allclose(body.T_world_anny[:3, :3], R_EGO_ANNY)
    assert 1.4 < rest.stature < 1.8 and adult.stature > rest.stature


def test_left_joints_at_negative_x(rest):
    for name in sk.EXT_JOINTS:
        x = rest.joints[sk.J[name], 0]
        if name.startswith("l_"):
            assert x < -0.05, name
            mirror = rest.joints[sk.JOINT_MIRROR[sk.J[name]]]
            assert np.allclose(mirror * [-1, 1, 1], rest.joints[sk.J[name]], atol=1e-6)
        elif not name.startswith("r_"):
            assert abs(x) < 1e-6, name
    # The root frame's x axis runs from the left hip to the right one.
    assert rest.root_rot[0, 0] > 0.999


def test_shape_random_gives_adults(model):
    rng = np.random.default_rng(5)
    shapes = [Shape.random(rng) for _ in range(12)]
    statures = np.array([model.rest(s).stature for s in shapes])
    assert np.all((statures > 1.45) & (statures < 2.0))
    assert statures.max() - statures.min() > 0.2
    for s in shapes:
        assert 17.0 <= age_in_years(s.age) <= 85.0
    assert age_in_years(0.77) == pytest.approx(18.0) and age_in_years(0.83) == pytest.approx(64.0)


def test_bad_input_is_rejected(model, rest):
    with pytest.raises(InputError, match="age"):
        Shape(age=1.5)
    with pytest.raises(InputError, match="phenotypes"):
        Shape.from_array([0.5] * 5)
    with pytest.raises(InputError, match="bone_rot"):
        model.pose(rest, rest.root_pos, rest.root_rot, rest.bone_rot[:8])
    bad = rest.bone_rot.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        model.pose(rest, rest.root_pos, rest.root_rot, bad)
    with pytest.raises(InputError, match=r"\(T, 3\)"):
        model.pose_batch(rest, rest.root_pos, rest.root_rot, rest.bone_rot)
    with pytest.raises(InputError, match="lod"):
        model.mesh("medium")
    with pytest.raises(InputError, match="13 or 17"):
        fit_shape(model, rest.joints[:12])


# ----------------------------------------------------------------------------- pose
def test_rest_rotations_reproduce_rest_vertices(model, rest):
    p = model.pose(rest, rest.root_pos, rest.root_rot, rest.bone_rot)
    assert np.abs(p.vertices - rest.vertices).max() < 1e-6
    assert np.abs(p.joints - rest.joints).max() < 1e-9
    assert np.abs(p.T_world_head - rest.T_world_head).max() < 1e-9
    assert p.bone_rot_error.max() < 1e-9


def test_rigid_motion_moves_everything_rigidly(model, rest):
    """Turning every rotation by G and moving the root: vertices, joints and the headset
    follow the same rigid transform (an oracle independent of anny's kinematics)."""
    G = rotvec_to_matrix(np.array([0.3, -0.5, 1.9]))
    t = np.array([1.0, -2.0, 0.4])
    root = G @ rest.root_pos + t
    p = model.pose(rest, root, G @ rest.root_rot, G @ rest.bone_rot)
    assert np.abs(p.vertices - (rest.vertices @ G.T + t)).max() < 1e-6
    assert np.abs(p.T_world_head - make_T(G, t) @ rest.T_world_head).max() < 1e-9


def test_elbow_flex_moves_wrist_like_fk_and_nothing_else(model, adult):
    R = flexed_elbow(adult, "l", np.pi / 2)
    p = model.pose(adult, adult.root_pos, adult.root_rot, R)
    fk = sk.forward_kinematics(adult.root_pos, R, adult.bone_lengths)
    assert np.linalg.norm(p.joints[sk.J["l_wrist"]] - fk[sk.J["l_wrist"]]) < 1e-3
    moved = np.linalg.norm(p.joints[sk.J["l_wrist"]] - adult.joints[sk.J["l_wrist"]])
    assert moved > 0.2  # a 90-degree turn of a 23 cm forearm
    others = [i for i in range(len(sk.EXT_JOINTS)) if i != sk.J["l_wrist"]]
    assert np.abs(p.joints[others] - adult.joints[others]).max() < 1e-9
    right = np.isin(model.vertex_part, [sk.P[n] for n in sk.BODY_PARTS if n.startswith("r_")])
    d = np.linalg.norm(p.vertices[right] - adult.vertices[right], axis=-1)
    # anny gives one right-finger vertex a 0.0006 weight on LeftHandFinger1; all else stays.
    assert d.max() < 1e-3 and np.sum(d > 1e-9) <= 1
    hand = model.vertex_part == sk.P["l_hand"]
    assert np.linalg.norm(p.vertices[hand] - adult.vertices[hand], axis=-1).min() > 0.1
    assert p.bone_rot_error.max() < 1e-9


def test_rigid_torso_random_limbs_match_fk(model, adult):
    rng = np.random.default_rng(1)
    for _ in range(3):
        Q = rotvec_to_matrix(rng.normal(size=3))
        R = Q @ adult.bone_rot
        for b in (*sk.LIMB_BONES, "l_foot", "r_foot"):
            R[sk.B[b]] = rotvec_to_matrix(rng.normal(size=3)) @ R[sk.B[b]]
        root = rng.normal(size=3)
        p = model.pose(adult, root, Q @ adult.root_rot, R)
        fk = sk.forward_kinematics(root, R, adult.bone_lengths)
        assert np.abs(p.joints - fk).max() < 1e-9
        assert p.bone_rot_error.max() < 1e-9


def test_torso_bends_keep_joints_on_fk(model, adult):
    """A bent spine, a nodded head, a shrug: the joints still follow FK exactly with the
    chain fit, the limb bones are realised exactly, the torso bones up to a small twist."""
    cases = [
        ((0, 0, 0), (0.6, 0, 0), (0.9, 0, 0), 0.0),
        ((-0.2, 0, 0), (0.6, 0, 0.5), (0.3, 0.2, 0.75), 0.4),
        ((0.1, 0.1, 0), (-0.3, 0.2, 0.8), (0, 0, 1.2), -0.3),
    ]
    plain = BodyModel(model.anny, model.cache_dir, PoseConfig(fit_torso_chains=False))
    for args in cases:
        root_rot, R = torso_pose(adult, *args)
        fk = sk.forward_kinematics(adult.root_pos, R, adult.bone_lengths)
        p = model.pose(adult, adult.root_pos, root_rot, R)
        assert np.abs(p.joints - fk).max() < 1e-6
        assert p.bone_rot_error[sk.LIMB_BONE_IDX].max() < 1e-9
        torso = [sk.B[b] for b in ("spine", "head", "l_clavicle", "r_clavicle")]
        assert np.degrees(p.bone_rot_error[torso]).max() < 10.0
        # The plain interpolation of the chains lags behind (why the fit exists).
        q = plain.pose(adult, adult.root_pos, root_rot, R)
        assert np.linalg.norm(q.joints[sk.J["neck"]] - fk[sk.J["neck"]]) > 0.03


def test_plain_chain_equals_annys_world_orient_kinematics(model, adult):
    """Without the chain fit, egovip's head placement is anny's own "world-orient" rule."""
    import torch

    plain = BodyModel(model.anny, model.cache_dir, PoseConfig(fit_torso_chains=False))
    root_rot, R = torso_pose(adult, (0.1, 0, 0.3), (0.5, -0.2, 0.4), (0.2, 0.4, 0.0), 0.3)
    p = plain.pose(adult, adult.root_pos + np.array([0.2, 0.1, 0.0]), root_rot, R)
    W_anny = invert_T(adult.T_world_anny) @ p.T_world_annybone
    D = torch.as_tensor(W_anny[None])
    with torch.no_grad():
        _, poses = model.anny.get_bone_transforms(
            D,
            torch.as_tensor(adult.anny_rest_bone_poses[None]),
            pose_parameterization="world-orient",
        )
    assert np.abs(poses[0].numpy() - W_anny).max() < 1e-9


def test_anny_pose_parameters_reproduce_the_mesh(model, adult):
    import torch

    root_rot, R = torso_pose(adult, (0.1, 0.2, 0.3), (0.4, 0, 0), (0.3, 0, 0.2), 0.2)
    R = flexed_elbow(adult, "r", 1.0, R)
    p = model.pose(adult, adult.root_pos + np.array([0.5, 0.0, 0.1]), root_rot, R)
    with torch.no_grad():
        out = model.anny(
            torch.as_tensor(p.anny_pose[None]),
            phenotype_kwargs=torch.as_tensor(adult.shape.as_array()[None]),
            pose_parameterization="local-bone",
        )
    v_world = out["vertices"][0].numpy() @ R_EGO_ANNY.T + adult.T_world_anny[:3, 3]
    assert np.abs(v_world - p.vertices).max() < 1e-6


def test_batch_matches_single_poses(model, adult):
    rng = np.random.default_rng(2)
    T = 5
    R = rotvec_to_matrix(0.4 * rng.normal(size=(T, len(sk.BONES), 3))) @ adult.bone_rot
    root_rot = rotvec_to_matrix(0.3 * rng.normal(size=(T, 3))) @ adult.root_rot
    root = adult.root_pos + 0.1 * rng.normal(size=(T, 3))
    batch = model.pose_batch(adult, root, root_rot, R, chunk=2)
    assert batch.vertices.shape == (T, model.n_vertices, 3)
    for t in (0, 3, 4):
        single = model.pose(adult, root[t], root_rot[t], R[t])
        for f in dataclasses.fields(single):
            # Equal up to the chain fit's tolerance (a batch iterates until all frames converge).
            assert np.allclose(
                getattr(batch, f.name)[t], getattr(single, f.name), rtol=0, atol=1e-6
            ), f.name
    motion = Motion("m", 30.0, root, root_rot, R, adult.bone_lengths)
    pm = model.pose_motion(adult, motion, frames=[1, 3], retarget=False, with_vertices=False)
    assert pm.vertices is None and np.allclose(pm.joints, batch.joints[[1, 3]])


# ----------------------------------------------------------------------------- parts, headset
def test_part_ids_near_joints_and_sides(model, adult):
    assert model.faces.dtype == np.int32 and model.faces.shape == (27420, 3)
    assert model.vertex_part.shape == (model.n_vertices,) and model.face_part.shape == (27420,)
    tree = cKDTree(adult.vertices)
    for name in sk.JOINTS:
        _, idx = tree.query(adult.joints[sk.J[name]], k=5)
        own = [sk.P[p] for p in sk.JOINT_OWN_PARTS[name]]
        assert np.isin(model.vertex_part[idx], own).mean() >= 0.6, name
    for part in sk.BODY_PARTS:
        x = adult.vertices[model.vertex_part == sk.P[part], 0]
        assert len(x) > 50, part
        if part.startswith("l_"):
            assert x.max() < 0.0, part
        elif part.startswith("r_"):
            assert x.min() > 0.0, part


def test_low_lod_follows_the_full_mesh(model, adult):
    low = model.mesh("low")
    assert low.faces.dtype == np.int32 and low.faces.max() < low.n_vertices < 2000
    R = flexed_elbow(adult, "l", 1.2)
    p = model.pose(adult, adult.root_pos, adult.root_rot, R)
    v_low = model.lod_vertices(p.vertices, "low")
    d, idx = cKDTree(p.vertices).query(v_low)
    assert d.max() < 0.03 and np.median(d) < 0.01
    assert (low.vertex_part == model.vertex_part[idx]).mean() > 0.9


def test_headset_between_the_eyes(model, adult):
    p_head = adult.T_world_head[:3, 3]
    eyes = adult.eye_centres
    assert eyes[0, 0] < 0 < eyes[1, 0]  # left eye at -x
    assert abs(p_head[0] - eyes[:, 0].mean()) < 1e-6 and abs(p_head[2] - eyes[:, 2].mean()) < 1e-6
    ahead = p_head[1] - eyes[:, 1].mean()
    assert 0.01 < ahead < 0.04  # on the skin of the nose bridge, in front of the eyeballs
    head_centre = 0.5 * (adult.joints[sk.J["neck"]] + adult.joints[sk.J["head"]])
    assert p_head[1] > head_centre[1] + 0.06
    assert adult.stature - 0.16 < p_head[2] < adult.stature - 0.07
    assert np.allclose(adult.T_world_head[:3, :3], np.eye(3))
    # A nod of the head (about the body's right axis) turns the headset by the same.
    nod = rot_x(-0.4)
    R = adult.bone_rot.copy()
    R[sk.B["head"]] = nod @ R[sk.B["head"]]
    p = model.pose(adult, adult.root_pos, adult.root_rot, R)
    assert relative_angle(p.T_world_head[:3, :3], nod) < 1e-9  # the skull turns with the head bone
    assert p.T_world_head[2, 3] < p_head[2] and p.T_world_head[1, 1] > 0.9


# ----------------------------------------------------------------------------- shape fit
def test_shape_fit_recovers_random_bodies(model):
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(20):
        truth = model.rest(Shape.random(rng))
        fit = fit_shape(model, truth.joints)
        fitted = model.rest(fit.shape)
        rel = lambda b: b.joints[: sk.K] - b.joints[sk.ROOT]  # noqa: E731
        errors.append(np.linalg.norm(rel(fitted) - rel(truth), axis=-1).mean())
        assert fit.residual.shape == (sk.K,) and fit.iterations >= 1
    assert np.mean(errors) < 0.01
    assert np.max(errors) < 0.01


def test_shape_fit_from_posed_joints(model):
    rng = np.random.default_rng(3)
    for _ in range(4):
        truth = model.rest(Shape.random(rng))
        # Random limbs on a rigid torso (the hips stay symmetric about the root).
        R = rotvec_to_matrix(0.5 * rng.normal(size=(6, 1, 3))) @ truth.bone_rot
        limbs = list(sk.LIMB_BONE_IDX)
        R[:, limbs] = rotvec_to_matrix(0.6 * rng.normal(size=(6, len(limbs), 3))) @ R[:, limbs]
        joints = sk.forward_kinematics(rng.normal(size=(6, 3)), R, truth.bone_lengths)[:, : sk.K]
        measured = measured_bone_lengths(joints, R[:, sk.LIMB_BONE_IDX])
        names = ("spine", "l_clavicle", "r_clavicle", "l_pelvis", "r_pelvis", *sk.LIMB_BONES)
        assert np.allclose(measured, truth.bone_lengths[[sk.B[b] for b in names]], atol=1e-9)
        fit = fit_shape_from_posed(model, joints, R)
        fitted = model.rest(fit.shape)
        assert np.abs(fitted.bone_lengths - truth.bone_lengths).mean() < 0.005
    # A body far from the prior still comes out (no prior pull of centimetres).
    truth = model.rest(Shape(gender=0.0, age=0.85, height=0.6))
    fit = fit_shape_from_posed(model, truth.joints[: sk.K], config=ShapeFitConfig(w_s=1e-4))
    assert abs(model.rest(fit.shape).stature - truth.stature) < 0.03


# ----------------------------------------------------------------------------- sheet, cache
def synthetic_motion(rest, T=6):
    """The rest pose with the left elbow bending from 0 to 90 degrees, the right one 30."""
    R = np.repeat(rest.bone_rot[None], T, axis=0)
    for t in range(T):
        R[t] = flexed_elbow(rest, "l", np.pi / 2 * t / (T - 1))
        R[t, sk.B["r_forearm"]] = flexed_elbow(rest, "r", np.pi / 6)[sk.B["r_forearm"]]
    heading = rot_z(np.linspace(0, 0.6, T))  # turning on the spot: the views follow
    return Motion(
        "bent_elbows",
        30.0,
        np.repeat(rest.root_pos[None], T, 0),
        heading @ rest.root_rot,
        heading[:, None] @ R,
        rest.bone_lengths,
    )


def test_contact_sheet_png_and_pixels(model, rest, tmp_path):
    motion = synthetic_motion(rest)
    out = render_contact_sheet(motion, tmp_path / "sheet.png", frames=6, model=model, size=128)
    with Image.open(out) as im:
        assert im.size == (6 * 128, HEADER_PX + 2 * 128)
    sheet = render_sheet_image(motion, frames=[0, 5], model=model, size=128)
    posed = model.pose_motion(rest, motion, frames=[0, 5])
    assert sheet.image.shape == (HEADER_PX + 2 * 128, 2 * 128, 3)
    for c in range(2):
        belly = 0.5 * (posed.joints[c, sk.ROOT] + posed.joints[c, sk.J["neck"]])
        eye = posed.T_world_head[c, :3, 3] - 0.02 * posed.T_world_head[c, :3, 1]
        knee = posed.joints[c, sk.J["r_knee"]]
        x, y = np.round(sheet.sheet_pixel(0, c, belly)).astype(int)
        assert sheet.part[y, x] == sk.P["torso"]  # front view
        x, y = np.round(sheet.sheet_pixel(1, c, knee)).astype(int)
        assert sheet.part[y, x] in (sk.P["r_thigh"], sk.P["r_lower_leg"])  # from the right
        for r in range(2):
            x, y = np.round(sheet.sheet_pixel(r, c, eye)).astype(int)
            assert sheet.part[y, x] == sk.P["head"]
            x0, y0 = sheet.tile_origin(r, c)
            assert sheet.part[y0 + 125, x0 + 2] == -1 and sheet.part[y0 + 20, x0 + 125] == -1
        # Front view: the subject's left hand is on the image's right and blue.
        hand = posed.joints[c, sk.J["l_wrist"]] + 0.04 * (
            posed.joints[c, sk.J["l_wrist"]] - posed.joints[c, sk.J["l_elbow"]]
        )
        (xh, yh), (xr, _) = np.round(
            sheet.sheet_pixel(0, c, np.stack([hand, posed.joints[c, sk.ROOT]]))
        ).astype(int)
        assert xh > xr + 10
        assert sheet.part[yh, xh] in (sk.P["l_hand"], sk.P["l_forearm"])
        rgb = sheet.image[yh, xh].astype(int)
        assert rgb[2] > rgb[0] + 40
    assert PART_COLOURS["l_hand"][2] > PART_COLOURS["l_hand"][0]


def test_remove_intermediate_files(tmp_path):
    v = tmp_path / "v14"
    v.mkdir()
    keep = v / "build_compact_model_data_abc.safetensors"
    drop = [v / "load_data_123.safetensors", v / "build_model_data_456.safetensors"]
    for p in (keep, *drop):
        p.write_bytes(b"x" * 100)
    other = tmp_path / "notes.txt"
    other.write_text("not anny's")
    assert remove_intermediate_files(tmp_path) == 200
    assert keep.exists() and other.exists() and not any(p.exists() for p in drop)


def test_shape_ranges_narrow_the_random_bodies_and_bad_ranges_are_one_line():
    from egovip.body import parse_shape_ranges

    ranges = parse_shape_ranges(["weight=0.8:0.9", "muscle=0.1:0.3", "height=0.5:0.5"])
    assert ranges == {"weight": (0.8, 0.9), "muscle": (0.1, 0.3), "height": (0.5, 0.5)}
    plain = [Shape.random(np.random.default_rng(s)) for s in range(50)]
    heavy = [Shape.random(np.random.default_rng(s), ranges) for s in range(50)]
    for p, h in zip(plain, heavy):
        assert 0.8 <= h.weight <= 0.9 and 0.1 <= h.muscle <= 0.3 and h.height == 0.5
        assert (h.gender, h.age, h.proportions) == (p.gender, p.age, p.proportions)
    assert sum(0.8 <= p.weight <= 0.9 and p.muscle <= 0.3 for p in plain) < 10
    assert Shape.random(np.random.default_rng(3), {}) == Shape.random(np.random.default_rng(3))
    for bad, message in [(["weight"], "NAME=LO:HI"), (["weight=a:b"], "numbers"),
                         (["waist=0.1:0.2"], "unknown phenotype 'waist'"),
                         (["weight=0.9:0.8"], "lo <= hi"), (["weight=0.5:1.5"], "lo <= hi"),
                         (["weight=0.1:0.2", "weight=0.3:0.4"], "weight is given twice")]:
        with pytest.raises(InputError, match=message):
            parse_shape_ranges(bad)
