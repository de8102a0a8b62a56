"""Scores of a detections file against a capture's ground truth (``egovip eval CAPTURE
DET.npz``, DESIGN.md).

Per view, frame and joint the truth is groundtruth.npz's ``px``, ``depth`` and ``visibility``
code; the true headset-frame point is the back-projection of the true pixel and range
(``T_head_cam unproject(px) * depth``, exact), so the 3D error is independent of the VSLAM
trajectory and equals the world-frame error under the true head pose.

* ``visible_3d_cm``, ``visible_2d_px``, ``depth_cm``: errors over the true positives (joints
  visible in the truth and reported visible); a detector without visibility (hg3d) reports
  everything visible, so all truly visible joints count.
* ``occluded_3d_cm``: the 3D error of joints truly occluded (inside the image, hidden) that
  the detector reported visible: what a detector without visibility awareness gets wrong.
* ``occluded_all_3d_cm``, ``outside_all_3d_cm``: the 3D error of the network's point for
  every truly occluded / outside-FoV joint, reported visible or not (what the multi-view step
  would get if it trusted every output), and ``reported_visible``: the fraction of occluded
  and of outside joints the detector reported visible.
* ``visibility``: precision, recall and F1 of "visible" over all (frame, view, joint), and
  the counts tp, fp, fn; a ratio is null when undefined (no joint predicted or truly visible).
* ``per_joint``: the same per joint name.

Every statistic is ``{"mean", "std", "count"}`` (NaN-free: mean and std are null when the
count is 0).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.vision.detector import VIEWS, Detections, back_project


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "std": None, "count": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "count": int(x.size)}


def _prf(pred: np.ndarray, true: np.ndarray) -> dict:
    tp = int((pred & true).sum())
    fp = int((pred & ~true).sum())
    fn = int((~pred & true).sum())
    p = tp / (tp + fp) if tp + fp else None  # None: undefined (nothing predicted / present)
    r = tp / (tp + fn) if tp + fn else None
    f1 = (2 * p * r / (p + r) if p + r else 0.0) if p is not None and r is not None else None
    return {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn}


@dataclass
class DetectorScores:
    """The scores of one detections file (see the module docstring); ``as_dict`` is the
    JSON of ``egovip eval --json``."""

    detector: str
    frames: int
    visible_3d_cm: dict
    visible_2d_px: dict
    depth_cm: dict
    occluded_3d_cm: dict
    visibility: dict
    per_joint: dict
    latency_ms: dict
    occluded_all_3d_cm: dict | None = None
    outside_all_3d_cm: dict | None = None
    reported_visible: dict | None = None
    views: int = 2
    """Views per frame: 2 for a capture, 1 for the images of a dataset split."""

    def as_dict(self) -> dict:
        return {
            "detector": self.detector, "frames": self.frames,
            "visible_3d_cm": self.visible_3d_cm, "visible_2d_px": self.visible_2d_px,
            "depth_cm": self.depth_cm, "occluded_3d_cm": self.occluded_3d_cm,
            "visibility": self.visibility, "per_joint": self.per_joint,
            "latency_ms": self.latency_ms, "occluded_all_3d_cm": self.occluded_all_3d_cm,
            "outside_all_3d_cm": self.outside_all_3d_cm, "reported_visible": self.reported_visible,
        }

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=2)

    def table(self) -> str:
        """A readable table: one row per joint, then the totals."""

        def f(s: dict, key: str = "mean", digits: int = 2) -> str:
            return "-" if s.get(key) is None else f"{s[key]:.{digits}f}"

        views = "1 view each" if self.views == 1 else f"{self.views} views"
        head = (f"detector {self.detector}, {self.frames} "
                f"{'images' if self.views == 1 else 'frames'}, {views}\n"
                f"{'joint':<12} {'3D cm':>8} {'2D px':>8} {'depth cm':>9} {'occl 3D':>8} "
                f"{'prec':>6} {'recall':>6} {'F1':>6} {'n vis':>6}")
        rows = [head, "-" * len(head.splitlines()[-1])]
        for name in (*sk.JOINTS, "all"):
            if name == "all":
                rows.append("-" * len(head.splitlines()[-1]))
                s = dict(visible_3d_cm=self.visible_3d_cm, visible_2d_px=self.visible_2d_px,
                         depth_cm=self.depth_cm, occluded_3d_cm=self.occluded_3d_cm,
                         visibility=self.visibility)
            else:
                s = self.per_joint[name]
            v = s["visibility"]
            rows.append(f"{name:<12} {f(s['visible_3d_cm']):>8} {f(s['visible_2d_px']):>8} "
                        f"{f(s['depth_cm']):>9} {f(s['occluded_3d_cm']):>8} "
                        f"{f(v, 'precision', 3):>6} {f(v, 'recall', 3):>6} {f(v, 'f1', 3):>6} "
                        f"{s['visible_3d_cm']['count']:>6d}")
        lat = self.latency_ms
        if lat.get("median") is not None:
            rows.append(f"latency per stereo pair: median {lat['median']:.1f} ms, "
                        f"p99 {lat['p99']:.1f} ms")
        return "\n".join(rows)


def _arrays(capture, det: Detections) -> dict[str, np.ndarray]:
    gt = capture.groundtruth
    if gt is None or not all(k in gt for k in ("px", "depth", "visibility")):
        raise InputError(capture.path, "scoring detections needs groundtruth.npz with 'px', "
                         "'depth' and 'visibility'")
    T = capture.n_frames
    if det.n_frames != T:
        raise InputError(det.detector, f"the detections have {det.n_frames} frames, the capture "
                         f"{capture.path} has {T}")
    px_gt, d_gt, code = gt["px"].astype(float), gt["depth"].astype(float), gt["visibility"]
    p_head_gt = np.stack([back_project(px_gt[:, v], d_gt[:, v], capture.rig.camera(name))[1]
                          for v, name in enumerate(VIEWS)], axis=1)  # (T, 2, K, 3)
    return {"err3": np.linalg.norm(det.p_head - p_head_gt, axis=-1) * 100.0,
            "err2": np.linalg.norm(det.px - px_gt, axis=-1),
            "errd": np.abs(det.depth - d_gt) * 100.0, "code": code,
            "visible": np.asarray(det.visible, bool), "latency": np.asarray(det.latency_ms, float)}


def evaluate_detections(capture, det: Detections) -> DetectorScores:
    """Score ``det`` against ``capture``'s ground truth (module docstring)."""
    return evaluate_detections_pooled([(capture, det)], det.detector)


