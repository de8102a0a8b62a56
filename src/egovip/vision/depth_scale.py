"""Wearer-scale depth correction of the joint detector (egovip addition; docs/detector.md).

From one downward fisheye view the absolute size of the body is ambiguous: a taller body
seen from its own, higher, eyes looks almost the same as a shorter one. The detector's ranges
therefore regress to the mean training body. Measured with the shipped ``detector_fast`` on
the held-out test split of ``build/ds_bandai``: per sequence (one body) the mean relative
range error has a standard deviation of 5.7 %, and it correlates -0.85 with the headset's
height over the floor; that per-body bias is most of the 2.9 cm range error.

The headset height is known at run time (the VSLAM trajectory over the floor), so the
correction conditions on it. ``H`` is the ``quantile`` (0.9) of the headset height over the
frames so far (:class:`WearerHeight`: a running quantile over a window, nothing before
``min_frames``; the same cue as the multi-view step's stature rule, ``egovip.pipeline``).
Per joint j, in the network's (left-camera) joint order, the log ratio of predicted to true
range is modelled as linear in H::

    log(d_pred / d_true) = a_j + b_j H        d_corrected = d_pred exp(-(a_j + b_j H))

fitted by least squares over the true positives (joints visible and reported visible) of a
training split (:func:`fit_depth_scale`; ``egovip train depth-scale``; joints with fewer than
``min_samples`` share the pooled fit). The coefficients live in the detector's model card
(``depth_scale``), so they always belong to the weights they were measured on.

**The tip term** (egovip addition, 2026-12-19). A limb joint whose next joint down the limb
(``TIP_OF``: shoulder -> elbow, elbow -> wrist, hip -> knee, knee -> ankle) is not reported
in the same view sits at the image's edge or behind the body, and the network puts it too
far: on the validation captures an elbow seen without its wrist was 6.7 % too far against
2.8 % too close with it (comparison clips: 9.2 % against 1.8 % too far). So each such joint
gets one more coefficient, ``c_j``, on the indicator ``m_j`` (1 when its tip is not
reported in that view)::

    log(d_pred / d_true) = a_j + b_j H + c_j m_j

fitted with the others where both states have ``min_samples / 4`` true positives
(``c_j = 0`` otherwise, and in cards written before the term).
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError

log = logging.getLogger(__name__)

#: The next joint down the limb of each joint (skeleton.JOINTS order; -1: none): the joint
#: whose absence in a view gives the tip term ``c_j`` (module docstring).
TIP_OF = np.array([sk.J.get({"l_shoulder": "l_elbow", "r_shoulder": "r_elbow",
                             "l_elbow": "l_wrist", "r_elbow": "r_wrist", "l_hip": "l_knee",
                             "r_hip": "r_knee", "l_knee": "l_ankle", "r_knee": "r_ankle"}
                            .get(n, ""), -1) for n in sk.JOINTS])


def tip_missing(reported: np.ndarray) -> np.ndarray:
    """``m`` (..., K) bool: joint j has a tip (``TIP_OF``) and the tip is not reported, from
    the per-view reported flags ``reported`` (..., K) in the same joint order."""
    reported = np.asarray(reported, bool)
    has = TIP_OF >= 0
    out = np.zeros(reported.shape, bool)
    out[..., has] = ~reported[..., TIP_OF[has]]
    return out


@dataclass(frozen=True)
class WearerHeightConfig:
    """The stature cue: a running quantile of the headset height over the floor."""

    quantile: float = 0.9
    window: int = 1800
    """Frames kept (60 s at 30 fps)."""
    min_frames: int = 1
    """Frames of headset height before the cue is given. Chosen on the validation split of
    ``build/ds_bandai`` with the shipped detector: 1, 5, 15, 30 frames give 3.11, 3.14, 3.20,
    3.30 cm (visible 3D error; 3.81 without the correction): a standing wearer's first
    frame is already a good cue, and the quantile only improves on it."""

    def __post_init__(self) -> None:
        if not 0.0 < self.quantile <= 1.0:
            raise InputError("wearer height config", f"quantile must be in (0, 1], got "
                             f"{self.quantile}")
        if self.window < 1 or self.min_frames < 1:
            raise InputError("wearer height config", "window and min_frames must be positive")


class RunningQuantile:
    """The ``q`` quantile of the last ``window`` values pushed, as ``np.quantile``'s default
    (linear) method gives it, kept in a sorted list: ``push`` is a bisection and a list insert
    (and one removal once the window is full), ``value`` two lookups, instead of a partition of
    the whole window every frame (tested equal to ``np.quantile``)."""

    def __init__(self, q: float, window: int):
        if not 0.0 <= q <= 1.0 or window < 1:
            raise InputError("running quantile", f"needs 0 <= q <= 1 and window >= 1, got "
                             f"q={q}, window={window}")
        self.q, self.window = float(q), int(window)
        self.reset()

    def reset(self) -> None:
        self._fifo: deque = deque()
        self._sorted: list[float] = []

    def __len__(self) -> int:
        return len(self._fifo)

    def push(self, x: float) -> None:
        x = float(x)
        if not math.isfinite(x):  # a NaN would break the sorted order
            raise InputError("running quantile", f"values must be finite, got {x}")
        self._fifo.append(x)
        bisect.insort(self._sorted, x)
        if len(self._fifo) > self.window:
            old = self._fifo.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]

    def value(self) -> float:
        """The quantile (NaN while empty)."""
        n = len(self._sorted)
        if n == 0:
            return math.nan
        pos = self.q * (n - 1)
        lo = min(int(math.floor(pos)), n - 1)
        hi = min(lo + 1, n - 1)
        a, b, t = self._sorted[lo], self._sorted[hi], pos - lo
        return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t  # numpy's _lerp


class WearerHeight:
    """Online stature cue: ``step(head_height_m)`` adds one frame's headset height over the
    floor and returns the running quantile (None before ``min_frames`` frames)."""

    def __init__(self, config: WearerHeightConfig | None = None):
        self.config = config or WearerHeightConfig()
        self.reset()

    def reset(self) -> None:
        self._heights = RunningQuantile(self.config.quantile, self.config.window)

    def __len__(self) -> int:
        return len(self._heights)

    @property
    def value(self) -> float | None:
        if len(self._heights) < self.config.min_frames:
            return None
        return self._heights.value()

    def step(self, head_height_m: float) -> float | None:
        h = float(head_height_m)
        if np.isfinite(h):
            self._heights.push(h)
        return self.value

    def series(self, head_heights_m: np.ndarray) -> list[float | None]:
        """``reset()``, then ``step`` over a whole sequence: the online value at each frame."""
        self.reset()
        return [self.step(h) for h in np.asarray(head_heights_m, float)]


@dataclass
class DepthScale:
    """Per-joint coefficients of ``log(d_pred / d_true) = a_j + b_j H`` (module docstring),
    joints in skeleton.JOINTS order as the network outputs them (left-camera samples)."""

    intercept: np.ndarray
    slope: np.ndarray
    wearer: WearerHeightConfig = field(default_factory=WearerHeightConfig)
    fit: dict = field(default_factory=dict)
    """How it was fitted: data, split, images, samples per joint, residuals."""
    tip: np.ndarray | None = None
    """The tip coefficients ``c_j`` (K,) (module docstring); None: zeros."""

    def __post_init__(self) -> None:
        self.intercept = np.asarray(self.intercept, float)
        self.slope = np.asarray(self.slope, float)
        self.tip = np.zeros(sk.K) if self.tip is None else np.asarray(self.tip, float)
        for name in ("intercept", "slope", "tip"):
            a = getattr(self, name)
            if a.shape != (sk.K,) or not np.all(np.isfinite(a)):
                raise InputError("depth scale", f"'{name}' must be {sk.K} finite numbers, got "
                                 f"shape {a.shape}")

    def factor(self, wearer_height_m: float | None,
               reported: np.ndarray | None = None) -> np.ndarray:
        """(K,) multipliers of the network's ranges for a wearer of this headset height (ones
        when the height is not known yet). ``reported`` (K,) bool, the joints the network
        reports in this view (its own joint order), adds the tip term; None leaves it out."""
        if wearer_height_m is None or not np.isfinite(wearer_height_m):
            return np.ones(sk.K)
        log_ratio = self.intercept + self.slope * float(wearer_height_m)
        if reported is not None:
            log_ratio = log_ratio + self.tip * tip_missing(reported)
        return np.exp(-log_ratio)

    def to_dict(self) -> dict:
        return {"model": "log(d_pred / d_true) = intercept + slope * H + tip * (tip joint "
                         "not reported)",
                "joints": list(sk.JOINTS), "intercept": self.intercept.round(6).tolist(),
                "slope": self.slope.round(6).tolist(), "tip": self.tip.round(6).tolist(),
                "tip_joints": [sk.JOINTS[t] if t >= 0 else None for t in TIP_OF],
                "wearer_height": dataclasses.asdict(self.wearer), "fit": self.fit}

    @classmethod
    def from_dict(cls, d: dict, source: str = "depth scale") -> DepthScale:
        if not isinstance(d, dict):
            raise InputError(source, "'depth_scale' must be a JSON object")
        missing = [k for k in ("intercept", "slope", "wearer_height") if k not in d]
        if missing:
            raise InputError(source, f"'depth_scale' lacks field(s) {missing}")
        if list(d.get("joints", sk.JOINTS)) != list(sk.JOINTS):
            raise InputError(source, "'depth_scale' joints differ from skeleton.JOINTS")
        try:
            wearer = WearerHeightConfig(**d["wearer_height"])
            tip = d.get("tip")  # cards written before the tip term have none
            return cls(np.asarray(d["intercept"], float), np.asarray(d["slope"], float), wearer,
                       dict(d.get("fit", {})), None if tip is None else np.asarray(tip, float))
        except InputError as e:
            raise InputError(source, e.problem) from None
        except (TypeError, ValueError) as e:
            raise InputError(source, f"'depth_scale' is malformed ({e})") from None


def split_wearer_heights(root: Path, split: str, paths: np.ndarray, frames: np.ndarray,
                         config: WearerHeightConfig, floor_z: float = 0.0) -> np.ndarray:
    """The online wearer height (NaN before ``min_frames``) at each image of a dataset split,
    from its sequence's VSLAM headset trajectory (``DIR/sequences/<split>/<job>.npz``)."""
    from egovip.errors import load_npz

    out = np.full(len(paths), np.nan)
    jobs = np.array([Path(p).parent.name for p in paths])
    tracker = WearerHeight(config)
    for job in np.unique(jobs):
        seq = root / "sequences" / split / f"{job}.npz"
        arrays = load_npz(seq, "sequence file")
        if "head_vslam" not in arrays:
            raise InputError(seq, "missing array 'head_vslam'")
        H = tracker.series(arrays["head_vslam"][:, 2, 3] - floor_z)
        rows = np.flatnonzero(jobs == job)
        f = frames[rows].astype(int)
        if f.min() < 0 or f.max() >= len(H):
            raise InputError(seq, f"has {len(H)} frames, but images of {job} are labelled with "
                             f"frames {f.min()}..{f.max()} (a stale or mismatched dataset)")
        out[rows] = [np.nan if H[i] is None else H[i] for i in f]
    return out


