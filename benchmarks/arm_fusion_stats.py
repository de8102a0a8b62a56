"""The stds of ``ArmFusionConfig``, measured: each estimate's error where the fusion acts.

``egovip.fusion.arm_fusion`` fuses a seen wrist (and its seen elbow) with the forearm IMU by
least squares, and needs each estimate's error std. This measures them: ``ours`` on every
capture of an ``egovip compare`` folder (its cached ``det_fast`` detections) with the fusion
left out (its inputs recorded, nothing moved), then the per-axis RMS errors against the
truth, over the arm-frames of each case:

* both seen: the multi-view elbow and wrist, and the IMU's forearm vector ``l_f d_f``;
* wrist seen, elbow not: the forward-kinematics elbow (shoulder plus the orientation
  network's upper arm), the wrist, and the IMU's forearm vector.

It also reports the correlation of the errors (the least squares assume none), what the
fusion with the shipped settings gives on those frames (the mean elbow and wrist error, cm,
before and after), and the IMU forearm's std against the wrist sensor's calibration pairs
next to the model ``ArmFusionConfig.forearm_std``::

    .venv/bin/python benchmarks/arm_fusion_stats.py build/compare_val

On the validation captures (2026-12-22): both seen (659 arm-frames) elbow 2.02, wrist 1.88 cm;
wrist alone (539) elbow 3.09, wrist 2.62 cm (the ``ArmFusionConfig`` defaults); the IMU
forearm 1.43 / 1.98 cm over those frames, and by calibration pairs 0 / 1-4 / 5-14 / 15-29 /
30-59 / 60+: 2.53 / 2.26 / 2.00 / 1.48 / 1.12 / 0.68 cm against the model's 2.50 / 2.35 /
2.01 / 1.53 / 1.09 / 0.74. The fusion takes the elbows and wrists there from 2.87 / 2.78 to
2.64 / 2.62 cm (both seen) and from 4.54 / 3.69 to 3.87 / 3.51 cm (wrist alone).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from egovip import capture as capture_io
from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.fusion.arm_fusion import ArmFusionConfig, fuse_seen_arm
from egovip.pipeline import Reconstructor, ReconstructorConfig
from egovip.vision.detector import load_detections

log = logging.getLogger("arm_fusion_stats")
ARMS = tuple((sk.J[f"{s}_shoulder"], sk.J[f"{s}_elbow"], sk.J[f"{s}_wrist"]) for s in "lr")
#: bins of the wrist sensor's visual calibration pairs (``ImuCalibResult.n_samples``)
BINS = ((0, 0), (1, 4), (5, 14), (15, 29), (30, 59), (60, 10**9))


class _Recorder(Reconstructor):
    """``ours`` whose arm fusion records its inputs and moves nothing."""

    def _fuse_seen_arms(self, J, fit_valid, bone_rot, lengths, calib_samples):
        self.records.append((J.copy(), fit_valid.copy(), bone_rot.copy(), lengths.copy(),
                             np.array(calib_samples)))
        return J, []


def arm_cases(folder: Path) -> list[dict]:
    """Per arm-frame where the wrist is seen: the fusion's inputs and the truth."""
    captures = folder / "captures"
    clips = sorted(p for p in captures.iterdir() if p.is_dir()) if captures.is_dir() else []
    if not clips:
        raise InputError(folder, "no captures/ in this folder (make it with egovip compare)")
    cfg = ReconstructorConfig(method="ours", fit_shape=False, pose_params=False)
    ua = [sk.LIMB_BONES.index(f"{s}_upper_arm") for s in "lr"]
    fa = [sk.LIMB_BONES.index(f"{s}_forearm") for s in "lr"]
    rows = []
    for clip in clips:
        det_path = folder / "results" / clip.name / "det_fast.npz"
        if not det_path.is_file():
            raise InputError(det_path, "missing: run egovip compare on this folder first")
        cap = capture_io.load(clip)
        rec = _Recorder(cap.rig, cfg, fps=cap.fps)
        rec.records = []
        rec.run(cap, detections=load_detections(det_path), progress=False)
        gt = np.asarray(cap.groundtruth["joints"])
        for t, (J, valid, R, L, n_calib) in enumerate(rec.records):
            for i, (s, e, w) in enumerate(ARMS):
                if not valid[w] or not np.isfinite(J[s]).all():
                    continue
                rows.append(dict(
                    both=bool(valid[e]), shoulder=J[s], elbow=J[e], wrist=J[w],
                    R_upper=R[ua[i]], d_forearm=R[fa[i]][:, 1],
                    l_upper=float(L[sk.B[f"{'lr'[i]}_upper_arm"]]),
                    l_forearm=float(L[sk.B[f"{'lr'[i]}_forearm"]]),
                    gt_elbow=gt[t, e], gt_wrist=gt[t, w], calib_samples=int(n_calib[i])))
        log.info("%s: %d arm-frames with a seen wrist so far", clip.name, len(rows))
    return rows


