"""Synthetic Ego-VIP captures (paper 3.2): a motion on a random anny body, seen and felt by the
eyeglasses headset and the IMUs, written in the capture format of DESIGN.md.

``simulate(motion, config)`` runs the whole simulation in memory (images go to a callback, one
frame at a time, so long clips never sit in memory) and returns a :class:`Sequence`;
``synthesize(motion, out_dir, config)`` writes one capture folder (``egovip synth``).

Per sequence, from one seed: the body shape (``Shape.random``: adults over a wide range), the
appearance (clothing, skin, room, light, camera effects), a per-sequence headgear translation
(the glasses sitting differently on the face) and a smooth head-rotation jitter on the head
bone (paper 3.2 "head rotation, headgear translation"), the IMU offsets R^W and sensor noise,
and the VSLAM error of the headset trajectory. Everything is a pure function of the motion and
the config: the same seed writes the same bytes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.geometry import axis_angle, make_T, rotvec_to_matrix
from egovip.motion.base import Motion

log = logging.getLogger(__name__)


def _render_config():
    from egovip.sim.render import RenderConfig

    return RenderConfig()


def _imu_config():
    from egovip.sim.imu import ImuSimConfig

    return ImuSimConfig()


def _rig_geometry():
    from egovip.rig.headset import HeadsetConfig

    return HeadsetConfig()


def _traj_config():
    from egovip.sim.headset_traj import HeadsetTrajConfig

    return HeadsetTrajConfig()


@dataclass
class SynthConfig:
    """How one synthetic capture is made (saved in ``capture.json`` under ``source.config``)."""

    seconds: float | None = None
    """Duration; None keeps the whole motion."""
    seed: int = 0
    """The one seed every random choice of the sequence derives from."""
    imus: int = 4
    """IMU sites: 4 (wrists, ankles) or 8 (adds upper arms and thighs)."""
    fps: float = 30.0
    """Capture frame rate (the motion is resampled to it)."""
    image_format: str = "png"
    """Image files: png (lossless) or jpg."""
    jpeg_quality: int = 92
    lod: str = "full"
    """Body mesh level of detail for rendering: full or low."""
    shape: dict | None = None
    """Fixed body phenotypes (gender, age, muscle, weight, height, proportions); None: random."""
    shape_ranges: dict | None = None
    """With ``shape`` None: ``{phenotype: (lo, hi)}`` ranges for the random body instead of
    ``Shape.RANDOM_RANGES`` (``Shape.random``), e.g. heavy bodies; None: the adult ranges."""
    head_jitter_deg: float = 4.0
    """Amplitude of the smooth random head rotation added to the motion's head bone."""
    head_jitter_hz: float = 0.3
    """Bandwidth of that jitter."""
    head_pitch_deg: float = 0.0
    """Mean extra downward pitch of the head (about the body's right axis at the neck): a
    wearer who glances at their own body, which shows the legs over the belly more often."""
    headgear_trans_m: float = 0.008
    """Largest per-sequence translation of the headset on the face."""
    rig_geometry: object = field(default_factory=_rig_geometry)
    """egovip.rig.headset.HeadsetConfig: where the cameras sit on the glasses."""
    render: object = field(default_factory=_render_config)
    """egovip.sim.render.RenderConfig."""
    imu: object = field(default_factory=_imu_config)
    """egovip.sim.imu.ImuSimConfig."""
    headset: object = field(default_factory=_traj_config)
    """egovip.sim.headset_traj.HeadsetTrajConfig (the VSLAM error of head.txt)."""

    def __post_init__(self) -> None:
        if self.imus not in (4, 8):
            raise InputError("imus", f"must be 4 or 8, got {self.imus}")
        if self.image_format not in ("png", "jpg"):
            raise InputError("image_format", f"must be png or jpg, got {self.image_format!r}")
        if self.seconds is not None and not self.seconds > 0:
            raise InputError("seconds", f"must be positive, got {self.seconds}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise InputError("seed", f"must be a non-negative integer, got {self.seed!r}")
        if self.shape_ranges is not None:
            from egovip.body.anny_model import check_shape_ranges

            self.shape_ranges = check_shape_ranges(self.shape_ranges, "shape_ranges") or None

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
        return json.loads(json.dumps(out, default=_json_default))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


@dataclass
class Frame:
    """What the renderer produced for one frame (passed to ``on_frame``)."""

    index: int
    rgb: dict[str, np.ndarray]  # view -> (H, W, 3) uint8 RGB
    labels: dict[str, object]  # view -> egovip.sim.visibility.JointLabels


@dataclass
class Sequence:
    """A simulated sequence in memory.

    Attributes:
        fps, n_frames: timing.
        rig: the headset rig (egovip.rig.headset.Rig).
        shape: the body phenotypes.
        imu: egovip.sim.imu.ImuSignals (with the true R_W).
        T_world_head_vslam: (T, 4, 4) the noisy headset trajectory (head.txt).
        groundtruth: the arrays of groundtruth.npz (docs/capture.md).
        source: provenance for capture.json.
    """

    fps: float
    n_frames: int
    rig: object
    shape: object
    imu: object
    T_world_head_vslam: np.ndarray
    groundtruth: dict[str, np.ndarray]
    source: dict


def _smooth_noise(rng: np.random.Generator, n: int, fps: float, hz: float, dims: int) -> np.ndarray:
    """Band-limited noise (n, dims) with unit RMS: white noise through a Gaussian filter."""
    from scipy.ndimage import gaussian_filter1d

    sigma = max(fps / (2 * np.pi * max(hz, 1e-3)), 0.5)
    pad = int(4 * sigma) + 1
    w = rng.normal(size=(n + 2 * pad, dims))
    s = gaussian_filter1d(w, sigma, axis=0, mode="wrap")[pad : pad + n]
    rms = np.sqrt(np.mean(s**2)) if n > 1 else 1.0
    return s / max(rms, 1e-9)


def _sensor_positions(rig, joints: np.ndarray, bone_rot: np.ndarray, lengths: np.ndarray):
    """World positions (T, S, 3), bone rotations (T, S, 3, 3) and R_bone_sensor (S, 3, 3)."""
    pos, rots, mounts = [], [], []
    for m in rig.imus:
        b = sk.B[m.bone]
        base = joints[:, sk.BONE_BASE[b]]
        R = bone_rot[:, b]
        pos.append(base + np.einsum("tij,j->ti", R, m.p_bone(lengths[b])))
        rots.append(R)
        mounts.append(m.R_bone_sensor)
    return np.stack(pos, 1), np.stack(rots, 1), np.stack(mounts)


def floor_offset(body, rest, motion: Motion, step: int = 5) -> float:
    """Height of the lowest skin point that may touch the floor (``contact_vertices``) over
    every ``step``-th frame of ``motion`` (retargeted to ``rest``): subtracting it from the
    root height puts the body on z = 0.

    Motions put their lowest foot joint centre on the floor, and the skin is 2-7 cm under
    the ankles and toes. The toes do not count: egovip's foot is one rigid bone, so at
    push-off, where a real foot bends at the ball, anny's toes dip under the ball's height,
    and letting them touch the floor would float every flat-foot frame (by 2-3 cm in the
    Bandai walks)."""
    probe = np.arange(0, motion.n_frames, max(1, int(step)))
    keep = contact_vertices(body, rest)
    skin = body.pose_batch(
        rest, motion.root_pos[probe], motion.root_rot[probe], motion.bone_rot[probe]
    ).vertices
    return float(skin[:, keep, 2].min())


def contact_vertices(body, rest) -> np.ndarray:
    """Indices of the vertices that may touch the floor: all but the toes, the foot vertices
    in front of their toe joint (the ball of the foot) in the rest pose, which faces +y."""
    toes = np.zeros(body.n_vertices, bool)
    for side in ("l", "r"):
        foot = body.vertex_part == sk.P[f"{side}_foot"]
        toes |= foot & (rest.vertices[:, 1] > rest.joints[sk.J[f"{side}_toe"], 1])
    return np.flatnonzero(~toes)


def simulate(
    motion: Motion,
    config: SynthConfig | None = None,
    *,
    body=None,
    image_frames: Collection[int] | None = None,
    on_frame: Callable[[int, Frame], None] | None = None,
) -> Sequence:
    """Simulate a capture of ``motion``. Images are rendered for ``image_frames`` (default:
    every frame) and handed to ``on_frame(t, frame)``; visibility labels are computed for
    every frame either way."""
    from egovip.body import BodyModel, Shape
    from egovip.rig.headset import default_rig
    from egovip.sim.appearance import random_appearance
    from egovip.sim.camera_mesh import headless_mesh
    from egovip.sim.headset_traj import simulate_headset_trajectory
    from egovip.sim.imu import simulate_imu
    from egovip.sim.render import StereoRenderer
    from egovip.sim.visibility import label_joints

    cfg = config or SynthConfig()
    seeds = np.random.SeedSequence([cfg.seed, 0xE60]).generate_state(8)
    rng_shape, rng_jit, rng_imu, rng_head = (np.random.default_rng(int(s)) for s in seeds[:4])
    appearance_seed = int(seeds[4])

    body = body or BodyModel.load()
    shape = Shape(**cfg.shape) if cfg.shape else Shape.random(rng_shape, cfg.shape_ranges)
    rest = body.rest(shape)

    m = motion.resample(cfg.fps)
    if cfg.seconds is not None:
        n = int(round(cfg.seconds * cfg.fps))
        if n > m.n_frames:
            log.info("motion %s has %.2f s, fewer than the %.2f s asked for", m.name, m.duration,
                     cfg.seconds)
        m = m.slice(0, n)
    if m.n_frames < 3:
        raise InputError(motion.source or motion.name, f"has {m.n_frames} frames at {cfg.fps} fps; "
                         "a capture needs at least 3")
    m = m.retarget(rest.bone_lengths)
    T = m.n_frames
    # Motions put the lowest foot joint centre on the floor; the skin is below the joints.
    m.root_pos[:, 2] -= floor_offset(body, rest, m)

    # Head rotation jitter (paper 3.2) on the head bone, smooth in time.
    bone_rot = m.bone_rot.copy()
    if cfg.head_jitter_deg > 0:
        jit = _smooth_noise(rng_jit, T, cfg.fps, cfg.head_jitter_hz, 3)
        jit *= np.radians(cfg.head_jitter_deg) / np.sqrt(3)
        hb = sk.B["head"]
        bone_rot[:, hb] = rotvec_to_matrix(jit) @ bone_rot[:, hb]
    if cfg.head_pitch_deg:
        hb = sk.B["head"]
        down = axis_angle(m.root_rot[:, :, 0], np.full(T, -np.radians(cfg.head_pitch_deg)))
        bone_rot[:, hb] = down @ bone_rot[:, hb]
    # Headgear translation: the glasses sit a little differently on the face.
    shift = rng_jit.normal(size=3)
    shift *= cfg.headgear_trans_m * rng_jit.uniform() ** (1 / 3) / max(np.linalg.norm(shift), 1e-9)
    T_head_glasses = make_T(np.eye(3), shift)

    posed = body.pose_batch(rest, m.root_pos, m.root_rot, bone_rot, with_vertices=False)
    joints_ext = posed.joints
    T_world_head = posed.T_world_head @ T_head_glasses
    rig = default_rig(imus=cfg.imus, config=cfg.rig_geometry)
    cams = [rig.camera("left"), rig.camera("right")]
    mesh = body.mesh(cfg.lod)
    cmesh = headless_mesh(mesh.faces, mesh.face_part, mesh.n_vertices)
    uv = cmesh.vertices(body.lod_vertices(rest.vertices, cfg.lod))
    renderer = StereoRenderer(cams, cmesh.faces, cmesh.face_part, uv,
                              random_appearance(appearance_seed), cfg.render)
    frames_with_images = set(range(T)) if image_frames is None else set(image_frames)

    vis = np.zeros((T, 2, sk.K), np.int8)
    px = np.zeros((T, 2, sk.K, 2))
    depth = np.zeros((T, 2, sk.K))
    chunk = 16
    for s0 in range(0, T, chunk):
        idx = np.arange(s0, min(T, s0 + chunk))
        verts = body.pose_batch(rest, m.root_pos[idx], m.root_rot[idx], bone_rot[idx]).vertices
        for k, t in enumerate(idx):
            v = cmesh.vertices(body.lod_vertices(verts[k], cfg.lod))
            j13 = joints_ext[t, : sk.K]
            if t in frames_with_images:
                fr = renderer.render(v, T_world_head[t], j13, frame_index=int(t))
                labels = fr.labels
                if on_frame is not None:
                    on_frame(int(t), Frame(int(t), {c.name: vw.rgb for c, vw in zip(cams, fr.views)},
                                           {c.name: lab for c, lab in zip(cams, labels)}))
            else:
                scene = renderer.body_scene(v)
                labels = [label_joints(j13, T_world_head[t] @ c.T_head_cam, c, scene,
                                       cfg.render.visibility) for c in cams]
            for c, lab in enumerate(labels):
                vis[t, c], px[t, c], depth[t, c] = lab.code, lab.px, lab.depth

    p_sensor, R_sensor_bone, R_bone_sensor = _sensor_positions(rig, joints_ext, posed.bone_rot,
                                                               rest.bone_lengths)
    imu = simulate_imu(cfg.fps, R_sensor_bone, p_sensor, R_bone_sensor, [i.site for i in rig.imus],
                       cfg.imu, rng_imu)
    vslam = simulate_headset_trajectory(cfg.fps, T_world_head, cfg.headset, rng_head)

    gt = dict(
        joints=joints_ext[:, : sk.K],
        bone_rot=posed.bone_rot[:, sk.LIMB_BONE_IDX],
        visibility=vis,
        shape=shape.as_array(),
        imu_offsets=imu.R_W,
        joints_ext=joints_ext,
        bone_rot_all=posed.bone_rot,
        root_rot=posed.root_rot,
        T_world_head=T_world_head,
        px=px,
        depth=depth,
        bone_lengths=rest.bone_lengths,
        pose=posed.anny_pose,
    )
    source = dict(
        kind="synthetic",
        motion=dict(name=motion.name, source=motion.source, preset=motion.preset,
                    fps=motion.fps, meta=motion.meta),
        shape=shape.to_dict(),
        seed=cfg.seed,
        appearance_seed=appearance_seed,
        headgear_translation_m=shift.tolist(),
        config=cfg.to_dict(),
    )
    return Sequence(fps=cfg.fps, n_frames=T, rig=rig, shape=shape, imu=imu,
                    T_world_head_vslam=vslam, groundtruth=gt, source=source)


def _write_image(path: Path, rgb: np.ndarray, quality: int = 92) -> None:
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix == ".jpg" else []
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), params):
        raise InputError(path, "could not be written")


