"""The orientation network's elbow error on the frames the wrist tracker acts on.

``WristTrackConfig.net_std_m`` is the network's own elbow error in the tracker's weight
``s_net^2 / (s_net^2 + s^2)``. This measures it: ``ours`` without the tracker on every capture
of an ``egovip compare`` folder (its cached ``det_fast`` detections), then the per-axis RMS
error of the elbows in the frames the tracker would act on: neither the elbow nor its wrist
came from the detections, the wrist was seen at most ``max_gap`` frames before, after a run
of at least ``min_seen`` seen frames (``WristTrackConfig`` defaults). Binned by the frames
since the wrist was last seen::

    .venv/bin/python benchmarks/wrist_track_stats.py build/compare_val

On the validation captures (2026-12-21): 3.57 cm over 345 elbow-frames, 3.0-3.3 cm in the
first 7 frames of a gap, 4.2-4.8 after.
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
from egovip.fusion.wrist_track import WristTrackConfig
from egovip.pipeline import Reconstructor, ReconstructorConfig
from egovip.vision.detector import load_detections

log = logging.getLogger("wrist_track_stats")
BINS = ((1, 2), (3, 4), (5, 7), (8, 11), (12, 20))
ARMS = ((sk.J["l_elbow"], sk.J["l_wrist"]), (sk.J["r_elbow"], sk.J["r_wrist"]))


def elbow_errors(folder: Path) -> np.ndarray:
    """(N, 4): frames since the wrist was seen, then the elbow's error vector (m)."""
    rows = []
    gate = WristTrackConfig()
    captures = folder / "captures"
    clips = sorted(p for p in captures.iterdir() if p.is_dir()) if captures.is_dir() else []
    if not clips:
        raise InputError(folder, "no captures/ in this folder (make it with egovip compare)")
    cfg = ReconstructorConfig(method="ours", fit_shape=False, pose_params=False,
                              wrist_track=WristTrackConfig(enabled=False))
    for clip in clips:
        det_path = folder / "results" / clip.name / "det_fast.npz"
        if not det_path.is_file():
            raise InputError(det_path, "missing: run egovip compare on this folder first")
        cap = capture_io.load(clip)
        res = Reconstructor(cap.rig, cfg, fps=cap.fps).run(
            cap, detections=load_detections(det_path), progress=False)
        truth = np.asarray(cap.groundtruth["joints"])
        for elbow, wrist in ARMS:
            run, gap = 0, None  # seen frames of the live track (as WristTracker._seen);
            for t in range(len(res.joints)):  # frames since the wrist was seen
                if res.joint_observed[t, wrist]:
                    run = 1 if gap is None or run == 0 else run + 1
                    gap = 0
                    continue
                if gap is None:
                    continue  # not seen yet
                gap += 1
                if gap > gate.max_gap:
                    run = 0
                elif run >= gate.min_seen and not res.joint_observed[t, elbow]:
                    rows.append((gap, *(res.joints[t, elbow] - truth[t, elbow])))
        log.info("%s: %d elbow-frames so far", clip.name, len(rows))
    return np.array(rows).reshape(-1, 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("compare_dir", type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        a = elbow_errors(args.compare_dir)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not len(a):
        print("error: no frame with both the elbow and the wrist unseen", file=sys.stderr)
        return 2
    since, err = a[:, 0], a[:, 1:] * 100
    print("| frames since the wrist was seen | elbow-frames | per-axis RMS cm |")
    print("|---|---|---|")
    for lo, hi in BINS:
        m = (since >= lo) & (since <= (hi or np.inf))
        if m.any():
            label = f"{lo}-{hi}" if hi else f"{lo}+"
            print(f"| {label} | {int(m.sum())} | {np.sqrt((err[m] ** 2).mean()):.2f} |")
    print(f"| all | {len(a)} | **{np.sqrt((err ** 2).mean()):.2f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
