"""The orientation network's elbow error on the frames the wrist tracker acts on.

``WristTrackConfig.net_std_m`` is the network's own elbow error in the tracker's weight
``s_net^2 / (s_net^2 + s^2)``. This measures it: ``ours`` without the tracker on every capture
of an ``egovip compare`` folder (its cached ``det_fast`` detections), then the per-axis RMS
error of the elbows in the frames the tracker would act on: neither the elbow nor its wrist
came from the detections, the wrist was seen at most ``max_gap`` frames before, after a run
of at least ``min_seen`` seen frames (``WristTrackConfig`` defaults). Binned by the frames
since the wrist was last seen::

    .venv/bin/python benchmarks/wrist_track_stats.py build/compare_val

On the validation captures (2026-12-21): 3.58 cm over 346 elbow-frames (3.57 over 345 with
the multi-view step's earlier 3 iterations), 3.0-3.3 cm in the first 7 frames of a gap,
4.2-4.8 after.

Then, with the tracker on, whether its own error model holds: in every arm-frame it moved,
its predicted position std ``s`` (``WristTracker.sigma``) against the true per-axis error of
its sensor position (``WristTracker.sensor_pos`` against the sensor's true place on the
forearm), by gap length. On the validation captures: predicted 5.3 / 9.9 / 15.1 / 28.3 cm
against 6.0 / 11.1 / 22.0 / 32.7 cm true in gaps of 1-3 / 4-7 / 8-12 / 13-20 frames.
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
from egovip.pipeline import Reconstructor, ReconstructorConfig, frame_from_capture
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


def sigma_check(folder: Path) -> np.ndarray:
    """(N, 3): gap length, the tracker's predicted s and the true per-axis error (m) of its
    sensor position, over every arm-frame it moved (``ours`` as shipped)."""
    rows = []
    cfg = ReconstructorConfig(method="ours", fit_shape=False, pose_params=False)
    for clip in sorted(p for p in (folder / "captures").iterdir() if p.is_dir()):
        cap = capture_io.load(clip)
        det = load_detections(folder / "results" / clip.name / "det_fast.npz")
        rec = Reconstructor(cap.rig, cfg, fps=cap.fps)
        mounts = [cap.rig.imu(s) for s in ("l_wrist", "r_wrist")]
        truth_j = np.asarray(cap.groundtruth["joints"])
        truth_r = np.asarray(cap.groundtruth["bone_rot_all"])
        gaps = [0, 0]
        rec.reset()
        for t in range(cap.n_frames):
            rec.step(frame_from_capture(cap, t, det.frame(t)))
            tr = rec.wrists
            for i, (elbow, wrist) in enumerate(ARMS):
                gaps[i] = 0 if rec.report.multiview.valid[wrist] else gaps[i] + 1
                if tr.sigma[i] is None:
                    continue
                m = mounts[i]
                R = truth_r[t, sk.B[("l_forearm", "r_forearm")[i]]]
                sensor = (truth_j[t, elbow] + m.offset_frac * (truth_j[t, wrist] - truth_j[t, elbow])
                          + R @ (np.asarray(m.radial_dir_bone, float) * m.radial_offset_m))
                err = np.sqrt(((np.asarray(tr.sensor_pos[i]) - sensor) ** 2).mean())
                rows.append((gaps[i], tr.sigma[i], err))
    return np.array(rows).reshape(-1, 3)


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
    c = sigma_check(args.compare_dir)
    print("\n| gap frames | arm-frames | predicted s, RMS cm | true per-axis error, RMS cm |")
    print("|---|---|---|---|")
    for lo, hi in ((1, 3), (4, 7), (8, 12), (13, 20)):
        m = (c[:, 0] >= lo) & (c[:, 0] <= hi)
        if m.any():
            print(f"| {lo}-{hi} | {int(m.sum())} | {100 * np.sqrt((c[m, 1] ** 2).mean()):.2f} | "
                  f"{100 * np.sqrt((c[m, 2] ** 2).mean()):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
