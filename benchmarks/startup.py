"""How much of a comparison's error is the start-up of each capture?

Every capture of ``egovip compare`` starts the online state from nothing: the IMU calibration,
the bone lengths, the floor's leg length, the orientation network's window. The Bandai clips
are short (a few seconds), so the first second weighs more in their totals than in long
recordings (the paper's 9 test sequences averaged about 1,470 frames). This script scores the
result files of a compare folder over the frames from frame S of each capture on, for a few S,
and over bins of frames since the start, per visibility class::

    .venv/bin/python benchmarks/startup.py build/compare_all [--method ours] \
        [--starts 0,15,30,60,90] [--json OUT]

With S = 0 the figures are the comparison's own (``report.json``). Reading it: this is context
for the tables, not the issue's measure; the protocol keeps the cold start in every clip.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from egovip import capture as capture_io
from egovip.errors import InputError
from egovip.evaluate import FrameErrors, frame_errors
from egovip.pipeline import load_result

CLASSES = ("visible", "occluded", "outside")


def load_errors(folder: Path, method: str) -> dict[str, FrameErrors]:
    """Per-capture frame errors of ``results/<clip>/<method>.npz`` in a compare folder."""
    caps = folder / "captures"
    if not caps.is_dir():
        raise InputError(folder, "no captures/ folder of an egovip compare run")
    out = {}
    for clip in sorted(caps.iterdir()):
        path = folder / "results" / clip.name / f"{method}.npz"
        if not path.is_file():
            raise InputError(path, f"missing: no {method} result for capture {clip.name}")
        cap = capture_io.load(clip)
        out[clip.name] = frame_errors(cap.groundtruth, load_result(path), imu_sites=cap.imu.sites)
    if not out:
        raise InputError(caps, "holds no capture")
    return out


def _means(errs: list[FrameErrors], lo: int, hi: int | None) -> dict:
    pos = np.concatenate([e.position_cm[lo:hi].ravel() for e in errs])
    cls = np.concatenate([e.joint_class[lo:hi].ravel() for e in errs])
    ori = np.concatenate([e.orientation_deg[lo:hi].ravel() for e in errs])
    frames = int(sum(len(e.position_cm[lo:hi]) for e in errs))
    if frames == 0:
        return {"frames": 0}
    out = {"frames": frames, "position_cm": float(np.nanmean(pos)),
           "orientation_deg": float(np.nanmean(ori))}
    for k, name in enumerate(CLASSES):
        sel = cls == k
        out[f"{name}_cm"] = float(np.nanmean(pos[sel])) if sel.any() else None
        out[f"{name}_share"] = float(sel.mean())
    return out


def startup_table(errors: dict[str, FrameErrors], starts: list[int]) -> dict:
    """``from_frame``: the errors over the frames from S on, per S; ``bins``: over the frames
    between consecutive starts (the last bin open-ended)."""
    if not starts or sorted(set(starts)) != list(starts) or starts[0] < 0:
        raise InputError("--starts", f"must be increasing frame numbers >= 0, got {starts}")
    errs = list(errors.values())
    longest = max(len(e.position_cm) for e in errs)
    if starts[-1] >= longest:
        raise InputError("--starts", f"frame {starts[-1]} is past every capture "
                         f"(the longest has {longest} frames)")
    edges = [*starts, None]
    return {"captures": len(errs),
            "from_frame": {s: _means(errs, s, None) for s in starts},
            "bins": {f"{a}-{'end' if b is None else b}": _means(errs, a, b)
                     for a, b in itertools.pairwise(edges)}}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown(table: dict, method: str) -> str:
    rows = [f"`{method}` over {table['captures']} captures (position cm; orientation deg)", "",
            "| frames | count | total | visible | occluded | outside | orientation |",
            "|---|---|---|---|---|---|---|"]
    for label, group in (("from frame ", table["from_frame"]), ("frames ", table["bins"])):
        for k, m in group.items():
            if not m["frames"]:
                continue
            rows.append(f"| {label}{k} | {m['frames']} | {_fmt(m['position_cm'])} | "
                        f"{_fmt(m['visible_cm'])} | {_fmt(m['occluded_cm'])} | "
                        f"{_fmt(m['outside_cm'])} | {_fmt(m['orientation_deg'])} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("compare_dir", type=Path)
    ap.add_argument("--method", default="ours")
    ap.add_argument("--starts", default="0,15,30,60,90", help="comma-separated frame numbers")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    try:
        starts = [int(s) for s in args.starts.split(",")]
    except ValueError:
        raise SystemExit(f"--starts: not comma-separated integers: {args.starts!r}") from None
    try:
        table = startup_table(load_errors(args.compare_dir, args.method), starts)
    except InputError as e:
        raise SystemExit(str(e)) from None
    sys.stdout.write(markdown(table, args.method))
    if args.json:
        args.json.write_text(json.dumps(dict(method=args.method, **table), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