def fit_depth_scale(root: str | Path, model, split: str = "train", image_step: int = 4,
                    min_samples: int = 200, threads: int = 2, batch: int = 32,
                    config: WearerHeightConfig | None = None, progress: bool = True
                    ) -> DepthScale:
    """Fit the per-joint coefficients on every ``image_step``-th image of ``split`` (module
    docstring): least squares of ``log(d_pred / d_true)`` on ``[1, H]`` over the true
    positives."""
    from tqdm import tqdm

    from egovip.vision.data import load_split_labels, read_rgb
    from egovip.vision.detector import Detector

    root = Path(root)
    config = config or WearerHeightConfig()
    det = model if isinstance(model, Detector) else Detector.from_file(model, threads=threads)
    labels = load_split_labels(root, split)
    if "frame" not in labels:
        raise InputError(root / "detector" / split, "labels without 'frame': rebuild the dataset")
    idx = np.arange(0, len(labels["path"]), max(int(image_step), 1))
    if len(idx) == 0:
        raise InputError(root / "detector" / split, f"no images in split {split!r}")
    H_all = split_wearer_heights(root, split, labels["path"], labels["frame"], config)
    idx = idx[np.isfinite(H_all[idx])]
    ratio, heights, joint, missing = [], [], [], []
    for start in tqdm(range(0, len(idx), batch), desc="fit depth scale", unit="batch",
                      disable=not progress):
        rows = idx[start:start + batch]
        images = np.stack([det.preprocess(read_rgb(Path(labels["path"][i]))) for i in rows])
        _, conf, depth = det.run(images)
        d_true = labels["depth"][rows]
        reported = conf > det.threshold
        tp = reported & (labels["code"][rows] == 0) & (depth > 0) & (d_true > 0)
        r, j = np.nonzero(tp)
        ratio.append(np.log(depth[r, j] / d_true[r, j]))
        heights.append(H_all[rows][r])
        joint.append(j)
        missing.append(tip_missing(reported)[r, j])
    y, H, J, M = (np.concatenate(a) for a in (ratio, heights, joint, missing))
    ok = np.isfinite(y)
    y, H, J, M = y[ok], H[ok], J[ok], M[ok].astype(float)
    if len(y) < 2 * min_samples or np.ptp(H) < 0.05:
        raise InputError(root / "detector" / split, f"{len(y)} true positives over headset "
                         f"heights {H.min() if len(H) else 0:.2f}-{H.max() if len(H) else 0:.2f} m"
                         ": too few, or too narrow a range, to fit a depth scale")
    A = np.stack([np.ones_like(H), H], axis=1)
    pooled = np.linalg.lstsq(A, y, rcond=None)[0]
    coef = np.zeros((sk.K, 3))
    coef[:, :2] = pooled
    counts = np.bincount(J, minlength=sk.K)
    n_missing = np.bincount(J, weights=M, minlength=sk.K).astype(int)
    A3 = np.concatenate([A, M[:, None]], axis=1)
    for j in np.flatnonzero(counts >= min_samples):
        m = J == j
        both = min(n_missing[j], counts[j] - n_missing[j]) >= max(min_samples // 4, 1)
        if TIP_OF[j] >= 0 and both:
            coef[j] = np.linalg.lstsq(A3[m], y[m], rcond=None)[0]
        else:
            coef[j, :2] = np.linalg.lstsq(A[m], y[m], rcond=None)[0]
    resid = y - np.einsum("ni,ni->n", A3, coef[J])
    fit = {"data": str(root), "split": split, "image_step": int(image_step),
           "images": int(len(idx)), "samples": int(len(y)),
           "samples_per_joint": {n: int(c) for n, c in zip(sk.JOINTS, counts)},
           "tip_missing_samples_per_joint": {n: int(c) for n, c in zip(sk.JOINTS, n_missing)},
           "pooled": [float(pooled[0]), float(pooled[1])],
           "heights_m": [float(H.min()), float(H.max())],
           "log_ratio_std_before": float(y.std()), "log_ratio_std_after": float(resid.std()),
           "detector": det.name}
    log.info("depth scale: %d true positives, log-ratio std %.4f -> %.4f", len(y), y.std(),
             resid.std())
    return DepthScale(coef[:, 0], coef[:, 1], config, fit, coef[:, 2])