def write_capture_files(folder: Path, seq: Sequence, image_format: str | None) -> None:
    """Write capture.json, imu.npz, head.txt and groundtruth.npz of ``seq`` into ``folder``
    (the images are already there when ``image_format`` is given)."""
    from egovip import capture
    from egovip.sim.imu import save_imu_npz
    from egovip.tum import write_tum

    t = np.arange(seq.n_frames) / seq.fps
    save_imu_npz(folder / "imu.npz", seq.imu)
    write_tum(folder / "head.txt", t, seq.T_world_head_vslam,
              comment="egovip synthetic headset trajectory (VSLAM-like noise)")
    capture.write_groundtruth(folder / "groundtruth.npz", seq.groundtruth)
    meta = dict(
        format=capture.FORMAT,
        version=capture.VERSION,
        fps=seq.fps,
        frames=seq.n_frames,
        units=dict(length="m", angle="rad", time="s", depth="range from the optical centre, m"),
        rig=seq.rig.to_dict(),
        images={v: dict(folder=v, ext=image_format) for v in capture.VIEWS} if image_format else {},
        imu=dict(file="imu.npz", sites=list(seq.imu.sites)),
        head=dict(file="head.txt", format="tum"),
        groundtruth="groundtruth.npz",
        source=seq.source,
    )
    capture.write_meta(folder, meta)


