"""``egovip compare`` on two tiny clips, every method, with the shipped weights."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from egovip.cli import main
from egovip.compare import ALL_METHODS, expand_motions, findings
from egovip.errors import InputError


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    code = main(["compare", "--motions", "wave", "kick", "--seconds", "1", "--out", str(out),
                 "--lod", "low", "--seed", "3"])
    assert code == 0
    return out


def test_compare_writes_tables_findings_and_plots(compared):
    report = json.loads((compared / "report.json").read_text())
    assert report["clips"] == ["wave", "kick"]
    assert list(report["methods"]) == list(ALL_METHODS)
    for m, r in report["methods"].items():
        assert r["frames"] == 60, m  # 2 clips x 1 s x 30 fps
        assert r["position_cm"]["total"]["count"] > 0
    with open(compared / "table2.csv") as f:
        rows = list(csv.reader(f))
    assert [r[0] for r in rows[1:]] == list(ALL_METHODS)
    for m in ALL_METHODS:
        assert (compared / f"table4_{m}.csv").is_file() and (compared / f"table5_{m}.csv").is_file()
    text = (compared / "findings.md").read_text()
    assert "ours8 <= ours" in text and "HG3D's outside-FoV" in text and "DIP has the highest" in text
    for name in ("error_over_time", "per_joint", "per_bone", "distribution"):
        assert (compared / "plots" / f"{name}.png").stat().st_size > 5000
    # the numbers in the tables are the report's
    ours = report["methods"]["ours"]["position_cm"]["total"]["mean"]
    assert f"{ours:.2f}" in (compared / "tables.md").read_text()


def test_compare_rerun_reuses_finished_work(compared):
    result = compared / "results" / "wave" / "ours.npz"
    capture = compared / "captures" / "wave" / "capture.json"
    before = (result.stat().st_mtime_ns, capture.stat().st_mtime_ns)
    assert main(["compare", "--motions", "wave", "kick", "--seconds", "1", "--out", str(compared),
                 "--lod", "low", "--seed", "3"]) == 0
    assert (result.stat().st_mtime_ns, capture.stat().st_mtime_ns) == before


def test_compare_recomputes_a_result_made_with_another_configuration(compared):
    """A cached result is reused only if its saved configuration is the one this run uses."""
    from egovip.pipeline import load_result, save_result

    stale = compared / "results" / "wave" / "ours.npz"
    kept = compared / "results" / "wave" / "ours8.npz"
    res = load_result(stale)
    res.config["reconstructor"]["orient_mirror"] = not res.config["reconstructor"]["orient_mirror"]
    save_result(res, stale)
    before = (stale.stat().st_mtime_ns, kept.stat().st_mtime_ns)
    assert main(["compare", "--motions", "wave", "kick", "--seconds", "1", "--out", str(compared),
                 "--lod", "low", "--seed", "3"]) == 0
    assert stale.stat().st_mtime_ns != before[0] and kept.stat().st_mtime_ns == before[1]
    from egovip.compare import cached_result_is_current

    assert cached_result_is_current(load_result(stale), "ours")


def test_compare_redoes_detections_and_results_of_retrained_weights(compared, tmp_path,
                                                                    monkeypatch):
    """A detector retrained under the same file name (here: its card changed) makes the
    cached detections and the ``ours`` / ``ours8`` results stale; HG3D's and DIP's stay."""
    import shutil

    import egovip.pipeline as pipeline
    from egovip.pipeline import load_result

    shipped = pipeline.default_detector_path("ours")
    model = tmp_path / shipped.name
    shutil.copy(shipped, model)
    card = json.loads(shipped.with_suffix(".json").read_text())
    card["note"] = "retrained"
    model.with_suffix(".json").write_text(json.dumps(card))
    original = pipeline.default_detector_path
    monkeypatch.setattr(pipeline, "default_detector_path",
                        lambda method: model if method != "hg3d" else original(method))
    res = compared / "results" / "kick"
    files = {n: res / n for n in ("det_fast.npz", "ours.npz", "ours8.npz", "det_hg3d.npz",
                                  "hg3d.npz", "dip.npz")}
    before = {n: f.stat().st_mtime_ns for n, f in files.items()}
    assert main(["compare", "--motions", "wave", "kick", "--seconds", "1", "--out", str(compared),
                 "--lod", "low", "--seed", "3"]) == 0
    changed = {n for n, f in files.items() if f.stat().st_mtime_ns != before[n]}
    assert changed == {"det_fast.npz", "ours.npz", "ours8.npz"}
    from egovip.compare import method_weights
    from egovip.vision.detector import load_detections

    assert load_detections(files["det_fast.npz"]).detector == method_weights("ours")["detector"]
    assert load_result(files["ours.npz"]).config["weights"] == method_weights("ours")
    assert method_weights("ours")["detector"].startswith("detector_fast@")


def test_findings_are_checked_not_asserted():
    def rep(tot, occ, out, std, ori):
        by = {"total": {"mean": tot, "std": std, "count": 1}, "visible": {"mean": 1.0, "std": 1, "count": 1},
              "occluded": {"mean": occ, "std": 1, "count": 1}, "outside": {"mean": out, "std": 1, "count": 1}}
        ob = {k: {"mean": ori, "std": 1, "count": 1} for k in ("total", "visible", "occluded", "outside")}
        return {"position_cm": by, "orientation_deg": ob}

    good = {"hg3d": rep(4, 6, 18, 4, 20), "dip": rep(6, 10, 13, 5, 18), "ours": rep(3, 5, 5, 2, 11),
            "ours8": rep(3, 5, 4, 1, 9)}
    text = findings(good)
    assert "not reproduced" not in text and text.count("**reproduced**") >= 8
    bad = dict(good, ours8=rep(9, 9, 9, 1, 30))
    assert "ours8 <= ours: **not reproduced**" in findings(bad)


def test_compare_rejects_unknown_motions_and_methods(tmp_path):
    with pytest.raises(InputError, match="neither a motion file"):
        expand_motions(["no_such_motion"])
    assert main(["compare", "--motions", "wave", "--out", str(tmp_path), "--methods", "magic"]) == 2


def test_a_kept_capture_of_another_body_is_refused_before_anything_is_rewritten(tmp_path):
    """``egovip compare`` reuses the captures in its output folder; one made with another
    seed or other shape ranges would be another body, so the run stops in one line and the
    folder's compare.json stays as it was."""
    from egovip.compare import CompareConfig, run_compare

    cap = tmp_path / "captures" / "walk"
    cap.mkdir(parents=True)
    (tmp_path / "compare.json").write_text('{"kept": true}')
    for made, cfg in [({"seed": 5}, {"seed": 0}),
                      ({"seed": 0, "shape_ranges": {"weight": [0.8, 0.9]}}, {"seed": 0}),
                      ({"seed": 0}, {"seed": 0, "shape_ranges": {"weight": (0.8, 0.9)}})]:
        (cap / "capture.json").write_text(json.dumps({"source": {"config": made}}))
        with pytest.raises(InputError, match=r"was made with seed .* use another --out"):
            run_compare(CompareConfig(motions=("walk",), out=str(tmp_path), methods=("ours",),
                                      **cfg))
        assert json.loads((tmp_path / "compare.json").read_text()) == {"kept": True}


