"""``egovip bench``: speed of each stage, measured in one run, reported as ms and frames/s.

Stages measured today (the synthetic capture, issue 3): anny posing with skinning, the Embree
scene build, ray casting + shading of both views, the visibility labels, the IMU and headset
simulation, and the whole ``simulate`` loop. Everything runs on one thread (``torch`` and BLAS
limited to 1) so the figures are "per core".
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def _timeit(fn, n: int) -> float:
    """Median ms of ``n`` calls of ``fn``."""
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000 * float(np.median(ts))


def run_bench(frames: int = 60, json_out: str | None = None) -> str:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from egovip import skeleton as sk
    from egovip.body import BodyModel, Shape
    from egovip.motion import load_any
    from egovip.rig.headset import default_rig
    from egovip.sim.appearance import random_appearance
    from egovip.sim.camera_mesh import headless_mesh
    from egovip.sim.headset_traj import simulate_headset_trajectory
    from egovip.sim.imu import simulate_imu
    from egovip.sim.render import BodyScene, StereoRenderer
    from egovip.sim.synth import SynthConfig, _sensor_positions, simulate
    from egovip.sim.visibility import label_joints

    body = BodyModel.load()
    rest = body.rest(Shape())
    m = load_any("walk", seconds=max(frames / 30, 1.0)).retarget(rest.bone_lengths)
    T = m.n_frames
    rig = default_rig(4)
    cams = [rig.camera("left"), rig.camera("right")]
    rows: dict[str, float] = {}
    results: dict[str, dict] = {}

    posed = body.pose_batch(rest, m.root_pos, m.root_rot, m.bone_rot)
    k = iter(range(10**9))
    rows["anny pose + skinning (1 frame)"] = _timeit(
        lambda: body.pose(rest, m.root_pos[next(k) % T], m.root_rot[0], m.bone_rot[next(k) % T]), 30)
    for lod in ("full", "low"):
        mesh = body.mesh(lod)
        cm = headless_mesh(mesh.faces, mesh.face_part, mesh.n_vertices)
        verts = [cm.vertices(body.lod_vertices(v, lod)) for v in posed.vertices]
        uv = cm.vertices(body.lod_vertices(rest.vertices, lod))
        rend = StereoRenderer(cams, cm.faces, cm.face_part, uv, random_appearance(0))
        i = iter(range(10**9))
        rows[f"embree scene build ({lod}, {len(cm.faces)} tris)"] = _timeit(
            lambda i=i, verts=verts, cm=cm: BodyScene(verts[next(i) % T], cm.faces, cm.face_part), 30)
        i = iter(range(10**9))

        def render_one(i=i, verts=verts, rend=rend):
            f = next(i) % T
            rend.render(verts[f], posed.T_world_head[f], posed.joints[f, : sk.K], frame_index=f)

        rows[f"render 2 views + labels ({lod})"] = _timeit(render_one, max(10, min(frames, 40)))
        scene = BodyScene(verts[0], cm.faces, cm.face_part)
        rows[f"labels only, 2 views ({lod})"] = _timeit(
            lambda scene=scene: [label_joints(posed.joints[0, : sk.K], posed.T_world_head[0] @ c.T_head_cam,
                                              c, scene) for c in cams], 50)
    p, R, Rbs = _sensor_positions(rig, posed.joints, posed.bone_rot, rest.bone_lengths)
    rows[f"IMU simulation ({T} frames, per frame)"] = _timeit(
        lambda: simulate_imu(30.0, R, p, Rbs, [s.site for s in rig.imus], rng=0), 5) / T
    rows[f"headset trajectory ({T} frames, per frame)"] = _timeit(
        lambda: simulate_headset_trajectory(30.0, posed.T_world_head, rng=0), 5) / T

    n_sim = min(frames, T)
    cfg = SynthConfig(seconds=n_sim / 30, seed=0)
    t0 = time.perf_counter()
    simulate(m, cfg, body=body, on_frame=lambda t, f: None)
    full = (time.perf_counter() - t0) / n_sim * 1000
    rows["synthetic stereo frame, end to end (images + labels + IMU)"] = full
    cfg_low = SynthConfig(seconds=n_sim / 30, seed=0, lod="low")
    t0 = time.perf_counter()
    simulate(m, cfg_low, body=body, on_frame=lambda t, f: None)
    full_low = (time.perf_counter() - t0) / n_sim * 1000
    rows["synthetic stereo frame, end to end, low-detail mesh"] = full_low

    lines = [f"egovip bench ({platform.processor() or platform.machine()}, 1 thread, "
             f"{n_sim} frames of 'walk')", ""]
    lines.append(f"{'stage':<66} {'ms':>8} {'frames/s':>9}")
    for name, ms in rows.items():
        lines.append(f"{name:<66} {ms:8.2f} {1000 / ms:9.1f}")
        results[name] = {"ms": round(ms, 3), "fps": round(1000 / ms, 2)}
    lines += ["", f"synthetic capture: {1000 / full:.1f} stereo frames/s per core "
              f"({1000 / full_low:.1f} with the low-detail mesh); goal 30"]
    text = "\n".join(lines)
    if json_out:
        Path(json_out).write_text(json.dumps(results, indent=2))
    return text


# ----------------------------------------------------------------------------- reconstruction
def _network_ms(preset_name: str, runs: int, threads: int = 2) -> float:
    """ms per stereo pair (batch of 2) of a detector preset in ONNX Runtime (random weights:
    the time does not depend on them)."""
    import tempfile
    import warnings

    import onnxruntime as ort
    import torch

    from egovip.vision.export import OPSET, ExportModel
    from egovip.vision.network import StackedHourglass3D, preset

    cfg = preset(preset_name)
    net = StackedHourglass3D(cfg).eval()
    m = cfg.input_size
    x = torch.randn(2, 3, m, m)
    with tempfile.TemporaryDirectory() as d, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = str(Path(d) / "net.onnx")
        torch.onnx.export(ExportModel(net), (x,), path, opset_version=OPSET, dynamo=False,
                          input_names=["image"], output_names=["px", "conf", "depth"])
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        feed = {"image": x.numpy()}
        sess.run(None, feed)
        return min(_timeit(lambda: sess.run(None, feed), 1) for _ in range(runs))


def run_bench_pipeline(frames: int = 90, json_out: str | None = None,
                       paper_runs: int = 5, orient_net: str | None = None) -> str:
    """Per-stage ms per frame of the reconstruction (``ours``, ``ours8``, ``hg3d``, ``dip``)
    on one synthetic 8-IMU capture, and the detector presets' network time. ``orient_net``:
    also ``ours`` with that orientation network file, and its ratios to the shipped one, in
    the same run."""
    import tempfile

    from egovip import capture as capture_io
    from egovip.motion import load_any
    from egovip.pipeline import (
        STAGES,
        Reconstructor,
        ReconstructorConfig,
        default_detector_path,
        frame_from_capture,
    )
    from egovip.sim.synth import SynthConfig, synthesize

    if orient_net:  # before anything is timed
        from egovip.errors import require_file

        require_file(orient_net, "--orient-net network")
    rows: dict[str, float] = {}
    notes: list[str] = []
    rows["detector network 'fast' (ORT, 2 threads, 1 stereo pair)"] = _network_ms("fast", 15)
    rows["detector network 'paper' (ORT, 2 threads, 1 stereo pair)"] = _network_ms("paper", paper_runs)
    with tempfile.TemporaryDirectory() as d:
        out = synthesize(load_any("walk", seconds=frames / 30), Path(d) / "cap",
                         SynthConfig(seconds=frames / 30, seed=0, imus=8, image_format="jpg"))
        cap = capture_io.load(out)
        frames_in = [frame_from_capture(cap, i) for i in range(cap.n_frames)]
        # ``ours`` also once with the orientation network's mirror pass (its test-time
        # augmentation, docs/orient_net.md), and once with it for the thighs alone: their
        # cost in the same run. One configuration after
        # the other: stepping them frame by frame in turn was measured to slow every stage
        # (the detector 17 -> 44 ms: each Reconstructor's ONNX Runtime threads spin after
        # their run and take the cores from the next one's).
        runs = [("ours", "ours", {}), ("ours, mirror pass", "ours", {"orient_mirror": True}),
                ("ours, thighs' mirror pass", "ours", {"orient_mirror_thighs": True}),
                ("ours8", "ours8", {}), ("hg3d", "hg3d", {})]
        if orient_net:
            runs.insert(1, (f"ours, {orient_net}", "ours", {"orient_net": orient_net}))
        for label, method, kw in runs:
            if not default_detector_path(method).is_file():
                notes.append(f"{label}: no shipped detector, skipped")
                continue
            rec = Reconstructor(cap.rig, ReconstructorConfig(method=method, **kw), fps=cap.fps)
            rec.reset()
            per: dict[str, list[float]] = {s: [] for s in STAGES}
            total, rest = [], []
            for f in frames_in:
                rec.step(f)
                tm = rec.report.timings_ms
                for s in STAGES:
                    if s in tm:
                        per[s].append(tm[s])
                total.append(rec.report.latency_ms)
                rest.append(rec.report.latency_ms - tm["detector"])
            for s, v in per.items():
                if v:
                    rows[f"{label}: {s}"] = float(np.median(v))
            rows[f"{label}: everything but the detector"] = float(np.median(rest))
            rows[f"{label}: total per frame"] = float(np.median(total))
            del rec  # its sessions' threads go before the next configuration runs
        try:
            from egovip.baselines.dip import reconstruct_dip

            t0 = time.perf_counter()
            res = reconstruct_dip(cap)
            rows["dip: per frame (whole capture / frames)"] = (time.perf_counter() - t0) * 1e3 / cap.n_frames
            if res.latency_ms is not None and np.isfinite(res.latency_ms).any():
                rows["dip: latency per frame (5 future frames + compute)"] = float(
                    np.nanmedian(res.latency_ms))
        except Exception as e:  # a missing model: report, keep the other figures
            notes.append(f"dip: {type(e).__name__}: {e}")
    lines = [f"egovip bench pipeline ({platform.processor() or platform.machine()}, "
             f"{frames} frames of 'walk', 8 IMUs)", "", f"{'stage':<66} {'ms':>8} {'frames/s':>9}"]
    results = {}
    for name, ms in rows.items():
        lines.append(f"{name:<66} {ms:8.2f} {1000 / ms if ms > 0 else float('inf'):9.1f}")
        results[name] = {"ms": round(ms, 3)}
    fast = rows["detector network 'fast' (ORT, 2 threads, 1 stereo pair)"]
    paper = rows["detector network 'paper' (ORT, 2 threads, 1 stereo pair)"]
    lines += ["", f"detector: 'paper' / 'fast' = {paper / fast:.1f}x"]
    if orient_net:
        for stage in ("orient_net", "everything but the detector"):
            a, b = rows.get(f"ours, {orient_net}: {stage}"), rows.get(f"ours: {stage}")
            if a and b:
                lines.append(f"ours {stage}: {orient_net} / shipped = {a / b:.2f}x")
    for label in ("mirror pass", "thighs' mirror pass"):
        mirror = rows.get(f"ours, {label}: orient_net")
        if mirror and rows.get("ours: orient_net"):
            lines.append(f"orientation network stage: {label} / one pass = "
                         f"{mirror / rows['ours: orient_net']:.2f}x")
    lines += notes
    if json_out:
        Path(json_out).write_text(json.dumps(results, indent=2))
    return "\n".join(lines)
