"""Detector training data: a torch Dataset over ``DIR/detector/<split>/*/labels.npz``
(written by ``egovip dataset``, see egovip.sim.dataset) with label-exact augmentation.

Every sample is a left-camera sample: the dataset stores the right view flipped left-right
with mirrored labels (paper 4.2: one network for both views).

Augmentation keeps the labels exact:

* photometric (brightness, contrast, saturation, per-channel gain, gamma, Gaussian noise,
  Gaussian blur): labels unchanged;
* a rotation by a small angle about the principal point. The camera (OpenCV fisheye with
  fx = fy and no skew) is radially symmetric about its principal point, so rotating the
  image about (cx, cy) is exactly the image of the same camera rolled about its optical axis
  (the glasses sitting slightly rolled on the face): pixels rotate with the image, ranges and
  visibility codes are unchanged (the FoV circle, inscribed in the image, maps onto itself;
  the black outside of it stays black). It is switched off for a camera without that
  symmetry.

No horizontal flip: a flipped left image is the *right* camera's image of the mirrored body
(:meth:`egovip.rig.fisheye.FisheyeCamera.flipped`), not a left-camera sample. The
camera sits 14 cm to the other side and is toed out the other way, so the body's centre line
lands on the other half of the image (the neck of a standing body at x = 88 px in the left
view and x = 231 px in a flipped one). The correct left-camera samples of mirrored bodies
come from the dataset's mirrored motions (``__m`` jobs) instead.

The network input is ``normalise_image``: RGB, float32, (value / 255 - 0.5) / 0.25, NCHW,
resized to ``input_size`` (cv2.INTER_AREA) when the images are larger.

Augmentation randomness is a pure function of (seed, epoch, sample index), so a run is
reproducible whatever the number of loader workers, and a resumed run sees the same samples.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from egovip import skeleton as sk
from egovip.errors import InputError, load_json

log = logging.getLogger(__name__)

MEAN, STD = 0.5, 0.25
LABEL_FIELDS = ("image", "px", "depth", "inv_depth", "code")


def normalise_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32 network input: (rgb / 255 - 0.5) / 0.25."""
    x = rgb.astype(np.float32) * (1.0 / 255.0)
    return np.ascontiguousarray(((x - MEAN) / STD).transpose(2, 0, 1))


def resize_pixels(px: np.ndarray, size_from: float, size_to: float) -> np.ndarray:
    """Pixel coordinates (OpenCV convention) of an image resized from ``size_from`` to
    ``size_to`` pixels (pixel edges map to pixel edges)."""
    return (np.asarray(px, dtype=float) + 0.5) * (size_to / size_from) - 0.5


@dataclass(frozen=True)
class AugmentConfig:
    """Label-exact augmentation of detector samples (see the module docstring)."""

    enabled: bool = True
    brightness: float = 0.3
    """Multiplicative brightness in [1 - b, 1 + b]."""
    contrast: float = 0.3
    """Contrast about the mean in [1 - c, 1 + c]."""
    saturation: float = 0.3
    """Blend with the grey image in [1 - s, 1 + s]."""
    channel_gain: float = 0.1
    """Independent gain per colour channel in [1 - g, 1 + g] (white balance)."""
    gamma: float = 0.2
    """Gamma in [1 - g, 1 + g]."""
    noise_std: float = 0.03
    """Largest standard deviation of additive Gaussian noise (intensity in 0..1)."""
    blur_prob: float = 0.3
    blur_sigma: float = 1.2
    """Largest sigma (pixels) of the Gaussian blur applied with ``blur_prob``."""
    rotate_deg: float = 10.0
    """Largest roll about the principal point (degrees)."""


def rotation_about(cx: float, cy: float, angle_deg: float) -> np.ndarray:
    """The 2x3 affine map of OpenCV pixels rotating the image by ``angle_deg`` (counter-
    clockwise as seen on screen) about (cx, cy), as ``cv2.getRotationMatrix2D``."""
    import cv2

    return cv2.getRotationMatrix2D((float(cx), float(cy)), float(angle_deg), 1.0)


