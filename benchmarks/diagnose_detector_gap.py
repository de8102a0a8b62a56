"""How much of the reconstruction error is the detector's (docs/results.md).

Runs ``ours`` and ``ours8`` on the captures of an ``egovip compare`` folder with detections
made from the ground truth (the true visibility, 2 px and 2 cm noise: a detector that reports
what the cameras see) instead of the network, everything else unchanged, and writes
``diagnostics.json`` there::

    .venv/bin/python benchmarks/diagnose_detector_gap.py build/compare

The same runs as ``ablate_pipeline.py build/compare --detections gt --variants base`` for
each method.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablate_pipeline import run_variant


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("compare_dir", type=Path)
    args = ap.parse_args(argv)
    out = {}
    for method in ("ours", "ours8"):
        out[method] = run_variant(args.compare_dir, "base", method, "gt")
        sys.stdout.write(f"{method} with ground-truth detections: {json.dumps(out[method])}\n")
    (args.compare_dir / "diagnostics.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
