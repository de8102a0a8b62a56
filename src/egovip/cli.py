"""The ``egovip`` command line: thin. Parse arguments, call the library, print results.

Heavy libraries (torch, anny, embree) are imported inside the handlers, so ``egovip --help``
is instant. Every handler turns an :class:`egovip.errors.EgovipError` into one line,
``egovip: error: <message>``, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from egovip.errors import EgovipError

log = logging.getLogger("egovip")


# ----------------------------------------------------------------------------- motion
def _cmd_motion_list(args: argparse.Namespace) -> int:
    from egovip.motion import list_builtin

    rows = list_builtin()
    width = max(len(n) for n, _ in rows)
    for name, desc in rows:
        sys.stdout.write(f"{name:<{width}}  {desc}\n")
    if args.dir:
        from egovip.motion import find_motion_files

        for p in find_motion_files(Path(args.dir)):
            sys.stdout.write(f"{p}\n")
    return 0


def _cmd_motion_info(args: argparse.Namespace) -> int:
    from egovip.motion import motion_info

    info = motion_info(args.motion, preset=args.preset, mapping=args.mapping,
                       skeleton_file=args.skeleton)
    if args.json:
        sys.stdout.write(json.dumps(info, indent=2) + "\n")
    else:
        for k, v in info.items():
            if isinstance(v, list):
                v = ", ".join(map(str, v))
            sys.stdout.write(f"{k:>14}: {v}\n")
    return 0


def _cmd_motion_render(args: argparse.Namespace) -> int:
    from egovip.body.render_sheet import render_contact_sheet
    from egovip.motion import load_any

    motion = load_any(args.motion, preset=args.preset, mapping=args.mapping,
                      skeleton_file=args.skeleton, seconds=args.seconds)
    out = render_contact_sheet(motion, Path(args.out), frames=args.frames)
    sys.stdout.write(f"wrote {out}\n")
    return 0


# ----------------------------------------------------------------------------- body
def _cmd_body_prepare(args: argparse.Namespace) -> int:
    from egovip.body import prepare_cache

    path = prepare_cache()
    sys.stdout.write(f"anny body model ready in {path}\n")
    return 0


# ----------------------------------------------------------------------------- synth
def _cmd_synth(args: argparse.Namespace) -> int:
    from egovip.body.anny_model import parse_shape_ranges
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, synthesize

    cfg = SynthConfig(seconds=args.seconds, seed=args.seed, imus=args.imus,
                      image_format=args.image_format,
                      shape_ranges=parse_shape_ranges(args.shape_range) or None)
    motion = load_any(args.motion, preset=args.preset, mapping=args.mapping,
                      skeleton_file=args.skeleton, seconds=args.seconds or 8.0, seed=args.seed)
    out = synthesize(motion, Path(args.out), cfg)
    sys.stdout.write(f"wrote capture {out}\n")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from egovip.body.anny_model import parse_shape_ranges
    from egovip.sim.dataset import DatasetConfig, build_dataset

    cfg = DatasetConfig(
        seconds=args.seconds, seed=args.seed, workers=args.workers, imus=args.imus,
        bodies_per_clip=args.bodies, first_body=args.first_body, image_stride=args.image_stride,
        splits=tuple(args.splits.split(",")), test_fraction=args.test_fraction,
        val_fraction=args.val_fraction,
        max_clips=args.max_clips, shape_ranges=parse_shape_ranges(args.shape_range) or None,
    )
    summary = build_dataset(args.motions, Path(args.out), cfg)
    sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from egovip.sim.stats import visibility_report

    out = visibility_report(args.motions, Path(args.out), seconds=args.seconds, seed=args.seed,
                            max_clips=args.max_clips, workers=args.workers)
    sys.stdout.write(f"wrote {out}\n")
    return 0


def _cmd_examples(args: argparse.Namespace) -> int:
    from egovip.sim.examples import stereo_examples

    out = stereo_examples(args.motions, Path(args.out), frames=args.frames, seed=args.seed,
                          seconds=args.seconds)
    sys.stdout.write(f"wrote {out}\n")
    return 0


# ----------------------------------------------------------------------------- detector
def _cmd_train_detector(args: argparse.Namespace) -> int:
    from egovip.vision.train import TrainConfig, train_detector

    cfg = TrainConfig(
        data=args.data[0] if len(args.data) == 1 else list(args.data), out=args.out,
        preset=args.preset, variant=args.variant, input_size=args.input_size, epochs=args.epochs,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps, batch=args.batch, lr=args.lr, seed=args.seed,
        leg_oversample=args.leg_oversample, precision=args.precision,
        threads=args.threads, workers=args.workers, device=args.device,
        checkpoint_every=args.checkpoint_every, val_every=args.val_every,
        val_split=args.val_split, resume=args.resume, init_from=args.init,
        warmup_steps=args.warmup_steps,
    )
    r = train_detector(cfg)
    best = "n/a" if r.best_val_loss is None else f"{r.best_val_loss:.4f}"
    sys.stdout.write(f"trained {r.steps} steps ({r.epochs_done:.2f} epochs, "
                     f"{r.elapsed_s / 60:.1f} min, {r.parameters} parameters); best val loss "
                     f"{best}; checkpoints in {r.out}\n")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    src = Path(args.source)
    if src.suffix == ".npz" or args.format is not None:
        from egovip.output.export import cli_export

        return cli_export(args)
    from egovip.vision.export import export_onnx, quantize_int8

    r = export_onnx(src, Path(args.out), heatmaps=args.heatmaps)
    sys.stdout.write(f"wrote {r.onnx} and {r.card} (max |onnx - torch| = {r.max_abs_diff:.2g})\n")
    if args.int8_data:
        q = quantize_int8(r.onnx, Path(args.int8_data))
        sys.stdout.write(f"wrote {q} (int8, calibrated on {args.int8_data})\n")
    return 0


def _cmd_stream(args: argparse.Namespace) -> int:
    from egovip.stream.cli import cmd_stream

    return cmd_stream(args)


def _cmd_listen(args: argparse.Namespace) -> int:
    from egovip.stream.cli import cmd_listen

    return cmd_listen(args)


def _cmd_detect(args: argparse.Namespace) -> int:
    from egovip import capture
    from egovip.vision.detector import (
        Detector,
        GroundTruthDetector,
        GroundTruthNoise,
        default_model_path,
        detect_capture,
        save_detections,
    )

    cap = capture.load(args.capture)
    if args.model == "groundtruth":
        det = GroundTruthDetector(GroundTruthNoise(px_sigma=args.gt_px_noise,
                                                   depth_sigma_m=args.gt_depth_noise, seed=args.seed))
    else:
        det = Detector.from_file(Path(args.model) if args.model else default_model_path(),
                                 threads=args.threads, threshold=args.threshold)
    floor_z = None if args.no_depth_scale else args.floor_z
    out = save_detections(Path(args.out), detect_capture(cap, det, floor_z=floor_z))
    sys.stdout.write(f"wrote {out} ({cap.n_frames} frames, detector {det.name})\n")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from egovip import capture
    from egovip.errors import InputError
    from egovip.vision.detector import is_detections_file, load_detections

    if (Path(args.capture) / "dataset.json").is_file():  # a training set: score a detector
        if Path(args.result).suffix != ".onnx":
            raise InputError(args.result, "scoring a dataset split needs a detector model (.onnx)")
        from egovip.vision.evaluate import evaluate_on_split

        if args.max_images is not None and args.max_images < 1:
            raise InputError("--max-images", f"must be a positive count, got {args.max_images}")

        scores = evaluate_on_split(args.capture, args.result, args.split, threads=args.threads,
                                   max_images=args.max_images,
                                   depth_scale=not args.no_depth_scale)
        sys.stdout.write((scores.to_json() if args.json else scores.table()) + "\n")
        return 0
    cap = capture.load(args.capture)
    from egovip.errors import load_npz

    load_npz(args.result, "result or detections file")  # a missing or corrupt file: say so
    if is_detections_file(args.result):
        from egovip.vision.evaluate import evaluate_detections

        scores = evaluate_detections(cap, load_detections(Path(args.result)))
        sys.stdout.write((scores.to_json() if args.json else scores.table()) + "\n")
        return 0
    from egovip.evaluate import evaluate, format_report
    from egovip.pipeline import is_result_file, load_result

    if not is_result_file(args.result):
        raise InputError(args.result, "neither a reconstruction result (egovip reconstruct) nor a "
                         "detections file (egovip detect)")
    report = evaluate(cap.groundtruth, load_result(args.result), imu_sites=cap.imu.sites)
    sys.stdout.write((json.dumps(report) if args.json else format_report(report)) + "\n")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from egovip.compare import cli_compare

    return cli_compare(args)


def _live_sender(url: str, method: str):
    """A pose sender and an ``on_frame`` callback that sends each reconstructed frame as it
    is made, paced at the capture's rate (a frame never leaves before its capture time)."""
    import time

    from egovip.stream import PoseFrame, PoseSender

    sender = PoseSender(url)
    clock: dict[str, float] = {}

    def on_frame(i, state, report) -> None:
        t = float(report.t) if hasattr(report, "t") else i / 30.0
        if "t0" not in clock:
            clock["t0"], clock["wall0"] = t, time.monotonic()
        wait = clock["wall0"] + (t - clock["t0"]) - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        sender.send(PoseFrame.from_arrays(
            t, i, state.root_pos, state.root_rot, state.bone_rot_all, joints=state.joints_world,
            valid=bool(np.isfinite(state.joints_world).all()), method=method,
            joint_observed=state.observed))

    return sender, on_frame


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from egovip import capture
    from egovip.errors import InputError
    from egovip.pipeline import Reconstructor, ReconstructorConfig, save_result

    cap = capture.load(args.capture)
    out = Path(args.out)
    if out.suffix != ".npz":
        raise InputError(args.out, "the result file must end in .npz")
    detections = None
    if args.detections:
        from egovip.vision.detector import load_detections

        detections = load_detections(Path(args.detections))
    sender, on_frame = None, None
    if args.stream:
        sender, on_frame = _live_sender(args.stream, args.method)
    try:
        if args.method == "dip":
            from egovip.baselines.dip import reconstruct_dip

            if args.calibration_passes != 1:
                raise InputError("--calibration-passes", "dip uses pre-calibrated sensors: it "
                                 "has no IMU calibration to learn first")
            if args.calibration_in or args.calibration_out:
                raise InputError("--calibration-in/--calibration-out", "dip uses pre-calibrated "
                                 "sensors: it has no IMU calibration to load or save")

            if args.ignore_detections is not None:
                raise InputError("--ignore-detections", "dip uses no detections")
            result = reconstruct_dip(cap, model=args.dip_model)
            if sender is not None:  # DIP sees 5 future frames: stream the finished result
                from egovip.stream import stream_result

                sender.close()
                sender = None
                stream_result(result, args.stream)
        else:
            if args.ignore_detections is not None and args.method == "hg3d":
                raise InputError("--ignore-detections", "hg3d, the paper's visual baseline, "
                                 "uses every detection")
            extra = {}
            if args.ignore_detections is not None:
                names = tuple(n.strip() for n in args.ignore_detections.split(",") if n.strip())
                if not names:
                    raise InputError("--ignore-detections", "give joint names (comma "
                                     "separated) or 'none'")
                extra["ignore_detections"] = () if [n.lower() for n in names] == ["none"] else names
            if args.balance_weight is not None:
                from egovip.pipeline import BalanceConfig

                if args.method != "ours":
                    raise InputError("--balance-weight", f"only for --method ours (method "
                                     f"{args.method!r} takes no balance prior)")
                if not 0.0 <= args.balance_weight <= 1.0:
                    raise InputError("--balance-weight", "must be in [0, 1] (0: off), got "
                                     f"{args.balance_weight!r}")
                extra["balance"] = BalanceConfig(weight=args.balance_weight)
            if getattr(args, "out_of_view_band", None) is not None:
                from egovip.fusion.out_of_view import OutOfViewConfig

                if args.method != "ours":
                    raise InputError("--out-of-view-band", f"only for --method ours (method "
                                     f"{args.method!r} does not move unseen arms)")
                band = args.out_of_view_band
                if not (math.isfinite(band) and band >= 0):
                    raise InputError("--out-of-view-band", "must be a finite number of degrees "
                                     f">= 0 (0: off), got {band!r}")
                extra["out_of_view"] = OutOfViewConfig(edge_band_deg=band)
            if args.thigh_mirror and args.method != "ours":
                raise InputError("--thigh-mirror", f"only for --method ours (method "
                                 f"{args.method!r} has no orientation network)")
            if args.no_wrist_track:
                from egovip.fusion.wrist_track import WristTrackConfig

                if args.method != "ours":
                    raise InputError("--no-wrist-track", f"only for --method ours (method "
                                     f"{args.method!r} does not track the wrists)")
                extra["wrist_track"] = WristTrackConfig(enabled=False)
            if args.no_arm_fusion:
                from egovip.fusion.arm_fusion import ArmFusionConfig

                if args.method != "ours":
                    raise InputError("--no-arm-fusion", f"only for --method ours (method "
                                     f"{args.method!r} does not fuse the seen arms)")
                extra["arm_fusion"] = ArmFusionConfig(enabled=False)
            cfg = ReconstructorConfig(method=args.method, detector=args.detector, **extra,
                                      orient_net=args.orient_net, detector_threads=args.threads,
                                      orient_mirror=args.orient_mirror,
                                      orient_mirror_thighs=args.thigh_mirror,
                                      calibration_passes=args.calibration_passes,
                                      fit_shape=not args.no_shape, pose_params=not args.no_shape,
                                      calibration=args.calibration_in)
            rec = Reconstructor(cap.rig, cfg, fps=cap.fps)
            if args.calibration_out and rec.calib is None:
                raise InputError("--calibration-out", f"method {args.method!r} has no IMU "
                                 "calibration")
            result = rec.run(cap, detections=detections, on_frame=on_frame)
            if args.calibration_out:
                rec.save_calibration(args.calibration_out)
                sys.stdout.write(f"wrote {args.calibration_out}\n")
    finally:
        if sender is not None:
            log.info("streamed to %s: %s", args.stream, sender.stats)
            sender.close()
    save_result(result, out)
    lat = result.latency_ms
    sys.stdout.write(f"wrote {out} ({result.n_frames} frames, method {result.method}, median "
                     f"latency {float(np.median(lat)):.1f} ms)\n")
    return 0