def _benchmark_module(name: str = "ablate_pipeline"):
    """A script of benchmarks/ (not part of the package), imported as a module."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_ablate_module = _benchmark_module


def test_ablation_tool_reproduces_compare_and_its_oracle_helps(compared, tmp_path):
    ab = _ablate_module()
    report = json.loads((compared / "report.json").read_text())["methods"]["ours"]
    base = ab.run_variant(compared, "base", "ours", "det_fast")
    # the same captures, detections and configuration as compare's ours
    assert base["position_cm"]["total"] == pytest.approx(report["position_cm"]["total"]["mean"],
                                                         abs=0.011)
    # the shipped network named explicitly is the default one
    from egovip.pipeline import default_orient_path

    named = ab.run_variant(compared, "base", "ours", "det_fast",
                           orient_net=str(default_orient_path()))
    assert named == base
    # true upper bones: those four bones' errors vanish, so the bone mean must fall
    oracle = ab.run_variant(compared, "oracle-upper", "ours", "det_fast")
    assert oracle["orientation_deg"]["total"] < base["orientation_deg"]["total"] - 0.5
    # true upper arms only / thighs only: each lowers it, neither as much as all four
    for part in ("oracle-arms", "oracle-thighs"):
        half = ab.run_variant(compared, part, "ours", "det_fast")["orientation_deg"]["total"]
        assert oracle["orientation_deg"]["total"] < half < base["orientation_deg"]["total"], part
    # a fraction of the way to the truth: 0 is the network, 1 the oracle, 0.5 between
    full = ab.run_variant(compared, "oracle-thighs", "ours", "det_fast")
    assert ab.run_variant(compared, "oracle-thighs=0", "ours", "det_fast") == base
    assert ab.run_variant(compared, "oracle-thighs=1", "ours", "det_fast") == full
    mid = ab.run_variant(compared, "oracle-thighs=0.5", "ours", "det_fast")["orientation_deg"]
    assert full["orientation_deg"]["total"] < mid["total"] < base["orientation_deg"]["total"]
    for bad in ("oracle-thighs=2", "oracle-thighs=x", "oracle-rw=0.5"):
        with pytest.raises(SystemExit, match="fraction"):
            ab.run_variant(compared, bad, "ours", "det_fast")
    # the network's mirror pass gives another estimate
    assert ab.run_variant(compared, "mirror", "ours", "det_fast") != base
    with pytest.raises(SystemExit, match="orientation network not found"):
        ab.main([str(compared), "--orient-net", str(tmp_path / "missing.onnx")])
    # one clip left out: that clip's own figure from compare's report
    wave = json.loads((compared / "report.json").read_text())["per_clip_position_cm"]["wave"]["ours"]
    only = ab.run_variant(compared, "base", "ours", "det_fast", skip_clips=("kick",))
    assert only["position_cm"]["total"] == pytest.approx(wave["mean"], abs=0.011)
    with pytest.raises(SystemExit, match="no capture named"):
        ab.main([str(compared), "--skip-clips", "nope"])
    with pytest.raises(SystemExit, match="unknown variant"):
        ab.run_variant(compared, "base+magic", "ours", "det_fast")


def test_ablation_true_pixels_or_ranges_of_some_joints(compared):
    """``--gt-part``: only the pixels (or only the ranges) of the chosen joints become the
    truth, the rest of the detections and the network's visibility stay as detected, and the
    headset-frame points follow the camera model."""
    import numpy as np

    from egovip import capture as capture_io
    from egovip.fusion.multiview import backproject
    from egovip.vision.detector import GroundTruthDetector, detect_capture, load_detections

    ab = _ablate_module()
    clip = compared / "captures" / "wave"
    cap = capture_io.load(clip)
    truth = detect_capture(cap, GroundTruthDetector(), progress=False)
    hips = ab.joint_indices("hips")
    others = [j for j in range(13) if j not in hips]
    for part in ("px", "depth"):
        det0 = load_detections(clip.parent.parent / "results" / "wave" / "det_fast.npz")
        det = ab.with_true_joints(load_detections(clip.parent.parent / "results" / "wave"
                                                  / "det_fast.npz"), truth, hips, part, cap.rig)
        took, kept = ("px", "depth") if part == "px" else ("depth", "px")
        np.testing.assert_array_equal(getattr(det, took)[:, :, hips],
                                      getattr(truth, took)[:, :, hips])
        np.testing.assert_array_equal(getattr(det, kept), getattr(det0, kept))
        np.testing.assert_array_equal(det.visible, det0.visible)
        np.testing.assert_array_equal(det.px[:, :, others], det0.px[:, :, others])
        np.testing.assert_array_equal(det.depth[:, :, others], det0.depth[:, :, others])
        for v, name in enumerate(("left", "right")):
            expect = backproject(cap.rig.camera(name), det.px[:, v, hips], det.depth[:, v, hips])
            np.testing.assert_allclose(det.p_head[:, v, hips], expect, atol=1e-9)
        # the true pixels at the detected ranges: each hip point lies on its true ray
        if part == "px":
            cam = cap.rig.camera("left")
            T = cam.T_head_cam
            c = T[:3, 3]
            ray = (det.p_head[:, 0, hips] - c) / det.depth[:, 0, hips, None]
            true_ray = (truth.p_head[:, 0, hips] - c) / truth.depth[:, 0, hips, None]
            np.testing.assert_allclose(ray, true_ray, atol=1e-6)
    base = ab.run_variant(compared, "base", "ours", "det_fast")
    px = ab.run_variant(compared, "base", "ours", "det_fast", gt_joints="hips", gt_part="px")
    assert px != base
    with pytest.raises(SystemExit, match="--gt-part must be one of"):
        ab.with_true_joints(det0, truth, hips, "colour", cap.rig)
    with pytest.raises(SystemExit, match="needs --gt-joints"):
        ab.main([str(compared), "--gt-part", "px"])


def test_ablation_detections_cache_follows_the_model_and_its_card(tmp_path):
    """A refitted wearer-scale correction (in the card) or retrained weights under the same
    file name must not reuse detections cached for the old ones."""
    ab = _ablate_module()
    model = tmp_path / "det.onnx"
    model.write_bytes(b"weights-1")
    model.with_suffix(".json").write_text('{"depth_scale": 1}')
    p1 = ab.detections_cache_path(tmp_path, "clip", model)
    assert p1 == ab.detections_cache_path(tmp_path, "clip", model)
    model.with_suffix(".json").write_text('{"depth_scale": 2}')
    p2 = ab.detections_cache_path(tmp_path, "clip", model)
    model.write_bytes(b"weights-2")
    p3 = ab.detections_cache_path(tmp_path, "clip", model)
    assert len({p1, p2, p3}) == 3 and p1.parent == tmp_path / "results" / "clip"
    assert p1.name.startswith("det_det-")


def test_weights_digest_names_the_file_and_card_and_refuses_a_missing_file(tmp_path):
    from egovip.paths import weights_digest

    model = tmp_path / "net.onnx"
    model.write_bytes(b"w")
    a = weights_digest(model)
    model.with_suffix(".json").write_text("{}")
    b = weights_digest(model)
    assert a.startswith("net@") and b.startswith("net@") and a != b
    assert weights_digest(model) == b
    with pytest.raises(InputError, match="weights file not found"):
        weights_digest(tmp_path / "missing.onnx")


def test_paper_mix_fits_the_papers_rows_and_reweights_a_comparison(compared):
    """benchmarks/paper_mix.py: one visibility mix reproduces all four of the paper's table-2
    totals, each method's own mix reproduces its total here, and the re-weighted total is the
    class means under the paper's mix."""
    pm = _benchmark_module("paper_mix")
    mix, resid = pm.paper_mix()
    assert mix.sum() == pytest.approx(1.0) and np.all(mix >= 0)
    for name, (tot, vis, occ, out) in pm.PAPER_TABLE2_CM.items():
        assert mix @ [vis, occ, out] == pytest.approx(tot, abs=0.005), name
        assert abs(resid[name]) < 0.005
    report = json.loads((compared / "report.json").read_text())
    res = pm.analyse(report, "report.json")
    for name, r in res["methods"].items():
        f = np.array([r["class_fraction"][c] for c in pm.CLASSES])
        m = np.array([r["class_mean_cm"][c] for c in pm.CLASSES], float)
        ok = np.isfinite(m) & (f > 0)
        assert f.sum() == pytest.approx(1.0)
        assert f[ok] @ m[ok] == pytest.approx(r["total_cm"], rel=1e-6), name
        w = np.where(np.isfinite(m), mix, 0.0)
        assert r["total_with_paper_mix_cm"] == pytest.approx(
            (w / w.sum()) @ np.nan_to_num(m), rel=1e-9)
        for joint in ("knee", "ankle"):
            assert 0.0 <= r["legs"][joint]["visible_fraction"] <= 1.0
    assert res["methods"]["ours"]["legs"]["knee"]["paper_visible_fraction"] == pytest.approx(
        (5.40 - 5.32) / (5.56 - 5.32))
    with pytest.raises(InputError, match="methods"):
        pm.analyse({"clips": []}, "x.json")