def photometric(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Colour jitter, gamma, blur and noise of a uint8 RGB image (labels unchanged)."""
    import cv2

    x = rgb.astype(np.float32) * (1.0 / 255.0)
    x = x * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    x = x * rng.uniform(1 - cfg.channel_gain, 1 + cfg.channel_gain, size=3).astype(np.float32)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    mean = x.mean()
    x = mean + (x - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    x = np.clip(x, 0.0, 1.0) ** rng.uniform(1 - cfg.gamma, 1 + cfg.gamma)
    if cfg.blur_sigma > 0 and rng.uniform() < cfg.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, cfg.blur_sigma))
    if cfg.noise_std > 0:
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(
            rng.uniform(0, cfg.noise_std))
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot be read as an image")
    return np.ascontiguousarray(img[..., ::-1])


def load_split_labels(root: Path, split: str) -> dict[str, np.ndarray]:
    """All labels of one split: ``path`` (N,) image files plus px, depth, inv_depth, code,
    and ``frame`` (each image's frame in its sequence) when every labels file has it."""
    folder = root / "detector" / split
    files = sorted(p for p in folder.glob("*/labels.npz") if not p.parent.name.endswith(".partial"))
    rows: dict[str, list] = {k: [] for k in ("path", *LABEL_FIELDS[1:], "frame")}
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                missing = [k for k in LABEL_FIELDS if k not in z.files]
                if missing:
                    raise InputError(f, f"missing array(s) {missing}")
                n = len(z["image"])
                for k, shape in (("px", (n, sk.K, 2)), ("depth", (n, sk.K)),
                                 ("inv_depth", (n, sk.K)), ("code", (n, sk.K))):
                    if z[k].shape != shape:
                        raise InputError(f, f"'{k}' has shape {z[k].shape}, expected {shape}")
                rows["path"] += [str(f.parent / name) for name in z["image"]]
                for k in LABEL_FIELDS[1:]:
                    rows[k].append(z[k])
                # optional: the sequence frame of each image (the stature cue needs it)
                rows["frame"].append(z["frame"] if "frame" in z.files and z["frame"].shape == (n,)
                                     else None)
        except InputError:
            raise
        except Exception as e:
            raise InputError(f, f"not a readable labels file ({type(e).__name__}: {e})") from None
    if not rows["path"]:
        return {"path": np.array([], dtype=str), "px": np.zeros((0, sk.K, 2)),
                "depth": np.zeros((0, sk.K)), "inv_depth": np.zeros((0, sk.K)),
                "code": np.zeros((0, sk.K), np.int8)}
    out = {"path": np.array(rows["path"])}
    for k in LABEL_FIELDS[1:]:
        out[k] = np.concatenate(rows[k])
    if all(f is not None for f in rows["frame"]):
        out["frame"] = np.concatenate(rows["frame"]).astype(int)
    if out["code"].min() < 0 or out["code"].max() > 2:
        raise InputError(folder, "visibility codes must be 0, 1 or 2")
    return out


def dataset_camera(root: Path):
    """The left camera of a training set (``DIR/dataset.json``'s rig)."""
    from egovip.rig.headset import Rig

    manifest = root / "dataset.json"
    if not manifest.is_file():
        raise InputError(manifest, "file not found (not an egovip dataset folder?)")
    meta = load_json(manifest, "dataset manifest")
    if not isinstance(meta, dict) or "rig" not in meta:
        raise InputError(manifest, "missing field 'rig'")
    try:
        return Rig.from_dict(meta["rig"], source=str(manifest)).camera("left")
    except ValueError as e:
        raise InputError(manifest, str(e)) from None


def data_roots(data: str | Path | Sequence[str | Path]) -> list[Path]:
    """The dataset folders of a ``--data`` value: one folder or a list of them."""
    roots = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
    if not roots:
        raise InputError("--data", "no dataset folder given")
    return roots


def _camera_key(cam) -> tuple:
    return (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.skew,
            tuple(np.round(np.asarray(cam.D, float), 12)))


def _concat_labels(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The labels of several folders' splits as one (``frame`` only when all have it)."""
    if len(parts) == 1:
        return parts[0]
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("path", *LABEL_FIELDS[1:])}
    if all("frame" in p for p in parts):
        out["frame"] = np.concatenate([p["frame"] for p in parts])
    return out


class DetectorDataset(Dataset):
    """Samples of one split: ``image`` (3, m, m) float32 normalised, ``p`` (K, 2) normalised
    DSNT coordinates of the labels (NaN where a joint has no pixel), ``inv_depth`` (K,),
    ``depth`` (K,) metres, ``code`` (K,) int64 visibility codes, ``index``.

    ``root`` is one ``egovip dataset`` folder or several (their splits are joined; their rigs'
    left cameras must be the same, e.g. a set and the extra bodies of ``--first-body``)."""

    def __init__(self, root: str | Path | Sequence[str | Path], split: str, input_size: int,
                 augment: AugmentConfig | None = None, seed: int = 0):
        self.roots = data_roots(root)
        for r in self.roots:
            if not r.is_dir():
                raise InputError(r, "dataset folder not found")
        self.root = self.roots[0]
        self.split = split
        self.input_size = int(input_size)
        self.augment = augment or AugmentConfig(enabled=False)
        self.seed = int(seed)
        self.epoch = 0
        self.camera = dataset_camera(self.root)
        for r in self.roots[1:]:
            if _camera_key(dataset_camera(r)) != _camera_key(self.camera):
                raise InputError(r / "dataset.json", f"its camera differs from {self.root}'s: "
                                 "one detector set needs one camera model")
        parts = [load_split_labels(r, split) for r in self.roots]
        self.counts = [len(part["path"]) for part in parts]
        """Images of the split in each folder, in ``roots`` order."""
        self.labels = _concat_labels(parts)
        self.image_size = self.camera.width
        if self.camera.width != self.camera.height:
            raise InputError(self.root / "dataset.json",
                             f"the detector needs square images, the camera has "
                             f"{self.camera.width}x{self.camera.height}")
        cam = self.camera
        self.rotation_ok = abs(cam.fx - cam.fy) < 1e-9 * cam.fx and abs(cam.skew) < 1e-12
        if self.augment.enabled and self.augment.rotate_deg > 0 and not self.rotation_ok:
            log.warning("%s: fx != fy or skew != 0, rotation augmentation is off", self.root)

    def __len__(self) -> int:
        return len(self.labels["path"])

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _load(self, i: int, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        rgb = read_rgb(Path(self.labels["path"][i]))
        S = self.image_size
        if rgb.shape[:2] != (S, S):
            raise InputError(self.labels["path"][i], f"image is {rgb.shape[1]}x{rgb.shape[0]}, "
                             f"the dataset camera is {S}x{S}")
        px = self.labels["px"][i].astype(float)
        if rng is not None:
            aug = self.augment
            if aug.rotate_deg > 0 and self.rotation_ok:
                angle = rng.uniform(-aug.rotate_deg, aug.rotate_deg)
                A = rotation_about(self.camera.cx, self.camera.cy, angle)
                rgb = cv2.warpAffine(rgb, A, (S, S), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
                px = px @ A[:, :2].T + A[:, 2]
            rgb = photometric(rgb, rng, aug)
        if S != self.input_size:
            rgb = cv2.resize(rgb, (self.input_size, self.input_size), interpolation=cv2.INTER_AREA)
            px = resize_pixels(px, S, self.input_size)
        return rgb, px

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = (np.random.default_rng([self.seed, self.epoch, int(i)])
               if self.augment.enabled else None)
        rgb, px = self._load(int(i), rng)
        p = (px + 0.5) * (2.0 / self.input_size) - 1.0
        return {
            "image": torch.from_numpy(normalise_image(rgb)),
            "p": torch.from_numpy(p.astype(np.float32)),
            "inv_depth": torch.from_numpy(self.labels["inv_depth"][i].astype(np.float32)),
            "depth": torch.from_numpy(self.labels["depth"][i].astype(np.float32)),
            "code": torch.from_numpy(self.labels["code"][i].astype(np.int64)),
            "index": torch.tensor(int(i)),
        }


def leg_oversampling_weights(code: np.ndarray, factor: float) -> np.ndarray:
    """Per-image sampling weights: ``factor`` for images where a knee or ankle is visible, 1
    for the others. In the Bandai training set a leg joint is visible in 22 % of the images
    and each leg joint in only 5-10 %: with uniform sampling the network learns to call the
    legs invisible always (held-out recall 0 after one epoch), so they are drawn more often."""
    legs = [sk.J[j] for j in sk.LEG_JOINTS]
    has_leg = (np.asarray(code)[:, legs] == 0).any(axis=1)
    return np.where(has_leg, float(factor), 1.0)


class EpochSampler(Sampler[int]):
    """Indices of one epoch: a permutation seeded by (seed, epoch) (or 0..n-1 without
    shuffling; or, with per-sample ``weights``, n draws with replacement in proportion to
    them), sharded over ``world`` ranks as ``DistributedSampler`` does (padded to a
    multiple of ``world`` by wrapping around, rank r takes every world-th index from r), and
    starting at batch ``start_batch`` of this rank's shard, so a resumed run continues
    exactly where it stopped."""

    def __init__(self, n: int, batch_size: int, seed: int = 0, shuffle: bool = True,
                 rank: int = 0, world: int = 1, drop_last: bool = True,
                 weights: np.ndarray | None = None):
        self.n, self.batch_size, self.seed, self.shuffle = n, batch_size, seed, shuffle
        self.rank, self.world, self.drop_last = rank, world, drop_last
        self.epoch, self.start_batch = 0, 0
        self.p = None
        if weights is not None:
            w = np.asarray(weights, dtype=float)
            if w.shape != (n,) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
                raise InputError("sampler weights", f"need {n} finite non-negative weights "
                                 f"with a positive sum, got shape {w.shape}")
            self.p = w / w.sum()

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def shard(self) -> np.ndarray:
        if self.p is not None:  # weighted: n draws with replacement, seeded like the shuffle
            order = np.random.default_rng([self.seed, self.epoch]).choice(self.n, self.n, p=self.p)
        elif self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        else:
            order = np.arange(self.n)
        total = math.ceil(self.n / self.world) * self.world
        order = np.resize(order, total) if total > self.n else order
        mine = order[self.rank::self.world]
        if self.drop_last:
            mine = mine[: len(mine) // self.batch_size * self.batch_size]
        return mine

    def batches_per_epoch(self) -> int:
        n = len(self.shard())
        return n // self.batch_size if self.drop_last else math.ceil(n / self.batch_size)

    def __iter__(self):
        return iter(self.shard()[self.start_batch * self.batch_size:].tolist())

    def __len__(self) -> int:
        return max(len(self.shard()) - self.start_batch * self.batch_size, 0)


def make_loader(dataset: DetectorDataset, sampler: EpochSampler, workers: int = 1
                ) -> torch.utils.data.DataLoader:
    """A DataLoader over ``sampler``'s indices with ``workers`` processes."""
    return torch.utils.data.DataLoader(
        dataset, batch_size=sampler.batch_size, sampler=sampler, num_workers=workers,
        drop_last=sampler.drop_last, persistent_workers=False,
        worker_init_fn=_worker_init if workers > 0 else None,
    )


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(1)