# ----------------------------------------------------------------------------- training
def _cmd_ensemble_orient(args: argparse.Namespace) -> int:
    from egovip.fusion.orient_train import cli_ensemble_orient

    return int(cli_ensemble_orient(args) or 0)


def _cmd_quantize_orient(args: argparse.Namespace) -> int:
    from egovip.fusion.orient_train import cli_quantize_orient

    return int(cli_quantize_orient(args) or 0)


def _cmd_train_orient(args: argparse.Namespace) -> int:
    from egovip.fusion.orient_train import cli_train_orient

    return int(cli_train_orient(args) or 0)


def _cmd_train_dip(args: argparse.Namespace) -> int:
    from egovip.baselines.dip_train import cli_train_dip

    return int(cli_train_dip(args) or 0)


def _cmd_train_bone_prior(args: argparse.Namespace) -> int:
    import time

    from egovip.body import BodyModel
    from egovip.errors import InputError
    from egovip.fusion.bone_prior import fit_bone_length_prior

    if args.bodies < 2:
        raise InputError("--bodies", f"must be at least 2, got {args.bodies}")
    t0 = time.monotonic()
    prior = fit_bone_length_prior(BodyModel.load(), args.bodies, args.seed)
    if args.stature_data:
        import dataclasses

        from egovip.fusion.bone_prior import fit_spine_from_head

        prior = dataclasses.replace(prior, spine_from_head=fit_spine_from_head(args.stature_data))
    out = prior.save(args.out)
    sys.stdout.write(f"wrote {out} ({args.bodies} bodies, seed {args.seed}, "
                     f"{time.monotonic() - t0:.0f} s)\n")
    return 0


