"""Running the joint detector on stereo views (paper 4.2): ONNX Runtime inference, the right
view through the same network, and back-projection to 3D; ``egovip detect CAPTURE``.

``Detector.from_file(MODEL.onnx)`` loads the network and its model card (``MODEL.json``:
input size, the camera it was trained for, the threshold). ``detect_pair`` runs both views
as one batch of 2: the right image is flipped left-right (``img[:, ::-1]``) so that it looks
like a left-camera image (the rig is mirror symmetric: the right camera is the left one
flipped, :meth:`egovip.rig.fisheye.FisheyeCamera.flipped`); its joints are flipped back
(x = W - 1 - x') and left and right swapped (``skeleton.JOINT13_MIRROR``).

Per view and joint the result has the 2D point in the original view's pixels, the depth
(range from the optical centre, m), the confidence V(p), the visible flag (conf > t_v), and
the 3D point in the headset frame ``p_head = T_head_cam (unproject(px) * depth)``.

``GroundTruthDetector`` produces the same arrays from a synthetic capture's ground truth,
with configurable noise and the true visibility: an oracle for testing the later stages.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_json, load_npz

log = logging.getLogger(__name__)

VIEWS = ("left", "right")
#: The shipped model's file name in ``egovip/weights`` (its card beside it).
DEFAULT_MODEL = "detector_fast.onnx"


def default_model_path() -> Path:
    """The shipped detector ``egovip/weights/detector_fast.onnx``; InputError if absent."""
    path = Path(__file__).resolve().parents[1] / "weights" / DEFAULT_MODEL
    if not path.is_file():
        raise InputError(path, "no shipped detector model; train one (egovip train detector), "
                         "export it (egovip export) and pass it with --model")
    return path


def is_detections_file(path: str | Path) -> bool:
    """Whether ``path`` is a detections file (``egovip detect``) rather than a reconstruction
    result: an .npz holding ``p_head`` and ``detector``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return "p_head" in z.files and "detector" in z.files
    except Exception:
        return False


@dataclass
class StereoDetection:
    """Detections of one stereo frame; view 0 is left, 1 right, joints in skeleton.JOINTS order.

    Attributes:
        px: (2, K, 2) pixels in each original (unflipped) view, OpenCV convention.
        depth: (2, K) range from each camera's optical centre, metres.
        conf: (2, K) confidence V(p).
        visible: (2, K) bool, conf > threshold (always True for a detector without visibility).
        p_head: (2, K, 3) back-projected 3D points in the headset frame, metres.
        latency_ms: wall time of the detection (preprocessing, network, back-projection).
        depth_factor: (2, K) the wearer-scale factors already applied to ``depth``
            (:mod:`egovip.vision.depth_scale`; ones when none was).
    """

    px: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    visible: np.ndarray
    p_head: np.ndarray
    latency_ms: float
    depth_factor: np.ndarray | None = None


@dataclass
class Detections:
    """Detections of a whole capture (``egovip detect``): the :class:`StereoDetection` arrays
    stacked over T frames, plus ``latency_ms`` (T,) and the ``detector`` name."""

    px: np.ndarray  # (T, 2, K, 2)
    depth: np.ndarray  # (T, 2, K)
    conf: np.ndarray  # (T, 2, K)
    visible: np.ndarray  # (T, 2, K) bool
    p_head: np.ndarray  # (T, 2, K, 3)
    latency_ms: np.ndarray  # (T,)
    detector: str
    depth_factor: np.ndarray | None = None  # (T, 2, K) wearer-scale factors applied; None: ones

    @property
    def n_frames(self) -> int:
        return int(self.px.shape[0])

    def frame(self, t: int) -> StereoDetection:
        return StereoDetection(self.px[t], self.depth[t], self.conf[t], self.visible[t],
                               self.p_head[t], float(self.latency_ms[t]),
                               None if self.depth_factor is None else self.depth_factor[t])

    @classmethod
    def stack(cls, frames: list[StereoDetection], detector: str) -> Detections:
        K = sk.K
        if not frames:
            return cls(np.zeros((0, 2, K, 2)), np.zeros((0, 2, K)), np.zeros((0, 2, K)),
                       np.zeros((0, 2, K), bool), np.zeros((0, 2, K, 3)), np.zeros(0), detector)
        return cls(
            px=np.stack([f.px for f in frames]), depth=np.stack([f.depth for f in frames]),
            conf=np.stack([f.conf for f in frames]), visible=np.stack([f.visible for f in frames]),
            p_head=np.stack([f.p_head for f in frames]),
            latency_ms=np.array([f.latency_ms for f in frames], dtype=float), detector=detector,
            depth_factor=np.stack([np.ones((2, K)) if f.depth_factor is None else f.depth_factor
                                   for f in frames]))


