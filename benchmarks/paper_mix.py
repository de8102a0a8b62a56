"""How much of the gap to the paper's total is the visibility mix of the test data?

The paper's table 2 gives, per method, the mean position error over all joint-frames and over
the visible, occluded and outside-FoV ones. A total is the class means weighted by the class
fractions, ``tot = f_vis vis + f_occ occ + f_out out``, and all four methods were scored on the
same Ego-VIP frames, so the four rows share one mix. This script recovers that mix by least
squares over the four rows (two unknowns, ``f_occ = 1 - f_vis - f_out``), prints how well it
fits each row, and then, for a comparison of this project (``egovip compare``'s
``report.json``), each method's own mix, its class means, its total and the total its class
means would give under the paper's mix. The knees and ankles are never outside the paper's
field of view, so table 4 gives their visible fractions directly; they are printed beside
this project's.

    .venv/bin/python benchmarks/paper_mix.py build/compare_all/report.json [--json OUT]

Reading it: the re-weighted total compares the method with the paper's joint by visibility
class rather than the test sets' visibility; it is not the issue's measure (the total on these
captures), and nothing is tuned on it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from egovip.errors import InputError, load_json

#: The paper's table 2, position error means (cm): total, visible, occluded, outside.
PAPER_TABLE2_CM = {
    "hg3d": (3.69, 2.67, 6.18, 18.34),
    "dip": (6.06, 4.33, 10.52, 13.66),
    "ours": (3.33, 2.46, 5.60, 5.50),
    "ours8": (3.17, 2.44, 5.08, 4.50),
}
#: The paper's table 4 (ours), knees and ankles: total, visible, occluded (cm).
PAPER_TABLE4_LEGS_CM = {"knee": (5.40, 5.56, 5.32), "ankle": (6.32, 6.53, 6.28)}
CLASSES = ("visible", "occluded", "outside")


def paper_mix() -> tuple[np.ndarray, dict[str, float]]:
    """The class fractions (visible, occluded, outside) that fit the paper's four rows best,
    and each row's residual (cm)."""
    A, b = [], []
    for tot, vis, occ, out in PAPER_TABLE2_CM.values():
        A.append([vis - occ, out - occ])
        b.append(tot - occ)
    A, b = np.array(A), np.array(b)
    (f_vis, f_out), *_ = np.linalg.lstsq(A, b, rcond=None)
    resid = A @ np.array([f_vis, f_out]) - b
    return (np.array([f_vis, 1.0 - f_vis - f_out, f_out]),
            {m: float(r) for m, r in zip(PAPER_TABLE2_CM, resid)})


def leg_visible_fraction(tot: float, vis: float, occ: float) -> float:
    return (tot - occ) / (vis - occ)


def analyse(report: dict, source: str) -> dict:
    mix, resid = paper_mix()
    out: dict = {"paper_mix": dict(zip(CLASSES, mix.tolist())), "paper_fit_residual_cm": resid,
                 "methods": {}}
    methods = report.get("methods")
    if not isinstance(methods, dict) or not methods:
        raise InputError(source, "has no 'methods' (is it egovip compare's report.json?)")
    for name, m in methods.items():
        try:
            pos = m["position_cm"]
            frac = np.array([float(m["class_fraction"][c]) for c in CLASSES])
        except (KeyError, TypeError):
            raise InputError(source, f"method {name!r} has no position_cm / class_fraction") from None
        means = np.array([pos[c]["mean"] if pos[c]["mean"] is not None else np.nan
                          for c in CLASSES], float)
        ok = np.isfinite(means)
        w = mix[ok] / mix[ok].sum()
        row = {"class_fraction": dict(zip(CLASSES, frac.tolist())),
               "class_mean_cm": dict(zip(CLASSES, means.tolist())),
               "total_cm": float(pos["total"]["mean"]),
               "total_with_paper_mix_cm": float(w @ means[ok])}
        if name in PAPER_TABLE2_CM:
            row["paper_total_cm"] = PAPER_TABLE2_CM[name][0]
        legs = {}
        for joint in ("knee", "ankle"):
            counts = [sum(m["per_joint_cm"][f"{s}_{joint}"][c]["count"] for s in "lr")
                      for c in CLASSES]
            legs[joint] = {"visible_fraction": counts[0] / max(sum(counts), 1)}
            if name == "ours":
                legs[joint]["paper_visible_fraction"] = leg_visible_fraction(
                    *PAPER_TABLE4_LEGS_CM[joint])
        row["legs"] = legs
        out["methods"][name] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", help="egovip compare's report.json")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    try:
        res = analyse(load_json(Path(args.report), "comparison report"), args.report)
    except InputError as e:
        sys.stderr.write(f"paper_mix: error: {e}\n")
        return 2
    mix = res["paper_mix"]
    lines = ["The paper's visibility mix (fitted to its table 2's four rows): "
             + ", ".join(f"{c} {100 * v:.1f} %" for c, v in mix.items())
             + "; residuals " + ", ".join(f"{m} {r:+.3f}" for m, r in
                                          res["paper_fit_residual_cm"].items()) + " cm", "",
             "| method | mix here (vis / occ / out %) | class means cm | total cm | with the "
             "paper's mix | paper | knees / ankles seen here (paper) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in res["methods"].items():
        f, mn = r["class_fraction"], r["class_mean_cm"]
        legs = r["legs"]
        seen = " / ".join(f"{100 * legs[j]['visible_fraction']:.1f} %"
                          + (f" ({100 * legs[j]['paper_visible_fraction']:.0f} %)"
                             if "paper_visible_fraction" in legs[j] else "")
                          for j in ("knee", "ankle"))
        lines.append(f"| {name} | {' / '.join(f'{100 * f[c]:.1f}' for c in CLASSES)} | "
                     f"{' / '.join(f'{mn[c]:.2f}' for c in CLASSES)} | {r['total_cm']:.2f} | "
                     f"{r['total_with_paper_mix_cm']:.2f} | "
                     f"{r.get('paper_total_cm', float('nan')):.2f} | {seen} |")
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