def synthesize(motion: Motion, out: Path, config: SynthConfig | None = None, *, body=None,
               overwrite: bool = False) -> Path:
    """Write one capture of ``motion`` into the folder ``out`` (``egovip synth``).

    The capture is written into a temporary sibling folder and moved into place at the end, so
    an interrupted run never leaves a half capture under ``out``; an existing capture is only
    replaced with ``overwrite``."""
    from tqdm import tqdm

    from egovip import capture

    cfg = config or SynthConfig()
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        if (out / "capture.json").exists():
            raise InputError(out, "a capture already exists here; choose another --out or remove it")
        raise InputError(out, "folder exists and is not empty")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    for v in capture.VIEWS:
        (tmp / v).mkdir(parents=True)
    n_expected = None if cfg.seconds is None else int(round(cfg.seconds * cfg.fps))
    bar = tqdm(total=n_expected, desc=f"synth {motion.name}", unit="frame", leave=False)

    def on_frame(t: int, frame: Frame) -> None:
        for v in capture.VIEWS:
            _write_image(tmp / v / capture.image_name(t, cfg.image_format), frame.rgb[v],
                         cfg.jpeg_quality)
        bar.update(1)

    try:
        seq = simulate(motion, cfg, body=body, on_frame=on_frame)
        write_capture_files(tmp, seq, cfg.image_format)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    log.info("wrote %s (%d frames)", out, seq.n_frames)
    return out