def _cmd_train_depth_scale(args: argparse.Namespace) -> int:
    import time

    from egovip.errors import InputError
    from egovip.vision.depth_scale import fit_depth_scale
    from egovip.vision.detector import Detector

    if args.image_step < 1:
        raise InputError("--image-step", f"must be a positive step, got {args.image_step}")
    t0 = time.monotonic()
    model = Path(args.model)
    det = Detector.from_file(model, threads=args.threads)
    if det.variant == "hg3d":
        raise InputError(model, "the hg3d baseline stays as the paper has it: no depth scale")
    scale = fit_depth_scale(args.data, det, args.split, args.image_step, threads=args.threads)
    scale.fit["command"] = ("egovip train depth-scale " + " ".join(
        [f"--data {args.data}", f"--model {args.model}", f"--split {args.split}",
         f"--image-step {args.image_step}"]))
    scale.fit["seconds"] = round(time.monotonic() - t0, 1)
    card_path = model.with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["depth_scale"] = scale.to_dict()
    tmp = card_path.with_name(card_path.name + ".partial")
    tmp.write_text(json.dumps(card, indent=2, default=str) + "\n")
    tmp.replace(card_path)
    f = scale.fit
    sys.stdout.write(f"wrote depth_scale into {card_path} ({f['samples']} true positives of "
                     f"{f['images']} images; log-ratio std {f['log_ratio_std_before']:.4f} -> "
                     f"{f['log_ratio_std_after']:.4f}; {f['seconds']:.0f} s)\n")
    return 0