def report(rows: list[dict], config: ArmFusionConfig) -> str:
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) * 100  # noqa: E731
    lines = ["| case | arm-frames | elbow std cm | wrist std cm | forearm std cm | "
             "corr(elbow, wrist) | corr(visual, IMU forearm) | elbow / wrist error cm, "
             "before -> after |", "|---|---|---|---|---|---|---|---|"]
    for both, name in ((True, "elbow and wrist seen"), (False, "wrist seen, elbow not")):
        sel = [r for r in rows if r["both"] == both]
        if not sel:
            lines.append(f"| {name} | 0 | - | - | - | - | - | - |")
            continue
        e = np.array([r["elbow"] if both else r["shoulder"] + r["l_upper"] * r["R_upper"][:, 1]
                      for r in sel])
        w = np.array([r["wrist"] for r in sel])
        f_imu = np.array([r["l_forearm"] * r["d_forearm"] for r in sel])
        ge, gw = np.array([r["gt_elbow"] for r in sel]), np.array([r["gt_wrist"] for r in sel])
        de, dw, df = e - ge, w - gw, f_imu - (gw - ge)
        dv = (w - e) - (gw - ge)
        corr = lambda a, b: float(np.mean([np.corrcoef(a[:, k], b[:, k])[0, 1]  # noqa: E731
                                           for k in range(3)]))
        fused = [fuse_seen_arm(config, r["shoulder"], r["elbow"], r["wrist"], both, r["R_upper"],
                               r["d_forearm"], r["l_upper"], r["l_forearm"]) for r in sel]
        fe = np.array([f[0] for f in fused]) - ge
        fw = np.array([f[1] for f in fused]) - gw
        n = lambda x: float(np.linalg.norm(x, axis=-1).mean()) * 100  # noqa: E731
        lines.append(f"| {name} | {len(sel)} | {rms(de):.2f} | {rms(dw):.2f} | {rms(df):.2f} | "
                     f"{corr(de, dw):.2f} | {corr(dv, df):.2f} | {n(de):.2f} / {n(dw):.2f} -> "
                     f"{n(fe):.2f} / {n(fw):.2f} |")
    lines += ["", "| calibration pairs | arm-frames | IMU forearm std cm, measured | model "
              "(``ArmFusionConfig.forearm_std``) |", "|---|---|---|---|"]
    for lo, hi in BINS:
        sel = [r for r in rows if lo <= r["calib_samples"] <= hi]
        if not sel:
            continue
        df = np.array([r["l_forearm"] * r["d_forearm"] - (r["gt_wrist"] - r["gt_elbow"])
                       for r in sel])
        model = np.sqrt(np.mean([config.forearm_std(r["calib_samples"]) ** 2 for r in sel]))
        label = f"{lo}" if lo == hi else f"{lo}-{hi}" if hi < 10**6 else f"{lo}+"
        lines.append(f"| {label} | {len(sel)} | {rms(df):.2f} | {model * 100:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="an egovip compare --out folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        rows = arm_cases(args.folder)
    except InputError as e:
        log.error("%s", e)
        return 2
    print(report(rows, ArmFusionConfig()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
