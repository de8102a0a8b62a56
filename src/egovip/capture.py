"""A capture on disk (DESIGN.md "A capture on disk"): writing and reading, with validation.

One folder per sequence, readable with numpy and a JSON reader::

    capture.json      format, version, fps, frames, units, rig, image layout, provenance
    left/ right/      camera frames, one image file per frame (000000.png ...)
    imu.npz           t (T,), quat (T,S,4) wxyz in each sensor's global frame, acc (T,S,3) in the
                      sensor frame, gyro (T,S,3), free_acc (T,S,3) optional, sites (S,)
                      (read and written by egovip.sim.imu.load_imu_npz / save_imu_npz)
    head.txt          headset trajectory T_world_head in TUM format (t tx ty tz qx qy qz qw)
    groundtruth.npz   synthetic or mocap-labelled captures only (see GROUNDTRUTH_FIELDS)

``load(folder)`` reads and validates one and raises :class:`egovip.errors.InputError` naming
the file and the field for each missing or corrupt part. Images are read lazily.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_json, load_npz

FORMAT = "egovip-capture"
VERSION = 1
VIEWS = ("left", "right")

#: Ground-truth arrays: name -> (shape with T for frames, S for sensors; None = any), required.
GROUNDTRUTH_FIELDS: dict[str, tuple[tuple, bool]] = {
    "joints": (("T", sk.K, 3), True),  # world, metres
    "bone_rot": (("T", len(sk.LIMB_BONES), 3, 3), True),  # world R_world_bone of the limb bones
    "visibility": (("T", 2, sk.K), True),  # per view: 0 visible, 1 occluded, 2 outside
    "shape": ((None,), True),  # body parameters (anny phenotypes)
    "imu_offsets": (("S", 3, 3), True),  # the true R^W of eq. 8 per sensor
    "joints_ext": (("T", len(sk.EXT_JOINTS), 3), False),
    "bone_rot_all": (("T", len(sk.BONES), 3, 3), False),
    "root_rot": (("T", 3, 3), False),
    "T_world_head": (("T", 4, 4), False),  # the clean headset trajectory
    "px": (("T", 2, sk.K, 2), False),  # per view projection of each joint (pixels)
    "depth": (("T", 2, sk.K), False),  # per view range from the optical centre (m)
    "bone_lengths": ((len(sk.BONES),), False),
}


@dataclass
class Capture:
    """A capture read from disk. ``image(view, t)`` loads one frame (BGR uint8 as OpenCV)."""

    path: Path
    meta: dict
    rig: object  # egovip.rig.headset.Rig
    imu: object  # egovip.sim.imu.ImuSignals (R_W is None: it lives in groundtruth.npz)
    t: np.ndarray  # (T,) headset timestamps
    T_world_head: np.ndarray  # (T, 4, 4) from head.txt (the VSLAM estimate)
    groundtruth: dict[str, np.ndarray] | None = None
    image_files: dict[str, list[Path]] = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return float(self.meta["fps"])

    @property
    def n_frames(self) -> int:
        return int(self.meta["frames"])

    def image(self, view: str, t: int) -> np.ndarray:
        import cv2

        if view not in self.image_files:
            raise InputError(self.path, f"no images for view {view!r}; views: {list(self.image_files)}")
        f = self.image_files[view][t]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f, "cannot be read as an image")
        return img


def _check(path: Path, name: str, a: np.ndarray, shape: tuple) -> None:
    if a.shape != tuple(shape):
        raise InputError(path, f"'{name}' has shape {a.shape}, expected {tuple(shape)}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise InputError(path, f"'{name}' holds NaN or infinity at {idx}")


def image_name(t: int, ext: str) -> str:
    return f"{t:06d}.{ext}"


def write_meta(folder: Path, meta: dict) -> None:
    """Write capture.json atomically (a half-written file never replaces a good one)."""
    tmp = folder / "capture.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n")
    tmp.replace(folder / "capture.json")


def write_groundtruth(path: Path, gt: dict[str, np.ndarray]) -> None:
    np.savez_compressed(path, **gt)


def load_groundtruth(path: Path, frames: int, sensors: int) -> dict[str, np.ndarray]:
    z = load_npz(path, "file")
    dims = {"T": frames, "S": sensors}
    for name, (shape, required) in GROUNDTRUTH_FIELDS.items():
        if name not in z:
            if required:
                raise InputError(path, f"missing array '{name}'")
            continue
        if shape == (None,):
            if z[name].ndim != 1:
                raise InputError(path, f"'{name}' must be 1-D, got shape {z[name].shape}")
            continue
        _check(path, name, z[name], tuple(dims.get(s, s) for s in shape))
    vis = z["visibility"]
    if vis.size and (vis.min() < 0 or vis.max() > 2):
        raise InputError(path, "'visibility' codes must be 0 (visible), 1 (occluded) or 2 (outside)")
    return z


def load(folder: str | Path) -> Capture:
    """Read and validate the capture in ``folder``."""
    from egovip.rig.headset import Rig
    from egovip.sim.imu import load_imu_npz
    from egovip.tum import read_tum

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "capture folder not found")
    meta_path = folder / "capture.json"
    if not meta_path.exists():
        raise InputError(meta_path, "file not found (not a capture folder?)")
    meta = load_json(meta_path, "capture.json")
    if not isinstance(meta, dict):
        raise InputError(meta_path, "must be a JSON object")
    for key in ("format", "version", "fps", "frames", "rig"):
        if key not in meta:
            raise InputError(meta_path, f"missing field '{key}'")
    if meta["format"] != FORMAT:
        raise InputError(meta_path, f"'format' is {meta['format']!r}, expected {FORMAT!r}")
    if int(meta["version"]) > VERSION:
        raise InputError(meta_path, f"format version {meta['version']} is newer than this egovip "
                         f"reads ({VERSION})")
    frames = int(meta["frames"])
    if frames < 1 or not float(meta["fps"]) > 0:
        raise InputError(meta_path, "'frames' and 'fps' must be positive")
    try:
        rig = Rig.from_dict(meta["rig"])
    except InputError as e:
        raise InputError(meta_path, f"rig: {e.problem}") from None

    imu_file = folder / meta.get("imu", {}).get("file", "imu.npz")
    imu = load_imu_npz(imu_file)
    if len(imu.t) != frames:
        raise InputError(imu_file, f"'t' has {len(imu.t)} samples, capture.json says {frames} frames")
    unknown = [s for s in imu.sites if s not in sk.IMU_SITE_BONE]
    if unknown:
        raise InputError(imu_file, f"unknown IMU site(s) {unknown}; known: {list(sk.IMU_SITE_BONE)}")

    head_file = folder / meta.get("head", {}).get("file", "head.txt")
    traj = read_tum(head_file)
    t_head, T_world_head = traj.t, traj.T_world_head
    if len(t_head) != frames:
        raise InputError(head_file, f"{len(t_head)} poses, capture.json says {frames} frames")

    image_files: dict[str, list[Path]] = {}
    images = meta.get("images", {})
    for view, spec in images.items():
        d = folder / spec.get("folder", view)
        ext = spec.get("ext", "png")
        files = [d / image_name(t, ext) for t in range(frames)]
        missing = [f for f in files if not f.exists()]
        if missing:
            raise InputError(missing[0], f"image missing ({len(missing)} of {frames} frames of view "
                             f"'{view}' are missing)")
        image_files[view] = files

    gt = None
    gt_name = meta.get("groundtruth")
    if gt_name:
        gt = load_groundtruth(folder / gt_name, frames, len(imu.sites))
    return Capture(path=folder, meta=meta, rig=rig, imu=imu, t=t_head, T_world_head=T_world_head,
                   groundtruth=gt, image_files=image_files)