# ----------------------------------------------------------------------------- demo, bench
def _cmd_demo(args: argparse.Namespace) -> int:
    from egovip.demo import run_demo

    run_demo(Path(args.out), seconds=args.seconds, seed=args.seed, motion_name=args.motion)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from egovip.bench import run_bench, run_bench_pipeline

    parts = []
    if args.only in (None, "synth"):
        parts.append(run_bench(frames=args.frames, json_out=args.json_out))
    if args.only in (None, "pipeline"):
        parts.append(run_bench_pipeline(frames=max(args.frames, 60), json_out=args.pipeline_json,
                                        orient_net=args.orient_net))
    sys.stdout.write("\n\n".join(parts) + "\n")
    return 0


# ----------------------------------------------------------------------------- viewer
def _cmd_view(args: argparse.Namespace) -> int:
    from egovip.output.viewer import cli_view

    return cli_view(args)


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="egovip",
        description="Egocentric full-body motion capture from eyeglasses cameras and sparse IMUs.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def shape_range_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument("--shape-range", nargs="+", default=None, metavar="NAME=LO:HI",
                       help="random bodies from these phenotype ranges instead of the adult ones "
                       "(gender, age, muscle, weight, height, proportions in [0, 1]), e.g. "
                       "weight=0.75:0.9 muscle=0.1:0.4")

    def motion_source_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("--preset", choices=["bandai", "cmu", "mixamo"],
                       help="joint-name mapping preset (default: chosen from the joint names)")
        q.add_argument("--skeleton", metavar="FILE.asf", help="ASF skeleton for an AMC file")
        q.add_argument("--mapping", metavar="FILE.json",
                       help="user joint mapping (egovip joint -> source joint name)")

    d = sub.add_parser("demo", help="the main job end to end on built-in data")
    d.add_argument("--out", default="build/demo", help="output folder")
    d.add_argument("--seconds", type=float, default=6.0)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--motion", default="march", metavar="FILE_OR_NAME",
                   help="the motion to capture (default: march, whose knees come into view)")
    d.set_defaults(func=_cmd_demo)

    s = sub.add_parser("synth", help="write one synthetic capture")
    s.add_argument("--motion", required=True, metavar="FILE_OR_NAME",
                   help="a BVH/AMC file or a built-in motion name (egovip motion list)")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--seconds", type=float, default=None, help="duration (default: whole motion, "
                   "or 8 s for a built-in motion)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--imus", type=int, choices=[4, 8], default=4)
    s.add_argument("--image-format", choices=["png", "jpg"], default="png")
    shape_range_arg(s)
    motion_source_args(s)
    s.set_defaults(func=_cmd_synth)

    ds = sub.add_parser("dataset", help="build training sets from many motions")
    ds.add_argument("--motions", required=True, nargs="+", metavar="DIR_OR_NAMES",
                    help="folders of BVH/AMC files, files, or built-in motion names ('builtin' = all)")
    ds.add_argument("--out", required=True, metavar="DIR")
    ds.add_argument("--seconds", type=float, default=None, help="cap on seconds per clip")
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--workers", type=int, default=2)
    ds.add_argument("--imus", type=int, choices=[4, 8], default=8)
    ds.add_argument("--bodies", type=int, default=1, help="random bodies per clip")
    ds.add_argument("--first-body", type=int, default=0, metavar="N",
                    help="index of the first body: 1 makes the second body of a --bodies 2 set "
                         "(more bodies for a training set without re-rendering its own)")
    ds.add_argument("--splits", default="train,val,test",
                    help="build only these splits' clips (comma separated)")
    ds.add_argument("--image-stride", type=int, default=3,
                    help="keep every N-th frame's images for the detector set")
    ds.add_argument("--test-fraction", type=float, default=0.15)
    ds.add_argument("--val-fraction", type=float, default=0.05)
    ds.add_argument("--max-clips", type=int, default=None)
    shape_range_arg(ds)
    ds.set_defaults(func=_cmd_dataset)

    st = sub.add_parser("stats", help="visibility statistics report (Markdown) over motions")
    st.add_argument("--motions", required=True, nargs="+", metavar="DIR_OR_NAMES")
    st.add_argument("--out", default="docs/visibility_stats.md")
    st.add_argument("--seconds", type=float, default=None)
    st.add_argument("--seed", type=int, default=0)
    st.add_argument("--max-clips", type=int, default=None)
    st.add_argument("--workers", type=int, default=2)
    st.set_defaults(func=_cmd_stats)

    ex = sub.add_parser("examples", help="example stereo frames with their labels drawn (PNG)")
    ex.add_argument("--motions", required=True, nargs="+", metavar="FILE_OR_NAME")
    ex.add_argument("--out", default="docs/images/stereo_examples.png")
    ex.add_argument("--frames", type=int, default=1, help="frames per motion")
    ex.add_argument("--seconds", type=float, default=4.0)
    ex.add_argument("--seed", type=int, default=0)
    ex.set_defaults(func=_cmd_examples)

    m = sub.add_parser("motion", help="built-in motions and motion files")
    msub = m.add_subparsers(dest="motion_command", required=True, metavar="ACTION")
    ml = msub.add_parser("list", help="list the built-in motions (and motion files in --dir)")
    ml.add_argument("--dir", help="also list BVH/AMC files in this folder")
    ml.set_defaults(func=_cmd_motion_list)
    mi = msub.add_parser("info", help="frames, fps, duration, joints and preset of a motion")
    mi.add_argument("motion", metavar="FILE_OR_NAME")
    mi.add_argument("--json", action="store_true")
    motion_source_args(mi)
    mi.set_defaults(func=_cmd_motion_info)
    mr = msub.add_parser("render", help="contact sheet of the skinned body at several frames")
    mr.add_argument("motion", metavar="FILE_OR_NAME")
    mr.add_argument("--out", required=True, metavar="SHEET.png")
    mr.add_argument("--frames", type=int, default=6)
    mr.add_argument("--seconds", type=float, default=None)
    motion_source_args(mr)
    mr.set_defaults(func=_cmd_motion_render)

    tr = sub.add_parser("train", help="train the networks")
    trsub = tr.add_subparsers(dest="train_command", required=True, metavar="NETWORK")
    to = trsub.add_parser("orient", help="the orientation network of upper arms and thighs (paper 4.5)")
    to.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="dataset folders written by 'egovip dataset' (their sequences/ are used)")
    to.add_argument("--out", required=True, metavar="DIR", help="run folder (resumes from DIR/last.pt)")
    to.add_argument("--epochs", type=int, default=40)
    to.add_argument("--batch-size", type=int, default=128)
    to.add_argument("--lr", type=float, default=1e-3, help="peak AdamW learning rate")
    to.add_argument("--seed", type=int, default=0)
    to.add_argument("--max-minutes", type=float, default=None, help="stop after this much training time")
    to.add_argument("--threads", type=int, default=1, help="torch threads (1 on a shared CPU)")
    to.add_argument("--arch", choices=["transformer", "mlp"], default="transformer",
                    help="the paper's Transformer, or an MLP over the flattened window "
                         "(--d-model wide, --layers hidden layers; egovip option)")
    to.add_argument("--mlp-stride", type=int, default=2,
                    help="mlp: read every n-th frame of the window, back from the last")
    to.add_argument("--d-model", type=int, default=64)
    to.add_argument("--layers", type=int, default=2)
    to.add_argument("--heads", type=int, default=4)
    to.add_argument("--d-ff", type=int, default=128)
    to.add_argument("--window", type=int, default=20,
                    help="frames per input window (the paper's n = 20)")
    to.add_argument("--skip", choices=["visual", "lower", "none"], default="visual")
    to.add_argument("--bone-weights", default=None, metavar="A,B,C,D",
                    help="weights of l_upper_arm, r_upper_arm, l_thigh, r_thigh in the loss "
                         "and in choosing best.pt (default all 1; 0,0,1,1: thighs only)")
    to.add_argument("--dir-weight", type=float, default=1.0,
                    help="weight of eq. 13's direction term (the paper: 1)")
    to.add_argument("--unseen-dir-weight", type=float, default=0.0,
                    help="egovip option: weight of eq. 13's direction term for unseen bones "
                         "(0: the paper, seen bones only)")
    to.add_argument("--outside-weight", type=float, default=1.0,
                    help="egovip option: loss weight of a bone whose limb is outside both fields "
                         "of view in the window's last frame (1: the paper)")
    to.add_argument("--body-cues", action="store_true",
                    help="egovip addition: also feed the head velocity, the head's drop below the "
                         "standing height and the hip height (77 features; docs/orient_net.md)")
    to.add_argument("--augment", default=None, metavar="FILE.json",
                    help="input corruption: a JSON object of OrientAugmentConfig fields overriding "
                         "the defaults (e.g. written by benchmarks/orient_input_stats.py from "
                         "measured run-time errors)")
    to.add_argument("--no-resume", action="store_true", help="start over even if DIR/last.pt exists")
    to.set_defaults(func=_cmd_train_orient)
    te = trsub.add_parser("orient-ensemble", help="one orientation network averaging several "
                                                  "finished 'train orient' runs")
    te.add_argument("--runs", nargs="+", metavar="DIR", default=None,
                    help="run folders of 'egovip train orient' (their best.pt)")
    te.add_argument("--arms-onnx", default=None, metavar="FILE.onnx",
                    help="instead of --runs: take the upper arms from this exported network "
                         "(with --leg-runs for the thighs)")
    te.add_argument("--leg-runs", nargs="+", metavar="DIR", default=None,
                    help="take the thighs from the mean of these runs instead (the upper "
                         "arms from --runs)")
    te.add_argument("--legs-onnx", default=None, metavar="FILE.onnx",
                    help="take the thighs from this exported network (e.g. the shipped "
                         "orient_net.onnx, whose runs are gone) instead of --leg-runs; the upper "
                         "arms from --runs or --arms-onnx")
    te.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="dataset folders for the val / test evaluation")
    te.add_argument("--out", required=True, metavar="DIR")
    te.set_defaults(func=_cmd_ensemble_orient)
    tq = trsub.add_parser("orient-quantize", help="an exported orientation network with int8 "
                                                  "weights, evaluated next to the float file")
    tq.add_argument("--onnx", required=True, metavar="FILE.onnx",
                    help="exported network, its model card (.json) beside it")
    tq.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="dataset folders for the val / test evaluation")
    tq.add_argument("--out", required=True, metavar="DIR")
    tq.add_argument("--per-tensor", action="store_true",
                    help="one scale per weight matrix instead of one per output channel")
    tq.add_argument("--full-range", action="store_true",
                    help="8-bit instead of 7-bit weights (exact only on CPUs with VNNI)")
    tq.set_defaults(func=_cmd_quantize_orient)

    tdp = trsub.add_parser("dip", help="the DIP baseline: 6 IMUs, BiLSTM over 20 past + 5 future "
                           "frames (paper 5)")
    tdp.add_argument("--data", required=True, action="append", metavar="DIR",
                     help="dataset folder written by 'egovip dataset' (repeatable)")
    tdp.add_argument("--out", required=True, metavar="DIR", help="run folder (resume with --resume)")
    tdp.add_argument("--epochs", type=int, default=60)
    tdp.add_argument("--max-minutes", type=float, default=None,
                     help="stop after this much training time")
    tdp.add_argument("--seed", type=int, default=0)
    tdp.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    tdp.add_argument("--batch-size", type=int, default=64)
    tdp.add_argument("--lr", type=float, default=1e-3)
    tdp.add_argument("--hidden", type=int, default=512,
                     help="LSTM units per direction (DIP 512; shipped 256)")
    tdp.add_argument("--layers", type=int, default=2)
    tdp.add_argument("--threads", type=int, default=1, help="torch threads (1 on a shared CPU)")
    tdp.set_defaults(func=_cmd_train_dip)

    tbp = trsub.add_parser("bone-prior", help="the body-model prior over bone lengths (random "
                           "anny bodies; used by the multi-view step)")
    tbp.add_argument("--out", required=True, metavar="FILE.json")
    tbp.add_argument("--bodies", type=int, default=2000)
    tbp.add_argument("--seed", type=int, default=0)
    tbp.add_argument("--stature-data", metavar="DIR", default=None,
                     help="an egovip dataset: also fit the spine length from the headset height")
    tbp.set_defaults(func=_cmd_train_bone_prior)

    tds = trsub.add_parser("depth-scale", help="the detector's wearer-scale depth correction "
                           "from the headset height (written into the model card)")
    tds.add_argument("--data", required=True, metavar="DIR", help="a folder from egovip dataset")
    tds.add_argument("--model", required=True, metavar="MODEL.onnx")
    tds.add_argument("--split", default="train", choices=["train", "val"],
                     help="fit on this split (never the test split)")
    tds.add_argument("--image-step", type=int, default=4, metavar="N", help="every N-th image")
    tds.add_argument("--threads", type=int, default=2)
    tds.set_defaults(func=_cmd_train_depth_scale)

    td = trsub.add_parser("detector", help="train the joint detector (paper 4.2)")
    td.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="a folder from egovip dataset, or several (their splits joined; e.g. a "
                         "set and its extra bodies from egovip dataset --first-body)")
    td.add_argument("--out", required=True, metavar="DIR", help="run folder (checkpoints, logs)")
    td.add_argument("--preset", choices=["fast", "paper"], default="fast")
    td.add_argument("--variant", choices=["ours", "hg3d"], default="ours")
    td.add_argument("--input-size", type=int, default=None, help="override the preset's m")
    td.add_argument("--epochs", type=int, default=20)
    td.add_argument("--max-minutes", type=float, default=None)
    td.add_argument("--max-steps", type=int, default=None)
    td.add_argument("--batch", type=int, default=16)
    td.add_argument("--lr", type=float, default=2e-3)
    td.add_argument("--seed", type=int, default=0)
    td.add_argument("--leg-oversample", type=float, default=1.0, metavar="F",
                    help="draw images with a visible knee or ankle F times as often (1: uniform)")
    td.add_argument("--threads", type=int, default=None)
    td.add_argument("--workers", type=int, default=1)
    td.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    td.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                    help="bf16: autocast forward pass, channels-last (fast on AMX CPUs)")
    td.add_argument("--checkpoint-every", type=int, default=500, metavar="STEPS")
    td.add_argument("--val-every", type=int, default=0, metavar="STEPS", help="0: each epoch end")
    td.add_argument("--val-split", default="val")
    td.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    td.add_argument("--init", default=None, metavar="MODEL.onnx|CHECKPOINT.pt",
                    help="fine-tune: start from these weights (an egovip detector export, e.g. "
                    "the shipped detector_fast.onnx, whose batch norms then stay frozen; or a "
                    "checkpoint)")
    td.add_argument("--warmup-steps", type=int, default=100, metavar="STEPS")
    td.set_defaults(func=_cmd_train_detector)

    xp = sub.add_parser("export", help="a result as BVH or glTF (RESULT.npz), or a detector "
                        "checkpoint as ONNX with its model card (CHECKPOINT.pt)")
    xp.add_argument("source", metavar="RESULT.npz|CHECKPOINT.pt")
    xp.add_argument("--out", required=True, metavar="FILE", help="FILE.bvh, FILE.glb or MODEL.onnx")
    xp.add_argument("--format", choices=["bvh", "gltf"], default=None,
                    help="result export format (default: from the suffix of --out)")
    xp.add_argument("--lod", choices=["full", "low"], default="full", help="gltf: mesh level of detail")
    xp.add_argument("--influences", type=int, choices=[4, 8], default=4,
                    help="gltf: skinning weights per vertex (8: anny's exactly; most viewers read 4)")
    xp.add_argument("--units", choices=["m", "cm"], default="m", help="bvh: length unit")
    xp.add_argument("--heatmaps", action="store_true", help="onnx: also output the confidence maps")
    xp.add_argument("--int8-data", default=None, metavar="DIR", help="onnx: also write MODEL_int8.onnx")
    xp.set_defaults(func=_cmd_export)

    sm = sub.add_parser("stream", help="replay a result as a live pose stream (UDP or WebSocket)")
    sm.add_argument("result", metavar="RESULT.npz")
    sm.add_argument("--url", required=True, metavar="URL",
                    help="udp://HOST:PORT (the receiver's address) or ws://HOST:PORT (serve there; "
                    "ws://0.0.0.0:PORT for the network)")
    sm.add_argument("--fps", type=float, default=None,
                    help="pace at this rate (default: the result's times)")
    sm.add_argument("--fast", action="store_true", help="send as fast as possible, not in real time")
    sm.add_argument("--loops", type=int, default=1, help="replay the result this many times")
    sm.add_argument("--wait-client", type=float, default=None, metavar="S",
                    help="ws: wait up to S seconds for a first viewer")
    sm.set_defaults(func=_cmd_stream)

    li = sub.add_parser("listen", help="receive a pose stream; print the newest frame every second")
    li.add_argument("url", nargs="?", default="udp://127.0.0.1:9870", metavar="URL",
                    help="udp://HOST:PORT to bind (udp://0.0.0.0:PORT for the network) or "
                    "ws://HOST:PORT to connect to (default: udp://127.0.0.1:9870)")
    li.add_argument("--seconds", type=float, default=None,
                    help="stop after S seconds (default: Ctrl-C)")
    li.add_argument("--json", action="store_true", help="print the final counters as JSON")
    li.set_defaults(func=_cmd_listen)

    de = sub.add_parser("detect", help="the joint detector alone, on both views of a capture")
    de.add_argument("capture", metavar="CAPTURE")
    de.add_argument("--out", required=True, metavar="DET.npz")
    de.add_argument("--model", default=None, help="MODEL.onnx (default: shipped), or 'groundtruth'")
    de.add_argument("--threads", type=int, default=2)
    de.add_argument("--threshold", type=float, default=None, help="default: the card's 0.05")
    de.add_argument("--gt-px-noise", type=float, default=0.0)
    de.add_argument("--gt-depth-noise", type=float, default=0.0)
    de.add_argument("--seed", type=int, default=0)
    de.add_argument("--floor-z", type=float, default=0.0, metavar="Z",
                    help="floor height in the world, for the stature cue of the wearer-scale "
                    "depth correction (default 0, the synthetic world's)")
    de.add_argument("--no-depth-scale", action="store_true",
                    help="the network's ranges without the wearer-scale correction")
    de.set_defaults(func=_cmd_detect)

    rc = sub.add_parser("reconstruct", help="reconstruct a capture (paper 4.2-4.6, or a baseline)")
    rc.add_argument("capture", metavar="CAPTURE")
    rc.add_argument("--out", required=True, metavar="RESULT.npz")
    rc.add_argument("--method", default="ours", choices=["ours", "ours8", "hg3d", "dip"])
    rc.add_argument("--detector", default=None, metavar="MODEL.onnx",
                    help="default: the method's shipped detector")
    rc.add_argument("--orient-net", default=None, metavar="MODEL.onnx",
                    help="default: the shipped orientation network")
    rc.add_argument("--orient-mirror", action="store_true",
                    help="also run the orientation network on the mirrored window and average "
                         "(0.2-0.9 ms more a frame; docs/orient_net.md)")
    rc.add_argument("--thigh-mirror", action="store_true",
                    help="ours: the orientation network's mirror pass for the thighs alone "
                         "(0.4 ms more a frame; docs/orient_net.md)")
    rc.add_argument("--balance-weight", type=float, default=None, metavar="W",
                    help="ours: the quiet-standing balance prior's pull on the unseen thighs, "
                         "0-1 (default 0.35; 0: off, the paper's method; docs/pipeline.md)")
    rc.add_argument("--out-of-view-band", type=float, default=None, metavar="DEG",
                    help="ours: an undetected arm estimated less than DEG inside a camera's "
                         "field of view is raised out of it (default 30; 0: off, the paper; "
                         "docs/pipeline.md)")
    rc.add_argument("--no-wrist-track", action="store_true",
                    help="ours: the orientation network's upper arms alone, without the wrist "
                         "IMUs bridging the detector's gaps (the paper; docs/pipeline.md)")
    rc.add_argument("--no-arm-fusion", action="store_true",
                    help="ours: the seen wrists and elbows as the detector gives them, without "
                         "the least-squares fusion with the forearm IMU (the paper; "
                         "docs/pipeline.md)")
    rc.add_argument("--ignore-detections", default=None, metavar="JOINTS",
                    help="joints whose detections ours/ours8 do not use, comma separated, or "
                         "'none' for all of them (default: l_ankle,r_ankle; docs/pipeline.md)")
    rc.add_argument("--dip-model", default=None, metavar="MODEL.onnx", help="default: shipped")
    rc.add_argument("--detections", default=None, metavar="DET.npz",
                    help="use these detections (egovip detect) instead of running the detector")
    rc.add_argument("--threads", type=int, default=2, help="detector threads")
    rc.add_argument("--calibration-in", default=None, metavar="CALIB.npz",
                    help="start the IMU calibration from an earlier capture's (same sensors, "
                         "worn the same way)")
    rc.add_argument("--calibration-out", default=None, metavar="CALIB.npz",
                    help="write the IMU calibration learnt over this capture")
    rc.add_argument("--calibration-passes", type=int, default=1, metavar="N",
                    help="offline: go over the capture N-1 times to learn the IMU calibration "
                         "first, then reconstruct from it (default 1: the online estimate)")
    rc.add_argument("--no-shape", action="store_true",
                    help="skip the shape fit and the body model's pose parameters")
    rc.add_argument("--stream", default=None, metavar="URL",
                    help="also stream the poses, paced at the capture rate (udp://HOST:PORT)")
    rc.set_defaults(func=_cmd_reconstruct)

    cp = sub.add_parser("compare", help="every method on the same test captures: tables 2, 4, 5, "
                        "findings and plots (paper 5)")
    cp.add_argument("--motions", nargs="+", required=True, metavar="DIR_OR_NAME",
                    help="motion files, folders of them, or built-in motion names")
    cp.add_argument("--out", required=True, metavar="DIR")
    cp.add_argument("--seconds", type=float, default=None,
                    help="seconds per clip (default: whole file; built-in motions 8 s)")
    cp.add_argument("--seed", type=int, default=0, help="bodies and noise: seed + clip index")
    cp.add_argument("--methods", default="hg3d,dip,ours,ours8", help="comma-separated")
    cp.add_argument("--threads", type=int, default=2, help="detector threads")
    cp.add_argument("--lod", default="full", choices=["full", "low"], help="rendered mesh detail")
    shape_range_arg(cp)
    cp.set_defaults(func=_cmd_compare)

    ev = sub.add_parser("eval", help="score a result (egovip reconstruct) or detections "
                        "(egovip detect) against a capture's ground truth")
    ev.add_argument("capture", metavar="CAPTURE|DATASET_DIR",
                    help="a capture, or a training set (egovip dataset) to score a detector on "
                    "one of its splits")
    ev.add_argument("result", metavar="RESULT.npz|DET.npz|MODEL.onnx")
    ev.add_argument("--json", action="store_true", help="one JSON object (DESIGN.md)")
    ev.add_argument("--split", default="test", choices=["train", "val", "test"],
                    help="with DATASET_DIR: the split to score (default: test, held out)")
    ev.add_argument("--max-images", type=int, default=None, metavar="N",
                    help="with DATASET_DIR: an evenly spaced subset of N images")
    ev.add_argument("--threads", type=int, default=2, help="with DATASET_DIR: detector threads")
    ev.add_argument("--no-depth-scale", action="store_true",
                    help="with DATASET_DIR: score the ranges without the wearer-scale correction")
    ev.set_defaults(func=_cmd_eval)

    b = sub.add_parser("body", help="the anny body model")
    bsub = b.add_subparsers(dest="body_command", required=True, metavar="ACTION")
    bp = bsub.add_parser("prepare", help="build anny's model cache (once, about a minute)")
    bp.set_defaults(func=_cmd_body_prepare)

    vw = sub.add_parser("view", help="browser viewer of a capture (+ result) or of a live pose stream")
    vw.add_argument("capture", nargs="?", metavar="CAPTURE", help="a capture folder")
    vw.add_argument("result", nargs="?", metavar="RESULT.npz",
                    help="a reconstruction result or a detections file (default: the capture's "
                    "ground truth)")
    vw.add_argument("--listen", metavar="URL",
                    help="live mode: show the pose stream received on udp://127.0.0.1:PORT "
                    "(or ws://HOST:PORT)")
    vw.add_argument("--host", default="127.0.0.1",
                    help="address the page is served on (0.0.0.0: every interface, for other machines)")
    vw.add_argument("--port", type=int, default=8080, help="web port (if busy, the next free one)")
    vw.add_argument("--no-browser", action="store_true", help="do not open a browser, only print the URL")
    vw.add_argument("--paused", action="store_true", help="start a recording paused (default: playing)")
    vw.add_argument("--lod", choices=["low", "full"], default="low", help="body mesh level of detail")
    vw.set_defaults(func=_cmd_view)

    be = sub.add_parser("bench", help="speed of each stage, frames per second")
    be.add_argument("--frames", type=int, default=60)
    be.add_argument("--json-out", default=None, help="also write the synthesis figures as JSON here")
    be.add_argument("--pipeline-json", default=None, help="also write the pipeline figures as JSON")
    be.add_argument("--only", default=None, choices=["synth", "pipeline"])
    be.add_argument("--orient-net", default=None, metavar="FILE.onnx",
                    help="also time ours with this orientation network, against the shipped "
                         "one in the same run")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except EgovipError as e:
        sys.stderr.write(f"egovip: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("egovip: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