DETECTION_SHAPES = {"px": (2, sk.K, 2), "depth": (2, sk.K), "conf": (2, sk.K),
                    "visible": (2, sk.K), "p_head": (2, sk.K, 3)}


def save_detections(path: str | Path, det: Detections) -> Path:
    """Write ``DET.npz``: px, depth, conf, visible, p_head, latency_ms, detector (a string)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise InputError(path, "a detections file must end in .npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez_compressed(tmp, px=det.px.astype(np.float32), depth=det.depth.astype(np.float32),
                        conf=det.conf.astype(np.float32), visible=det.visible.astype(bool),
                        p_head=det.p_head.astype(np.float32),
                        latency_ms=det.latency_ms.astype(np.float32),
                        depth_factor=(np.ones(det.depth.shape, np.float32)
                                      if det.depth_factor is None
                                      else det.depth_factor.astype(np.float32)),
                        detector=np.array(det.detector))
    tmp.replace(path)
    return path


def load_detections(path: str | Path) -> Detections:
    """Read and validate a detections file; InputError naming the file and the array."""
    path = Path(path)
    arrays = load_npz(path, "detections file")
    for k in (*DETECTION_SHAPES, "latency_ms", "detector"):
        if k not in arrays:
            raise InputError(path, f"missing array '{k}' (not a detections file?)")
    T = arrays["px"].shape[0] if arrays["px"].ndim else -1
    for k, shape in (*DETECTION_SHAPES.items(), ("latency_ms", ())):
        if arrays[k].shape != (T, *shape):
            raise InputError(path, f"'{k}' has shape {arrays[k].shape}, expected {(T, *shape)}")
        if k != "visible" and not np.all(np.isfinite(arrays[k])):
            raise InputError(path, f"'{k}' holds NaN or infinity")
    factor = None  # optional: files written before the wearer-scale correction lack it
    if "depth_factor" in arrays:
        factor = arrays["depth_factor"].astype(float)
        if factor.shape != (T, 2, sk.K) or not np.all(np.isfinite(factor) & (factor > 0)):
            raise InputError(path, f"'depth_factor' must be positive finite numbers of shape "
                             f"{(T, 2, sk.K)}, got {factor.shape}")
    return Detections(
        px=arrays["px"].astype(float), depth=arrays["depth"].astype(float),
        conf=arrays["conf"].astype(float), visible=arrays["visible"].astype(bool),
        p_head=arrays["p_head"].astype(float), latency_ms=arrays["latency_ms"].astype(float),
        detector=str(arrays["detector"]), depth_factor=factor)


def back_project(px: np.ndarray, depth: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """(p_cam, p_head) (..., 3) of pixels (..., 2) at ranges (...): ``unproject(px) * d``,
    then ``T_head_cam``."""
    p_cam = camera.unproject(px) * np.asarray(depth)[..., None]
    T = camera.T_head_cam
    return p_cam, p_cam @ T[:3, :3].T + T[:3, 3]


def _check_image(img, camera, what: str) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
        shape = getattr(img, "shape", None)
        raise InputError(what, f"must be an (H, W, 3) RGB image, got shape {shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise InputError(what, f"is {img.shape[1]}x{img.shape[0]} pixels, camera "
                         f"{camera.name!r} has {camera.width}x{camera.height}")
    if img.dtype != np.uint8:
        raise InputError(what, f"must be uint8, got {img.dtype}")
    return img


class FrameDetector(Protocol):
    """Anything :func:`detect_capture` can run: a name and a per-frame detection."""

    name: str

    def detect_frame(self, capture, t: int) -> StereoDetection: ...


class Detector:
    """The ONNX joint detector. Build it with :meth:`from_file`."""

    def __init__(self, session, card: dict, name: str, threshold: float | None = None):
        from egovip.rig.fisheye import FisheyeCamera

        self.session = session
        self.card = card
        self.name = name
        self.input_size = int(card["input"]["size"])
        self.variant = card.get("variant", "ours")
        self.threshold = float(card.get("conf_threshold", 0.05) if threshold is None else threshold)
        self.train_camera = FisheyeCamera.from_dict(card["camera"], f"{name} model card", "camera")
        self.depth_scale = None
        """The wearer-scale correction of the card (egovip.vision.depth_scale), or None."""
        if card.get("depth_scale") is not None:
            from egovip.vision.depth_scale import DepthScale

            self.depth_scale = DepthScale.from_dict(card["depth_scale"], f"{name} model card")
        self._checked: set[int] = set()

    @classmethod
    def from_file(cls, path: str | Path, threads: int = 2, threshold: float | None = None
                  ) -> Detector:
        """Load ``MODEL.onnx`` and its card ``MODEL.json`` with ONNX Runtime on ``threads``
        CPU threads."""
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise InputError(path, "detector model (.onnx) not found")
        cpath = path.with_suffix(".json")
        card = load_json(cpath, "model card (written beside the .onnx by egovip export)")
        if not isinstance(card, dict):
            raise InputError(cpath, "the model card must be a JSON object")
        for key in ("input", "camera"):
            if key not in card:
                raise InputError(cpath, f"missing field '{key}'")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise InputError(path, f"not a loadable ONNX model ({type(e).__name__})") from None
        shape = session.get_inputs()[0].shape
        m = card["input"].get("size")
        if not isinstance(m, int) or shape[-1] != m or shape[-2] != m:
            raise InputError(cpath, f"input.size {m!r} does not match the model's input {shape}")
        det = cls(session, card, card.get("name", path.stem), threshold)
        det.run(np.zeros((2, 3, m, m), np.float32))  # warm-up: the first run allocates
        return det

    def run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The network on a batch (B, 3, m, m) of normalised images: px (B, K, 2) in input
        pixels, conf (B, K), depth (B, K)."""
        px, conf, depth = self.session.run(["px", "conf", "depth"], {"image": images})[:3]
        return px, conf, depth

    def _warn_camera(self, camera, flip: bool) -> None:
        if id(camera) in self._checked:
            return
        self._checked.add(id(camera))
        cam = camera.flipped() if flip else camera
        ref = self.train_camera
        same = (cam.width == ref.width and cam.height == ref.height
                and np.allclose(cam.K, ref.K, atol=0.5) and np.allclose(cam.D, ref.D, atol=1e-3))
        if not same:
            log.warning("camera %r%s differs from the camera detector %s was trained for; "
                        "accuracy may suffer", camera.name, " (flipped)" if flip else "", self.name)

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (3, m, m) float32 network input."""
        import cv2

        from egovip.vision.data import normalise_image

        if rgb.shape[0] != self.input_size or rgb.shape[1] != self.input_size:
            rgb = cv2.resize(rgb, (self.input_size, self.input_size), interpolation=cv2.INTER_AREA)
        return normalise_image(rgb)

    def detect_pair(self, left_rgb: np.ndarray, right_rgb: np.ndarray, cam_left, cam_right,
                    wearer_height: float | None = None) -> StereoDetection:
        """Detect the joints in a stereo pair of uint8 RGB images (H, W, 3), one batch of 2.

        ``wearer_height``: the stature cue (m, :class:`egovip.vision.depth_scale.WearerHeight`);
        with it, and a ``depth_scale`` in the model card, the ranges get the wearer-scale
        correction (recorded in ``depth_factor``)."""
        from egovip.vision.data import resize_pixels

        t0 = time.perf_counter()
        _check_image(left_rgb, cam_left, "left image")
        _check_image(right_rgb, cam_right, "right image")
        if cam_left.width != cam_left.height or cam_right.width != cam_right.height:
            raise InputError("camera", "the detector needs square images")
        self._warn_camera(cam_left, False)
        self._warn_camera(cam_right, True)
        batch = np.stack([self.preprocess(left_rgb),
                          self.preprocess(np.ascontiguousarray(right_rgb[:, ::-1]))])
        px_in, conf, depth = self.run(batch)
        factor = np.ones((2, sk.K))
        if self.depth_scale is not None and wearer_height is not None:
            for v in range(2):  # network (left-camera) order, each view with its own tips
                factor[v] = self.depth_scale.factor(wearer_height, conf[v] > self.threshold)
        depth = depth * factor
        px = np.empty((2, sk.K, 2))
        for v, cam in enumerate((cam_left, cam_right)):
            px[v] = resize_pixels(px_in[v], self.input_size, cam.width)
        # The right view: flip the x back, then swap left and right joints.
        px[1, :, 0] = cam_right.width - 1 - px[1, :, 0]
        perm = sk.JOINT13_MIRROR
        px[1], conf[1], depth[1] = px[1][perm], conf[1][perm], depth[1][perm]
        factor[1] = factor[1][perm]
        conf, depth = conf.astype(float), depth.astype(float)
        if self.variant == "hg3d":
            visible = np.ones((2, sk.K), bool)
        else:
            visible = conf > self.threshold
        p_head = np.stack([back_project(px[v], depth[v], cam)[1]
                           for v, cam in enumerate((cam_left, cam_right))])
        return StereoDetection(px=px, depth=depth, conf=conf, visible=visible, p_head=p_head,
                               latency_ms=(time.perf_counter() - t0) * 1e3, depth_factor=factor)

    def detect_frame(self, capture, t: int, wearer_height: float | None = None
                     ) -> StereoDetection:
        """Frame t of a capture (its images are BGR on disk)."""
        imgs = [np.ascontiguousarray(capture.image(v, t)[..., ::-1]) for v in VIEWS]
        return self.detect_pair(imgs[0], imgs[1], capture.rig.camera("left"),
                                capture.rig.camera("right"), wearer_height)


@dataclass(frozen=True)
class GroundTruthNoise:
    """Noise of :class:`GroundTruthDetector`."""

    px_sigma: float = 0.0
    """Gaussian pixel noise (pixels, each axis)."""
    depth_sigma_m: float = 0.0
    """Gaussian range noise (m)."""
    depth_sigma_rel: float = 0.0
    """Gaussian range noise proportional to the range (fraction)."""
    miss_prob: float = 0.0
    """Probability that a visible joint is reported invisible."""
    seed: int = 0


class GroundTruthDetector:
    """A detector twin that reads a synthetic capture's ground truth (``px``, ``depth``,
    ``visibility`` of groundtruth.npz): the true visibility (code 0 = visible), optionally
    noisy pixels and ranges, and the 3D points back-projected from them. Joints outside the
    field of view get their (noisy) true pixel and range too, as a network would give some
    point; they are never visible."""

    def __init__(self, noise: GroundTruthNoise | None = None, name: str = "groundtruth"):
        self.noise = noise or GroundTruthNoise()
        self.name = name

    def detect_frame(self, capture, t: int) -> StereoDetection:
        t0 = time.perf_counter()
        gt = capture.groundtruth
        if gt is None or "px" not in gt or "depth" not in gt:
            raise InputError(capture.path, "the ground-truth detector needs groundtruth.npz with "
                             "'px' and 'depth' (a synthetic capture)")
        n = self.noise
        rng = np.random.default_rng([n.seed, int(t)])
        px = gt["px"][t].astype(float) + rng.normal(0.0, 1.0, (2, sk.K, 2)) * n.px_sigma
        d_true = gt["depth"][t].astype(float)
        depth = d_true + rng.normal(0.0, 1.0, (2, sk.K)) * (n.depth_sigma_m
                                                              + n.depth_sigma_rel * d_true)
        visible = (gt["visibility"][t] == 0) & (rng.uniform(size=(2, sk.K)) >= n.miss_prob)
        cams = (capture.rig.camera("left"), capture.rig.camera("right"))
        p_head = np.stack([back_project(px[v], depth[v], cam)[1] for v, cam in enumerate(cams)])
        return StereoDetection(px=px, depth=depth, conf=visible.astype(float), visible=visible,
                               p_head=p_head, latency_ms=(time.perf_counter() - t0) * 1e3)


def detect_capture(capture, detector: FrameDetector, progress: bool = True,
                   floor_z: float | None = 0.0) -> Detections:
    """Run ``detector`` on every frame of ``capture`` (``egovip detect``). A detector with a
    wearer-scale correction (``depth_scale`` in its card) gets, at each frame, the online
    stature cue from the capture's VSLAM headset heights over the floor at ``floor_z`` so far
    (as the Reconstructor computes it); ``floor_z`` None switches the correction off."""
    from tqdm import tqdm

    scale = getattr(detector, "depth_scale", None)
    heights: list = [None] * capture.n_frames
    if scale is not None and floor_z is not None:
        from egovip.vision.depth_scale import WearerHeight

        heights = WearerHeight(scale.wearer).series(
            np.asarray(capture.T_world_head)[:, 2, 3] - floor_z)
    frames = []
    for t in tqdm(range(capture.n_frames), desc=f"detect {detector.name}", unit="frame",
                  disable=not progress, leave=False):
        frames.append(detector.detect_frame(capture, t, heights[t]) if scale is not None
                      else detector.detect_frame(capture, t))
    return Detections.stack(frames, detector.name)
