"""``egovip compare``: every method on the same held-out test captures (paper section 5).

For each motion (a BVH/AMC file, a folder of them, or a built-in name) it synthesizes one
8-IMU capture with a random body (seeded: ``seed + clip index``), runs the methods (``hg3d``,
``dip``, ``ours``, ``ours8``), pools the per-frame errors over all clips and writes

* ``tables.md``: table 2 for all methods, tables 4 and 5 per method (Markdown),
* ``table2.csv``, ``table4_<method>.csv``, ``table5_<method>.csv``,
* ``report.json``: every method's full report (``egovip eval --json`` format) and the clips,
* ``findings.md``: the paper's claims checked one by one against these numbers,
* ``plots/``: error over time per method for one clip, per-joint and per-bone bars by
  visibility class, the distribution of errors per method,

and prints table 2. Re-running reuses finished captures, detections and results (delete a file
to recompute it); a result whose saved configuration is not the one this run would use (a
default changed since), or that was made with other weights (``method_weights``: the
detector, orientation network or DIP file and its model card, by content, so a network
retrained under the same file name counts as other weights), is recomputed
(``cached_result_is_current``), and so are cached detections of another detector. ``ours``
and ``ours8`` share one detector pass per capture.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egovip.errors import InputError, load_json
from egovip.evaluate import (
    BONE_GROUPS,
    CLASSES,
    JOINT_GROUPS,
    frame_errors,
    markdown_table,
    summarize,
    table2_rows,
)

log = logging.getLogger(__name__)

ALL_METHODS = ("hg3d", "dip", "ours", "ours8")
_MOTION_EXT = (".bvh", ".amc")


@dataclass(frozen=True)
class CompareConfig:
    """Settings of one comparison (saved as ``compare.json`` in the output folder)."""

    motions: tuple[str, ...]
    out: str
    seconds: float | None = None
    """Seconds per clip (None: the whole file, or 8 s for a built-in motion)."""
    seed: int = 0
    methods: tuple[str, ...] = ALL_METHODS
    image_format: str = "jpg"
    lod: str = "full"
    threads: int = 2
    time_plot_clip: str | None = None
    """The clip of the error-over-time plot (default: the first)."""
    shape_ranges: dict | None = None
    """``{phenotype: (lo, hi)}`` for the captures' random bodies (``Shape.random``), e.g. a
    held-out set of heavy bodies; None: the adult ranges."""

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in ALL_METHODS]
        if bad:
            raise InputError("--methods", f"unknown {', '.join(bad)}; choose from {', '.join(ALL_METHODS)}")
        if not self.motions:
            raise InputError("--motions", "no motions given")
        if self.shape_ranges is not None:
            from egovip.body.anny_model import check_shape_ranges

            object.__setattr__(self, "shape_ranges",
                               check_shape_ranges(self.shape_ranges, "--shape-range") or None)


@dataclass
class ClipRun:
    name: str
    capture: Path
    results: dict[str, Path] = field(default_factory=dict)


def expand_motions(items) -> list[str]:
    """Folders -> their motion files (sorted); files and built-in names as given."""
    from egovip.motion.procedural import list_builtin

    builtin = {name for name, _ in list_builtin()}
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in _MOTION_EXT)
            if not files:
                raise InputError(p, "folder holds no .bvh or .amc motion files")
            out += [str(f) for f in files]
        elif p.is_file() or item in builtin:
            out.append(str(item))
        else:
            raise InputError(item, "neither a motion file, a folder of them, nor a built-in motion "
                             "(egovip motion list)")
    return out


def _clip_name(motion: str) -> str:
    p = Path(motion)
    return p.stem if p.suffix else motion


def _check_kept_capture(folder: Path, cfg: CompareConfig, index: int) -> None:
    """A capture already in the output folder is reused only if it was made with this
    comparison's body seed and shape ranges; otherwise InputError (one line), since its body
    would silently not be the one asked for."""
    from egovip.body.anny_model import check_shape_ranges

    doc = load_json(folder / "capture.json", "capture.json")
    src = doc.get("source", {}) if isinstance(doc, dict) else {}
    made = src.get("config", {}) if isinstance(src, dict) else {}
    seed, ranges = made.get("seed"), check_shape_ranges(made.get("shape_ranges"), str(folder))
    if seed != cfg.seed + index or ranges != (cfg.shape_ranges or {}):
        raise InputError(folder, f"was made with seed {seed} and shape ranges {ranges or None}, "
                         f"not seed {cfg.seed + index} and {cfg.shape_ranges}; use another --out")


def _make_capture(motion: str, folder: Path, cfg: CompareConfig, index: int) -> Path:
    if (folder / "capture.json").exists():
        return folder
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    motion_obj = load_any(motion, seconds=cfg.seconds or 8.0, seed=cfg.seed + index)
    synthesize(motion_obj, folder,
               SynthConfig(seconds=cfg.seconds, seed=cfg.seed + index, imus=8,
                           image_format=cfg.image_format, lod=cfg.lod,
                           shape_ranges=cfg.shape_ranges))
    return folder


def method_weights(method: str) -> dict[str, str]:
    """The shipped weights a method's results depend on, each named by
    ``egovip.paths.weights_digest`` (file stem and hash of the file and its card)."""
    from egovip.paths import weights_digest
    from egovip.pipeline import default_detector_path, default_orient_path

    if method == "dip":
        from egovip.baselines.dip import default_dip_path

        return {"dip": weights_digest(default_dip_path())}
    out = {"detector": weights_digest(default_detector_path(method))}
    if method == "ours":
        out["orient_net"] = weights_digest(default_orient_path())
    return out


def _detections(cap, path: Path, model: Path, threads: int):
    """The cached detections of ``model`` on a capture (their ``detector`` field holds the
    model's ``weights_digest``), made afresh if missing or made by other weights."""
    from egovip.paths import weights_digest
    from egovip.vision.detector import Detector, detect_capture, load_detections, save_detections

    tag = weights_digest(model)
    if path.exists():
        det = load_detections(path)
        if det.detector == tag:
            return det
        log.info("%s: made by %s, not %s: detecting again", path, det.detector, tag)
    det = dataclasses.replace(detect_capture(cap, Detector.from_file(model, threads=threads)),
                              detector=tag)
    save_detections(path, det)
    return det


def run_method(cap, method: str, clip_dir: Path, threads: int = 2):
    """One method on one capture (detections cached in the clip folder)."""
    from egovip.pipeline import ReconstructorConfig, default_detector_path, reconstruct

    if method == "dip":
        from egovip.baselines.dip import reconstruct_dip

        return reconstruct_dip(cap)
    det_name = "det_hg3d.npz" if method == "hg3d" else "det_fast.npz"
    det = _detections(cap, clip_dir / det_name, default_detector_path(method), threads)
    return reconstruct(cap, ReconstructorConfig(method=method), detections=det, progress=False)


def _stamp_weights(result, method: str):
    """Record ``method_weights`` in the result's config (what ``cached_result_is_current``
    checks)."""
    config = dict(result.config) if isinstance(result.config, dict) else {}
    config["weights"] = method_weights(method)
    result.config = config
    return result


def cached_result_is_current(result, method: str) -> bool:
    """A result file of an earlier run can be reused only if it was made with the weights
    (``method_weights``) and the configuration (``ReconstructorConfig(method)``; DIP has no
    other) this run would use: a cached ``ours`` from before a retraining or a change of a
    default is recomputed, not silently mixed into the tables."""
    config = result.config if isinstance(result.config, dict) else {}
    if config.get("weights") != method_weights(method):
        return False
    if method == "dip":
        return True
    from egovip.pipeline import ReconstructorConfig

    expected = json.loads(json.dumps(ReconstructorConfig(method=method).to_dict()))
    return config.get("reconstructor") == expected


def run_compare(cfg: CompareConfig) -> dict:
    """Captures, results, tables, findings and plots; returns ``report.json``'s content."""
    from tqdm import tqdm

    from egovip import capture as capture_io
    from egovip.pipeline import load_result, save_result

    out = Path(cfg.out)
    motions = expand_motions(cfg.motions)
    names = [_clip_name(m) for m in motions]
    if len(set(names)) != len(names):
        raise InputError("--motions", "two motions have the same name")
    for i, name in enumerate(names):  # before anything in the folder is rewritten
        if (out / "captures" / name / "capture.json").exists():
            _check_kept_capture(out / "captures" / name, cfg, i)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    clips: list[ClipRun] = []
    for i, (motion, name) in enumerate(tqdm(list(zip(motions, names, strict=True)),
                                            desc="captures", unit="clip")):
        clips.append(ClipRun(name, _make_capture(motion, out / "captures" / name, cfg, i)))
    errors: dict[str, list] = {m: [] for m in cfg.methods}
    per_clip: dict[str, dict[str, dict]] = {}
    time_series: dict[str, np.ndarray] = {}
    plot_clip = cfg.time_plot_clip or names[0]
    jobs = [(c, m) for c in clips for m in cfg.methods]
    for clip, method in tqdm(jobs, desc="methods", unit="run"):
        cap = capture_io.load(clip.capture)
        res_dir = out / "results" / clip.name
        res_dir.mkdir(parents=True, exist_ok=True)
        path = res_dir / f"{method}.npz"
        result = load_result(path) if path.exists() else None
        if result is not None and not cached_result_is_current(result, method):
            log.info("%s: %s was made with other weights or another configuration: "
                     "recomputing", clip.name, path.name)
            result = None
        if result is None:
            result = _stamp_weights(run_method(cap, method, res_dir, cfg.threads), method)
            save_result(result, path)
        clip.results[method] = path
        fe = frame_errors(cap.groundtruth, result, imu_sites=cap.imu.sites)
        errors[method].append(fe)
        per_clip.setdefault(clip.name, {})[method] = summarize(fe, method)["position_cm"]["total"]
        if clip.name == plot_clip:
            time_series[method] = np.nanmean(fe.position_cm, axis=1)
    reports = {m: summarize(errors[m], m, clips=names) for m in cfg.methods}
    report = {"config": dataclasses.asdict(cfg), "clips": names, "methods": reports,
              "per_clip_position_cm": per_clip}
    report["detectors"] = detector_scores(out, clips)
    report["fusion_vs_triangulation"] = fusion_vs_triangulation(out, clips)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    write_tables(out, reports)
    (out / "findings.md").write_text(findings(reports))
    write_plots(out / "plots", reports, errors, time_series, plot_clip)
    return report


def detector_scores(out: Path, clips: list[ClipRun]) -> dict:
    """The detectors' own scores (paper 4.2) pooled over the clips whose detections were
    cached (``det_fast.npz`` of ours/ours8, ``det_hg3d.npz``); written to ``detectors.md``."""
    from egovip import capture as capture_io
    from egovip.vision.detector import load_detections
    from egovip.vision.evaluate import evaluate_detections_pooled

    scores = {}
    for fname, label in (("det_fast.npz", "fast (ours)"), ("det_hg3d.npz", "hg3d")):
        pairs = [(capture_io.load(c.capture), load_detections(out / "results" / c.name / fname))
                 for c in clips if (out / "results" / c.name / fname).exists()]
        if pairs:
            scores[label] = evaluate_detections_pooled(pairs, label)
    if not scores:
        return {}

    def f(d, key="mean", digits=2):
        v = None if d is None else d.get(key)
        return "-" if v is None else f"{v:.{digits}f}"

    lines = ["# Detectors on the comparison clips", "",
             "Visible joints (true positives): 3D error in the headset frame, 2D error, depth "
             "error; visibility precision / recall / F1 over (frame, view, joint); the network's "
             "guesses for truly occluded and outside-FoV joints, reported visible or not.", "",
             "| detector | 3D cm | 2D px | depth cm | precision | recall | F1 | occluded 3D cm | "
             "outside 3D cm | occluded reported | outside reported |", "|" + "---|" * 11]
    for label, sc in scores.items():
        v, rep = sc.visibility, sc.reported_visible or {}
        lines.append(f"| {label} | {f(sc.visible_3d_cm)} | {f(sc.visible_2d_px)} | "
                     f"{f(sc.depth_cm)} | {f(v, 'precision', 3)} | {f(v, 'recall', 3)} | "
                     f"{f(v, 'f1', 3)} | {f(sc.occluded_all_3d_cm)} | {f(sc.outside_all_3d_cm)} | "
                     f"{f(rep, 'occluded', 3)} | {f(rep, 'outside', 3)} |")
    for label, sc in scores.items():
        lines += ["", f"## {label}: per joint", "",
                  "| joint | 3D cm | 2D px | depth cm | precision | recall | F1 |",
                  "|---|---|---|---|---|---|---|"]
        for j, s in sc.per_joint.items():
            v = s["visibility"]
            lines.append(f"| {j} | {f(s['visible_3d_cm'])} | {f(s['visible_2d_px'])} | "
                         f"{f(s['depth_cm'])} | {f(v, 'precision', 3)} | {f(v, 'recall', 3)} | "
                         f"{f(v, 'f1', 3)} |")
    (out / "detectors.md").write_text("\n".join(lines) + "\n")
    return {label: sc.as_dict() for label, sc in scores.items()}


def fusion_vs_triangulation(out: Path, clips: list[ClipRun]) -> dict:
    """Paper figure 7: the multi-view step of 4.3 against direct triangulation of the same
    detections (``det_fast.npz``), on the joints both estimate in a frame, per joint class
    (cm); written to ``fusion.md``."""
    from egovip import capture as capture_io
    from egovip.evaluate import joint_classes
    from egovip.fusion import DetectionFrame, MultiViewFusion, triangulate_direct
    from egovip.vision.detector import load_detections

    err_mv, err_tri, cls_all = [], [], []
    for c in clips:
        path = out / "results" / c.name / "det_fast.npz"
        if not path.exists():
            continue
        cap = capture_io.load(c.capture)
        det = load_detections(path)
        cams = [cap.rig.camera(v) for v in ("left", "right")]
        fusion = MultiViewFusion(cap.rig)
        gt = cap.groundtruth["joints"]
        for t in range(cap.n_frames):
            d = DetectionFrame(px=det.px[t], depth=det.depth[t], conf=det.conf[t],
                               visible=det.visible[t], p_head=det.p_head[t])
            mv = fusion.step(d, cap.T_world_head[t])
            tri = triangulate_direct(d, cams)
            both = mv.valid & tri.valid
            e_mv = np.where(both, np.linalg.norm(mv.joints_world - gt[t], axis=-1), np.nan)
            e_tri = np.where(both, np.linalg.norm(tri.world(cap.T_world_head[t]) - gt[t], axis=-1),
                             np.nan)
            err_mv.append(e_mv * 100)
            err_tri.append(e_tri * 100)
        cls_all.append(joint_classes(cap.groundtruth["visibility"]))
    if not err_mv:
        return {}
    mv, tri, cls = np.array(err_mv), np.array(err_tri), np.concatenate(cls_all)

    def st(x):
        x = x[np.isfinite(x)]
        return {"mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
                "count": int(x.size)} if x.size else {"mean": None, "median": None, "p95": None, "count": 0}

    res = {"multiview": st(mv), "triangulation": st(tri),
           "by_class": {CLASSES[k]: {"multiview": st(mv[cls == k]), "triangulation": st(tri[cls == k])}
                        for k in range(len(CLASSES))}}
    lines = ["# Multi-view fusion (4.3) against direct triangulation (figure 7)", "",
             "The same `fast` detections, joints both estimate in a frame (cm).", "",
             "| | multi-view mean | median | p95 | triangulation mean | median | p95 | count |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in [("all", res), *res["by_class"].items()]:
        a, b = r["multiview"], r["triangulation"]
        if a["count"]:
            lines.append(f"| {name} | {a['mean']:.2f} | {a['median']:.2f} | {a['p95']:.2f} | "
                         f"{b['mean']:.2f} | {b['median']:.2f} | {b['p95']:.2f} | {a['count']} |")
    (out / "fusion.md").write_text("\n".join(lines) + "\n")
    return res


# ----------------------------------------------------------------------------- tables
def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _group_table(groups: dict) -> tuple[list[str], list[list[str]]]:
    header = ["", *[f"{s}^{c}" for c in ("tot", "vis", "occ", "out") for s in ("mu", "sigma")]]
    rows = []
    for name, by in groups.items():
        row = [name]
        for k in ("total", *CLASSES):
            s = by[k]
            row += (["N/A", "N/A"] if s["mean"] is None else [f"{s['mean']:.2f}", f"{s['std']:.2f}"])
        rows.append(row)
    return header, rows


def write_tables(out: Path, reports: dict[str, dict]) -> str:
    header, rows = table2_rows(list(reports.values()))
    _write_csv(out / "table2.csv", header, rows)
    md = ["# Comparison", "",
          "Table 2: joint position (cm) and bone orientation (deg) errors, mean and std, "
          "total / visible / occluded / outside the field of view.", "",
          markdown_table(header, rows), ""]
    for m, r in reports.items():
        h4, r4 = _group_table(r["per_joint_group_cm"])
        h5, r5 = _group_table(r["per_bone_group_deg"])
        _write_csv(out / f"table4_{m}.csv", h4, r4)
        _write_csv(out / f"table5_{m}.csv", h5, r5)
        md += [f"## {m}", "", "Table 4 (per joint, cm):", "", markdown_table(h4, r4), "",
               "Table 5 (per bone, deg):", "", markdown_table(h5, r5), ""]
        lat = r["latency_ms"]
        if lat["median"] is not None:
            md.append(f"latency median {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms; "
                      f"jitter {r['jitter']:.0f} m/s^3 (truth {r['jitter_gt']:.0f})")
            md.append("")
    text = "\n".join(md) + "\n"
    (out / "tables.md").write_text(text)
    return text


def _m(r: dict, key: str, cls: str, stat: str = "mean") -> float | None:
    return r[key][cls][stat]


def findings(reports: dict[str, dict]) -> str:
    """The paper's section 5 claims, each checked (reproduced or not) with the numbers."""
    lines = ["# The paper's findings on these clips", ""]

    def say(claim: str, ok: bool | None, detail: str) -> None:
        tag = "n/a (methods missing)" if ok is None else ("**reproduced**" if ok else "**not reproduced**")
        lines.append(f"- {claim}: {tag}. {detail}")

    have = set(reports)
    if {"ours", "hg3d", "dip"} <= have:
        o, h, d = reports["ours"], reports["hg3d"], reports["dip"]
        for key, unit, classes in (("position_cm", "cm", ("total", "occluded", "outside")),
                                   ("orientation_deg", "deg", ("total", *CLASSES))):
            for c in classes:
                vo, vh, vd = (_m(r, key, c) for r in (o, h, d))
                if None in (vo, vh, vd):
                    say(f"ours beats HG3D and DIP in {c} {key.split('_')[0]}", None,
                        "a class without samples")
                    continue
                say(f"ours beats HG3D and DIP in {c} {key.split('_')[0]}", vo < vh and vo < vd,
                    f"ours {vo:.2f}, HG3D {vh:.2f}, DIP {vd:.2f} {unit}")
    else:
        say("ours beats HG3D and DIP", None, "")
    if "hg3d" in have:
        h = reports["hg3d"]
        vis, outside = _m(h, "position_cm", "visible"), _m(h, "position_cm", "outside")
        if vis and outside:
            say("HG3D's outside-FoV position error is several times its visible error",
                outside >= 3.0 * vis, f"{outside:.2f} / {vis:.2f} cm = {outside / vis:.1f}x "
                "(paper: 18.34 / 2.67 = 6.9x; 'several' taken as >= 3x)")
    stds = {m: _m(r, "position_cm", "total", "std") for m, r in reports.items()}
    if "dip" in have and len(stds) > 1:
        worst = max(stds, key=lambda m: stds[m] or -1)
        say("DIP has the highest variance (position std)", worst == "dip",
            ", ".join(f"{m} {s:.2f}" for m, s in stds.items() if s is not None) + " cm")
    if {"ours", "ours8"} <= have:
        a, b = reports["ours8"], reports["ours"]
        tot8, tot = _m(a, "position_cm", "total"), _m(b, "position_cm", "total")
        o8, o4 = _m(a, "orientation_deg", "total"), _m(b, "orientation_deg", "total")
        say("ours8 <= ours", tot8 <= tot and o8 <= o4,
            f"position {tot8:.2f} vs {tot:.2f} cm, orientation {o8:.2f} vs {o4:.2f} deg")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- plots
def write_plots(folder: Path, reports: dict, errors: dict, time_series: dict, clip: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    methods = list(reports)
    # error over time, one clip
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for m, series in time_series.items():
        ax.plot(np.arange(len(series)) / 30.0, series, label=m, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean joint position error (cm)")
    ax.set_title(f"error over time: {clip}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "error_over_time.png", dpi=110)
    plt.close(fig)
    # per-joint / per-bone bars by class
    for key, groups, unit, fname in (("per_joint_group_cm", JOINT_GROUPS, "cm", "per_joint.png"),
                                     ("per_bone_group_deg", BONE_GROUPS, "deg", "per_bone.png")):
        fig, axes = plt.subplots(1, len(CLASSES), figsize=(13, 3.8), sharey=True)
        names = list(groups)
        width = 0.8 / max(1, len(methods))
        for ax, cls in zip(axes, CLASSES, strict=True):
            for k, m in enumerate(methods):
                vals = [reports[m][key][g][cls]["mean"] for g in names]
                vals = [np.nan if v is None else v for v in vals]
                ax.bar(np.arange(len(names)) + k * width, vals, width, label=m)
            ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=30)
            ax.set_title(cls)
        axes[0].set_ylabel(f"mean error ({unit})")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(folder / fname, dpi=110)
        plt.close(fig)
    # distributions
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, attr, unit in ((axes[0], "position_cm", "cm"), (axes[1], "orientation_deg", "deg")):
        data = []
        for m in methods:
            v = np.concatenate([getattr(e, attr).ravel() for e in errors[m]])
            data.append(v[np.isfinite(v)])
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(np.arange(1, len(methods) + 1), methods)
        ax.set_ylabel(f"error ({unit})")
        ax.set_title(f"distribution ({attr.split('_')[0]}, whiskers 1.5 IQR)")
    fig.tight_layout()
    fig.savefig(folder / "distribution.png", dpi=110)
    plt.close(fig)


def cli_compare(args) -> int:
    import sys

    from egovip.body.anny_model import parse_shape_ranges

    cfg = CompareConfig(motions=tuple(args.motions), out=args.out, seconds=args.seconds,
                        seed=args.seed, methods=tuple(args.methods.split(",")),
                        threads=args.threads, lod=args.lod,
                        shape_ranges=parse_shape_ranges(args.shape_range) or None)
    report = run_compare(cfg)
    header, rows = table2_rows(list(report["methods"].values()))
    sys.stdout.write(markdown_table(header, rows) + "\n")
    sys.stdout.write(f"wrote {Path(args.out) / 'tables.md'}, findings.md, report.json, plots/\n")
    return 0


__all__ = ["ALL_METHODS", "CompareConfig", "cli_compare", "expand_motions", "findings",
           "run_compare", "run_method"]
