"""Speed of the stages after the detector for several multi-view iteration counts, measured in
one process with the configurations run in turn (so the VM's drift hits them alike).

    .venv/bin/python benchmarks/multiview_iterations_speed.py \
        build/compare/captures/dataset-2_walk-turn-right_elderly_001 --iterations 3 2

The capture needs cached detections (``egovip compare`` writes them next to its results:
``--detections``, default ``<compare>/results/<clip>/det_fast.npz``). Prints the median per
frame of the multi-view stage and of the four stages after the detector, averaged over the
passes after the first (a warm-up). Session 17 (2026-12-21, 215 frames, 3 passes): 3
iterations 1.67 / 4.96 ms, 2 iterations 1.29 / 4.36 ms.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from egovip import capture as capture_io
from egovip.errors import InputError
from egovip.fusion.multiview import MultiViewConfig
from egovip.pipeline import Reconstructor, ReconstructorConfig
from egovip.vision.detector import load_detections

AFTER_DETECTOR = ("multiview", "imu_calib", "orient_net", "body_fit")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture", type=Path)
    ap.add_argument("--iterations", type=int, nargs="+", default=[3, 2])
    ap.add_argument("--detections", type=Path, default=None, metavar="DET.npz")
    ap.add_argument("--passes", type=int, default=4)
    args = ap.parse_args(argv)
    det_path = args.detections or (args.capture.parent.parent / "results" / args.capture.name
                                   / "det_fast.npz")
    try:
        if any(n < 1 for n in args.iterations) or args.passes < 2:
            raise InputError("--iterations/--passes", "iterations >= 1 and at least 2 passes")
        cap = capture_io.load(args.capture)
        det = load_detections(det_path)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    recs = {n: Reconstructor(cap.rig, ReconstructorConfig(
        method="ours", fit_shape=False, pose_params=False,
        multiview=MultiViewConfig(iterations=n)), fps=cap.fps) for n in args.iterations}
    runs: dict[int, list[tuple[float, float]]] = {n: [] for n in recs}
    for _ in range(args.passes):
        for n, rec in recs.items():
            r = rec.run(cap, detections=det, progress=False)
            after = sum(np.asarray(r.stage_ms[s]) for s in AFTER_DETECTOR)
            runs[n].append((float(np.nanmedian(r.stage_ms["multiview"])),
                            float(np.nanmedian(after))))
    print("| iterations | multi-view ms | after the detector ms |")
    print("|---|---|---|")
    for n, rows in runs.items():
        mv, after = np.mean(rows[1:], axis=0)
        print(f"| {n} | {mv:.2f} | {after:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
