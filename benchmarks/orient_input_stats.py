"""The orientation network's run-time input errors, measured on an ``egovip compare`` folder.

The network (paper 4.5) is trained on simulated inputs: the true lower bones turned by an IMU
offset error, the true root turned by a root error, noisy visual upper-bone directions
(``OrientAugmentConfig``, docs/orient_net.md). This script runs ``ours`` on every capture of
the folder with its cached detections and measures, against the ground truth, what those
inputs really are at run time:

* the error of the estimated IMU offsets ``R^W`` (4.4) per sensor, over all frames (the
  calibration's start-up included);
* the error of the root rotation from the fused torso joints, split into a constant part per
  capture (the mean rotation vector) and the rest;
* how often each upper bone is seen and how far its fused visual direction is off;
* the network's own upper-bone error (rotation and direction) and the lower bones' error.

``--write-augment FILE.json`` writes the ``OrientAugmentConfig`` fields that match the
measured IMU-offset and root errors (for ``egovip train orient --augment FILE.json``):
``offset_error_deg`` = 2 x the mean offset error (the draw is uniform in [0, max]),
``root_bias_deg`` / ``root_noise_deg`` = the per-axis std of the constant / varying parts.
Use a validation folder (clips held out of training, not the comparison clips)::

    .venv/bin/python benchmarks/orient_input_stats.py build/compare_val \\
        --write-augment build/orient_augment.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from egovip import capture as capture_io
from egovip import skeleton as sk
from egovip.evaluate import rotation_angle_deg
from egovip.fusion.orient_data import LOWER_LIMB_IDX, UPPER_BONES, UPPER_LIMB_IDX
from egovip.geometry import matrix_to_rotvec
from egovip.pipeline import Reconstructor, ReconstructorConfig
from egovip.vision.detector import load_detections

_UT = sk.LIMB_BONE_TIP[UPPER_LIMB_IDX]
_UB = sk.LIMB_BONE_BASE[UPPER_LIMB_IDX]


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _measure_clip(cap, det, cfg: ReconstructorConfig, rows: dict) -> np.ndarray:
    """Run ``ours`` on one capture, appending per-frame errors to ``rows``; returns the root
    errors (T, 3) as rotation vectors."""
    gt = cap.groundtruth
    rec = Reconstructor(cap.rig, cfg, fps=cap.fps)
    true_rw = np.asarray(gt["imu_offsets"])[rec._imu_idx]
    G_rot, G_j, G_root = (np.asarray(gt[k]) for k in ("bone_rot", "joints", "root_rot"))
    root_err = []

    def on_frame(i, state, rep):
        rows["rw"].append(rotation_angle_deg(rep.imu.R_W, true_rw))
        root_err.append(matrix_to_rotvec(rec._R_root @ G_root[i].T))
        J, valid = rep.multiview.joints_world, rep.multiview.valid
        seen = valid[_UT] & valid[_UB]
        rows["seen"].append(seen)
        rows["dir"].append(np.where(seen, _angle(J[_UT] - J[_UB], G_j[i, _UT] - G_j[i, _UB]),
                                    np.nan))
        up, low = rep.upper_from_net, rep.imu.R_world_bone[: len(LOWER_LIMB_IDX)]
        rows["net_rot"].append(rotation_angle_deg(up, G_rot[i, UPPER_LIMB_IDX]))
        rows["net_dir"].append(_angle(up[..., 1], G_rot[i, UPPER_LIMB_IDX][..., 1]))
        rows["low_rot"].append(rotation_angle_deg(low, G_rot[i, LOWER_LIMB_IDX]))
        rows["low_dir"].append(_angle(low[..., 1], G_rot[i, LOWER_LIMB_IDX][..., 1]))

    rec.run(cap, detections=det, progress=False, on_frame=on_frame)
    return np.array(root_err)


def measure(folder: Path, detections: str = "det_fast", orient_net: str | None = None) -> dict:
    cfg = ReconstructorConfig(method="ours", fit_shape=False, pose_params=False,
                              orient_net=orient_net)
    rows: dict[str, list] = {k: [] for k in ("rw", "root", "seen", "dir", "net_rot", "net_dir",
                                             "low_rot", "low_dir")}
    root_bias, root_rest = [], []
    clips = sorted(p for p in (folder / "captures").iterdir() if p.is_dir())
    if not clips:
        raise SystemExit(f"{folder}: no captures/ (an egovip compare folder?)")
    for clip in clips:
        cap = capture_io.load(clip)
        det = load_detections(folder / "results" / clip.name / f"{detections}.npz")
        e = _measure_clip(cap, det, cfg, rows)
        rows["root"].extend(np.degrees(np.linalg.norm(e, axis=-1)))
        root_bias.append(e.mean(0))
        root_rest.append(e - e.mean(0))
    arr = {k: np.array(v, float) for k, v in rows.items()}
    bias = np.degrees(np.array(root_bias))
    rest = np.degrees(np.concatenate(root_rest))
    with np.errstate(all="ignore"):
        per_bone = {k: dict(zip(UPPER_BONES, np.round(np.nanmean(arr[k], 0), 2).tolist()))
                    for k in ("seen", "dir", "net_rot", "net_dir")}
    return {
        "folder": str(folder), "captures": len(clips), "frames": int(len(arr["root"])),
        "rw_error_deg": {"mean": round(float(arr["rw"].mean()), 2),
                         "per_sensor": np.round(arr["rw"].mean(0), 2).tolist(),
                         "p90": round(float(np.percentile(arr["rw"], 90)), 2)},
        "root_error_deg": {"mean": round(float(arr["root"].mean()), 2),
                           "constant_std_per_axis": round(float(np.sqrt((bias**2).mean())), 2),
                           "varying_std_per_axis": round(float(np.sqrt((rest**2).mean())), 2)},
        "upper_seen_rate": per_bone["seen"], "upper_visual_dir_error_deg": per_bone["dir"],
        "net_upper_rot_error_deg": per_bone["net_rot"],
        "net_upper_dir_error_deg": per_bone["net_dir"],
        "lower_rot_error_deg": np.round(arr["low_rot"].mean(0), 2).tolist(),
        "lower_dir_error_deg": np.round(arr["low_dir"].mean(0), 2).tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("compare_dir", type=Path)
    ap.add_argument("--detections", default="det_fast")
    ap.add_argument("--orient-net", default=None, metavar="MODEL.onnx",
                    help="default: the shipped orientation network")
    ap.add_argument("--json", type=Path, default=None, help="write the measurements here")
    ap.add_argument("--write-augment", type=Path, default=None, metavar="FILE.json",
                    help="write the matching OrientAugmentConfig fields here")
    args = ap.parse_args(argv)
    m = measure(args.compare_dir, args.detections, args.orient_net)
    sys.stdout.write(json.dumps(m, indent=1) + "\n")
    if args.json:
        args.json.write_text(json.dumps(m, indent=1) + "\n")
    if args.write_augment:
        aug = {"offset_error_deg": round(2.0 * m["rw_error_deg"]["mean"], 1),
               "root_bias_deg": m["root_error_deg"]["constant_std_per_axis"],
               "root_noise_deg": m["root_error_deg"]["varying_std_per_axis"]}
        args.write_augment.write_text(json.dumps(aug, indent=1) + "\n")
        sys.stdout.write(f"wrote {args.write_augment}: {aug}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