def evaluate_detections_pooled(pairs, name: str | None = None) -> DetectorScores:
    """The scores over several (capture, detections) pairs pooled frame by frame."""
    if not pairs:
        raise InputError("detections", "nothing to score")
    parts = [_arrays(c, d) for c, d in pairs]
    a = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return score_arrays(a, name or pairs[0][1].detector)


def score_arrays(a: dict[str, np.ndarray], name: str) -> DetectorScores:
    """The scores of error arrays (frames, views, K): ``err3`` (cm), ``err2`` (px), ``errd``
    (cm), ``code`` (visibility codes), ``visible`` (reported), and ``latency`` (ms, any
    length)."""
    err3, err2, errd, code, visible = a["err3"], a["err2"], a["errd"], a["code"], a["visible"]
    true_vis = code == 0
    tp = true_vis & visible
    occl = (code == 1) & visible

    def scores(sel: tuple) -> dict:
        hit = tp[sel]
        return dict(visible_3d_cm=_stats(err3[sel][hit]), visible_2d_px=_stats(err2[sel][hit]),
                    depth_cm=_stats(errd[sel][hit]), occluded_3d_cm=_stats(err3[sel][occl[sel]]),
                    visibility=_prf(visible[sel], true_vis[sel]))

    total = scores((slice(None),))
    per_joint = {n: scores((slice(None), slice(None), j)) for j, n in enumerate(sk.JOINTS)}
    lat = a["latency"]
    latency = ({"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))}
               if lat.size else {"median": None, "p99": None})
    occ_all, out_all = code == 1, code == 2
    reported = {"occluded": float(visible[occ_all].mean()) if occ_all.any() else None,
                "outside": float(visible[out_all].mean()) if out_all.any() else None}
    return DetectorScores(detector=name, frames=int(len(code)),
                          per_joint=per_joint, latency_ms=latency,
                          occluded_all_3d_cm=_stats(err3[occ_all]),
                          outside_all_3d_cm=_stats(err3[out_all]), reported_visible=reported,
                          **total)


def evaluate_on_split(root, model, split: str = "test", threads: int = 2, batch: int = 16,
                      max_images: int | None = None, progress: bool = True,
                      depth_scale: bool = True) -> DetectorScores:
    """Score an ONNX detector on one split of a training set (``egovip eval DATASET_DIR
    MODEL.onnx --split test``): the held-out images of ``egovip dataset``, every one a
    left-camera sample (the right views are stored flipped with mirrored labels, paper 4.2),
    scored exactly as a capture's views (``frames`` counts images, one view each).
    ``max_images`` takes an evenly spaced subset. With ``depth_scale`` and a card that has
    one, the ranges get the wearer-scale correction with the online stature cue of each
    image's sequence at its frame (egovip.vision.depth_scale), as at run time."""
    from pathlib import Path

    from tqdm import tqdm

    from egovip.vision.data import dataset_camera, load_split_labels, read_rgb, resize_pixels
    from egovip.vision.detector import Detector

    root = Path(root)
    det = model if isinstance(model, Detector) else Detector.from_file(model, threads=threads)
    camera = dataset_camera(root)
    labels = load_split_labels(root, split)
    n = len(labels["path"])
    if n == 0:
        raise InputError(root / "detector" / split, f"no images in split {split!r}")
    idx = np.arange(n)
    if max_images is not None and max_images < n:
        idx = np.unique(np.linspace(0, n - 1, max_images).round().astype(int))
    heights = np.full(n, np.nan)
    scale = det.depth_scale if depth_scale else None
    if scale is not None:
        from egovip.vision.depth_scale import split_wearer_heights

        if "frame" not in labels:
            raise InputError(root / "detector" / split, "labels without 'frame': rebuild the "
                             "dataset, or score without the depth scale")
        heights = split_wearer_heights(root, split, labels["path"], labels["frame"],
                                       scale.wearer)
    err3, err2, errd, vis = [], [], [], []
    for start in tqdm(range(0, len(idx), batch), desc=f"eval {split}", unit="batch",
                      disable=not progress):
        rows = idx[start:start + batch]
        images = np.stack([det.preprocess(read_rgb(Path(labels["path"][i]))) for i in rows])
        px_in, conf, depth = det.run(images)
        if scale is not None:
            depth = depth * np.stack([scale.factor(None if np.isnan(h) else h,
                                                   conf[i] > det.threshold)
                                      for i, h in enumerate(heights[rows])])
        px = resize_pixels(px_in, det.input_size, camera.width)
        px_gt, d_gt = labels["px"][rows].astype(float), labels["depth"][rows].astype(float)
        p = back_project(px, depth, camera)[0]
        p_gt = back_project(np.nan_to_num(px_gt), d_gt, camera)[0]
        err3.append(np.linalg.norm(p - p_gt, axis=-1) * 100.0)
        err2.append(np.linalg.norm(px - px_gt, axis=-1))
        errd.append(np.abs(depth - d_gt) * 100.0)
        vis.append(np.ones_like(conf, bool) if det.variant == "hg3d" else conf > det.threshold)
    code = labels["code"][idx]
    outside = code == 2  # no true pixel: no error
    a = {k: np.concatenate(v)[:, None] for k, v in
         (("err3", err3), ("err2", err2), ("errd", errd), ("visible", vis))}
    for k in ("err3", "err2"):
        a[k][outside[:, None]] = np.nan
    a["code"] = code[:, None]
    a["latency"] = np.zeros(0)
    scores = score_arrays(a, f"{det.name} on {root.name}/{split}")
    scores.views = 1
    return scores