def test_startup_table_matches_the_report_and_splits_it_by_frame(compared):
    """benchmarks/startup.py: from frame 0 the figures are compare's own report.json (another
    code path: summarize); the bins' frame-weighted means add up to it; the frames from S on
    are the last bin; starts past every capture and missing results are one-line errors."""
    su = _benchmark_module("startup")
    report = json.loads((compared / "report.json").read_text())
    for method, r in report["methods"].items():
        t = su.startup_table(su.load_errors(compared, method), [0, 10])
        first = t["from_frame"][0]
        assert first["position_cm"] == pytest.approx(r["position_cm"]["total"]["mean"], rel=1e-9)
        assert first["frames"] == 2 * 30  # two 1 s clips at 30 fps
        if r["position_cm"]["total"]["missing"] == 0:
            b0, b1 = t["bins"]["0-10"], t["bins"]["10-end"]
            assert b0["frames"] + b1["frames"] == first["frames"]
            mixed = (b0["frames"] * b0["position_cm"] + b1["frames"] * b1["position_cm"]) \
                / first["frames"]
            assert mixed == pytest.approx(first["position_cm"], rel=1e-9)
            assert b1 == t["from_frame"][10]
        shares = [first[f"{c}_share"] for c in su.CLASSES]
        assert sum(shares) == pytest.approx(1.0)
    errors = su.load_errors(compared, "ours")
    with pytest.raises(InputError, match="past every capture"):
        su.startup_table(errors, [0, 30])
    with pytest.raises(InputError, match="increasing"):
        su.startup_table(errors, [10, 5])
    with pytest.raises(InputError, match="no nope result"):
        su.load_errors(compared, "nope")