# ----------------------------------------------------------------------------- training sets
def write_sequence_npz(path: Path, seq: Sequence) -> None:
    """One training sequence (IMU + ground truth + noisy head trajectory) as one .npz."""
    arrays = {f"gt_{k}": v for k, v in seq.groundtruth.items()}
    arrays.update(
        imu_t=seq.imu.t, imu_quat=seq.imu.quat_wxyz, imu_acc=seq.imu.acc, imu_gyro=seq.imu.gyro,
        imu_free_acc=seq.imu.free_acc, imu_sites=np.array(seq.imu.sites),
        head_vslam=seq.T_world_head_vslam, fps=seq.fps,
        source=json.dumps(seq.source, default=_json_default),
    )
    np.savez_compressed(path, **arrays)


def write_detector_samples(folder: Path, t: int, frame: Frame, ext: str) -> list[dict]:
    """Write one frame's detector samples: the left view as is and the right view flipped
    left-right with its labels mirrored (x' = W - 1 - x, left and right joints swapped), so
    every sample is seen by a left camera (paper 4.2: one network for both views)."""
    rows = []
    for view, rgb in frame.rgb.items():
        lab = frame.labels[view]
        px, dep, inv, code = lab.px.copy(), lab.depth.copy(), lab.inv_depth.copy(), lab.code.copy()
        flipped = view == "right"
        if flipped:
            rgb = rgb[:, ::-1]
            W = rgb.shape[1]
            px[:, 0] = W - 1 - px[:, 0]
            perm = sk.JOINT13_MIRROR
            px, dep, inv, code = px[perm], dep[perm], inv[perm], code[perm]
        name = f"{t:06d}_{view}.{ext}"
        _write_image(folder / name, rgb)
        rows.append(dict(image=name, frame=t, view=0 if view == "left" else 1, flipped=flipped,
                         px=px, depth=dep, inv_depth=inv, code=code))
    return rows
