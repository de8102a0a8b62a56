"""Where the error of ``ours`` comes from: ablations and oracles on an ``egovip compare`` folder.

Runs ``ours`` (or ``--method ours8``) on every capture of the folder with its cached network
detections (``results/<clip>/det_fast.npz``) or with detections made from the ground truth,
once per variant, and prints table 2's position and orientation means::

    .venv/bin/python benchmarks/ablate_pipeline.py build/compare \\
        --variants base,no-depth-scale,no-hip-rescale,no-stature+no-depth-scale,no-prior,no-floor,\\
            infer,oracle-rw,oracle-upper,oracle-spine

Variants (comma separated; combine with ``+``, e.g. ``no-floor+oracle-upper``):

* ``base``: the shipped configuration.
* ``no-prior``: bone lengths by the paper's rule (``MultiViewConfig.length_prior=False``).
* ``prior-once``: the prior's value counts once in a bone's running mean, not
  ``length_prior_weight`` (300) times.
* ``no-floor``: no leg lengths from the floor (``FloorConfig.floor_z=None``).
* ``no-stature``: no hip depth from the headset height (``StatureConfig.enabled``); the
  cached detections keep their wearer-scale depth correction (add ``no-depth-scale``).
* ``no-depth-scale``: the detections' wearer-scale factors undone (``depth_factor``).
* ``no-hip-rescale``: no hip move toward the stature cue's spine (``hip_rescale_gain`` 0).
* ``infer``: elbows / knees placed from a seen wrist / ankle (``infer_hidden_middle``).
* ``mirror``: the orientation network also on the mirrored window, the mean of both (its
  test-time augmentation, ``ReconstructorConfig.orient_mirror``).
* ``no-hold``: the orientation network's visual input not held over detector drop-outs
  (``ReconstructorConfig.orient_hold_frames`` 0).
* ``two-pass``: the offline two-pass calibration (``ReconstructorConfig.calibration_passes``
  2: the offsets learnt over the whole capture from its first frame on).
* ``oracle-rw``: the IMU offsets ``R^W`` replaced by the truth (perfect calibration, 4.4).
* ``oracle-upper``: the orientation network's upper bones replaced by the truth (4.5).
* ``oracle-arms`` / ``oracle-thighs``: only the upper arms / only the thighs replaced.
* ``oracle-thighs=F`` (also ``oracle-upper=F``, ``oracle-arms=F``, F in [0, 1]): the network's
  rotation moved the fraction F of the way to the truth (along the geodesic), so its angle
  error shrinks by F: how much better would the network have to be?
* ``oracle-spine``: the hips pulled to the true spine length instead of the stature cue's.
* ``leg-prior=W``: ``FloorConfig.leg_prior_weight`` W instead of the shipped 0.28 (0.5
  without ``=``; ``leg-prior=0`` is the floor's length alone, as before session 15): the
  legs' length that share from the body model, the rest from the floor, the hips moved to
  keep the foot on the floor.
* ``balance=W``: ``BalanceConfig.weight`` W instead of the shipped one (``balance=0``: off,
  as before session 16): the quiet-standing balance prior's pull on the unseen thighs.
* ``thigh-mirror``: the orientation network's mirror pass for the thighs alone
  (``ReconstructorConfig.orient_mirror_thighs``, off by default).
* ``no-wrist-track``: without the wrist IMUs bridging the detector's arm gaps (as before
  session 17; ``WristTrackConfig``). ``wrist.FIELD=V``: that ``WristTrackConfig`` field V
  instead (``wrist.net_std_m=0.03``); ``mv.FIELD=V`` the same for ``MultiViewConfig``,
  ``arm.FIELD=V`` for ``ArmFusionConfig``, ``calib.FIELD=V`` for ``ImuCalibConfig``,
  ``oov.FIELD=V`` for ``OutOfViewConfig`` (``oov.edge_band_deg=0``: off).
  ``no-arm-fusion``: the seen wrists and elbows as the multi-view step gives them, without
  the forearm IMU (as before session 18). ``no-refeature``: the orientation network's window
  as each frame made it, with that frame's IMU calibration (as before session 18)
  (``mv.iterations=2``).

``--detections gt`` uses ``GroundTruthDetector`` (true visibility, 2 px and 2 cm noise).
``--detections MODEL.onnx`` detects every capture with that detector export first (cached as
``results/<clip>/det_<model stem>-<hash of the file and its card>.npz``; the wearer-scale
correction of its card applied as in the pipeline): does a newly trained detector help end to
end? ::

    .venv/bin/python benchmarks/ablate_pipeline.py build/compare_val --variants base \
        --detections build/det_ft2.onnx

``--orient-net MODEL.onnx`` runs ``ours`` with that orientation network instead of the shipped
one (``ReconstructorConfig.orient_net``): does a newly trained network help end to end? ::

    .venv/bin/python benchmarks/ablate_pipeline.py build/compare_val --variants base \
        --orient-net build/orient_ens/orient_net.onnx
``--skip-clips kick,punch`` leaves captures out (the comparison clips' Bandai-only figure).
``--gt-joints arms`` (or ``torso``, ``legs``, ``hips``, ``elbows``, ``wrists``, ``knees``,
``ankles``, joint names, comma separated) replaces only those joints' network detections by
the ground-truth detector's: which joints' detection errors cost the most. ``--gt-part px``
(or ``depth``) takes only their true pixels (or only their true ranges), the network's
visibility kept: which part of a joint's error costs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from egovip import capture as capture_io
from egovip import skeleton as sk
from egovip.evaluate import frame_errors, summarize
from egovip.fusion.arm_fusion import ArmFusionConfig
from egovip.fusion.imu_calib import ImuCalibConfig, ImuCalibration
from egovip.fusion.multiview import MultiViewConfig
from egovip.fusion.orient_data import UPPER_LIMB_IDX
from egovip.fusion.out_of_view import OutOfViewConfig
from egovip.fusion.wrist_track import WristTrackConfig
from egovip.geometry import matrix_to_rotvec, rotvec_to_matrix
from egovip.paths import weights_digest
from egovip.pipeline import (
    BalanceConfig,
    FloorConfig,
    Reconstructor,
    ReconstructorConfig,
    StatureConfig,
)
from egovip.vision.detector import (
    GroundTruthDetector,
    GroundTruthNoise,
    back_project,
    detect_capture,
    load_detections,
)


def without_depth_scale(det, rig):
    """The detections with the wearer-scale factors they carry undone (p_head recomputed)."""
    if det.depth_factor is None:
        return det
    det.depth = det.depth / det.depth_factor
    for v, name in enumerate(("left", "right")):
        det.p_head[:, v] = back_project(det.px[:, v], det.depth[:, v], rig.camera(name))[1]
    det.depth_factor = np.ones_like(det.depth)
    return det

KNOWN = {"base", "no-prior", "prior-once", "no-floor", "no-stature", "no-depth-scale", "no-hip-rescale",
         "infer", "mirror", "no-hold", "two-pass", "oracle-rw", "oracle-upper", "oracle-arms",
         "oracle-thighs", "oracle-spine", "leg-prior", "balance", "no-wrist-track",
         "no-arm-fusion", "no-refeature", "thigh-mirror"}


class _TrueOffsets(ImuCalibration):
    """The calibration with its offsets replaced by the truth (the samples still flow)."""

    true_R_W: np.ndarray

    @property
    def R_W(self) -> np.ndarray:
        return self.true_R_W


class _TrueUpperBones:
    """Stands in for the orientation network: the true upper bones of frame i, or the
    network's moved ``fraction`` of the way to them (``R = exp(f log(R_true R_net^T)) R_net``)."""

    def __init__(self, net, bone_rot: np.ndarray, which=(0, 1, 2, 3),
                 fraction: float = 1.0) -> None:
        self.net, self.bone_rot, self.i = net, bone_rot, 0
        self.which = list(which)  # blocks of UPPER_BONES to replace (0, 1 arms; 2, 3 thighs)
        self.fraction = float(fraction)

    def reset(self) -> None:
        self.net.reset()
        self.i = 0

    @property
    def window(self) -> int:
        return self.net.window

    def load_window(self, X) -> None:  # ReconstructorConfig.orient_refeature
        self.net.load_window(X)

    def step(self, x, R_root):
        self.net.push(x)
        return self.predict(R_root)

    def predict(self, R_root):
        out = np.array(self.net.predict(R_root))
        true = self.bone_rot[self.i][UPPER_LIMB_IDX][self.which]
        if self.fraction >= 1.0:
            out[self.which] = true
        elif self.fraction > 0.0:
            step = rotvec_to_matrix(self.fraction * matrix_to_rotvec(true @ np.swapaxes(
                out[self.which], -1, -2)))
            out[self.which] = step @ out[self.which]
        self.i += 1
        return out


JOINT_GROUPS = {"torso": sk.TORSO_JOINTS, "arms": sk.ARM_JOINTS, "legs": sk.LEG_JOINTS,
                "hips": ("l_hip", "r_hip"), "elbows": ("l_elbow", "r_elbow"),
                "wrists": ("l_wrist", "r_wrist"), "knees": ("l_knee", "r_knee"),
                "ankles": ("l_ankle", "r_ankle")}


def joint_indices(spec: str) -> list[int]:
    """Joint indices of a comma-separated list of groups and joint names."""
    out: list[int] = []
    for name in filter(None, spec.split(",")):
        names = JOINT_GROUPS.get(name, (name,))
        for n in names:
            if n not in sk.JOINTS:
                raise SystemExit(f"unknown joint or group {n!r}; groups: {sorted(JOINT_GROUPS)}")
            out.append(sk.J[n])
    return out


GT_PARTS = ("all", "px", "depth")


def with_true_joints(det, truth, joints: list[int], part: str = "all", rig=None):
    """``det`` with the detections of ``joints`` taken from ``truth`` (both views).

    ``part``: ``all`` takes everything (pixels, ranges, visibility, confidence); ``px`` only
    the pixels and ``depth`` only the ranges, the network's visibility kept and ``p_head``
    back-projected again through ``rig``'s cameras (which error of a joint costs: where it is
    in the image, or how far)."""
    if part not in GT_PARTS:
        raise SystemExit(f"--gt-part must be one of {list(GT_PARTS)}, got {part!r}")
    if part == "all":
        for a in ("px", "depth", "conf", "visible", "p_head"):
            getattr(det, a)[:, :, joints] = getattr(truth, a)[:, :, joints]
    else:
        a = "px" if part == "px" else "depth"
        getattr(det, a)[:, :, joints] = getattr(truth, a)[:, :, joints]
        for v, name in enumerate(("left", "right")):
            det.p_head[:, v] = back_project(det.px[:, v], det.depth[:, v], rig.camera(name))[1]
    if det.depth_factor is not None and part != "px":
        det.depth_factor[:, :, joints] = 1.0
    return det


def detections_cache_path(folder: Path, clip_name: str, model: Path) -> Path:
    """Where the detections of ``model`` on one capture are cached: named by the hash of the
    model's bytes and of its card's (which holds the wearer-scale correction)."""
    return folder / "results" / clip_name / f"det_{weights_digest(model).replace('@', '-')}.npz"


def cached_detections(folder: Path, clip: Path, cap, detections: str) -> Path:
    """The detections file of one capture: ``results/<clip>/<detections>.npz``, or for a
    detector export ``MODEL.onnx`` its cache ``det_<stem>-<hash>.npz`` (the hash of the
    file's bytes and of its model card, so a retrained model under the same name, or a
    refitted wearer-scale correction in its card, is detected afresh), made on first use."""
    if not detections.endswith(".onnx"):
        return folder / "results" / clip.name / f"{detections}.npz"
    model = Path(detections)
    path = detections_cache_path(folder, clip.name, model)
    if not path.is_file():
        from egovip.vision.detector import Detector, save_detections

        path.parent.mkdir(parents=True, exist_ok=True)
        save_detections(path, detect_capture(cap, Detector.from_file(model, threads=2),
                                             progress=False))
    return path


_FRACTION_PARTS = ("oracle-upper", "oracle-arms", "oracle-thighs", "leg-prior", "balance")


def _split_fractions(parts: set[str]) -> tuple[set[str], dict[str, float]]:
    """``oracle-thighs=0.5`` -> part ``oracle-thighs`` with fraction 0.5 (1 without ``=``)."""
    names, fractions = set(), {}
    for p in parts:
        name, sep, value = p.partition("=")
        if sep:
            if name not in _FRACTION_PARTS:
                raise SystemExit(f"variant part {p!r}: only {', '.join(_FRACTION_PARTS)} take "
                                 "a fraction")
            try:
                f = float(value)
            except ValueError:
                f = float("nan")
            if not 0.0 <= f <= 1.0:
                raise SystemExit(f"variant part {p!r}: the fraction must be a number in [0, 1]")
            fractions[name] = f
        names.add(name)
    return names, fractions


def _config_fields(parts: set[str], prefix: str, cls) -> dict:
    """``wrist.max_gap=10`` -> ``{"max_gap": 10}``: numeric fields of the dataclass ``cls``
    (``WristTrackConfig`` for ``wrist.``, ``MultiViewConfig`` for ``mv.``,
    ``ArmFusionConfig`` for ``arm.``, ``ImuCalibConfig`` for ``calib.``)."""
    names = {f.name: f.type for f in dataclasses.fields(cls)
             if f.type in (int, float, "int", "float")}
    out = {}
    for p in parts:
        key, sep, value = p.removeprefix(prefix).partition("=")
        if not sep or key not in names:
            raise SystemExit(f"variant part {p!r}: use {prefix}FIELD=V with FIELD one of "
                             f"{', '.join(names)}")
        try:
            out[key] = int(value) if names[key] in (int, "int") else float(value)
        except ValueError:
            raise SystemExit(f"variant part {p!r}: {value!r} is not a number") from None
    return out


def run_variant(folder: Path, variant: str, method: str, detections: str,
                gt_joints: str = "", orient_net: str | None = None,
                skip_clips: tuple[str, ...] = (), gt_part: str = "all") -> dict:
    all_parts = set(variant.split("+"))
    fields = {p for p in all_parts if p.startswith(("wrist.", "mv.", "arm.", "calib.", "oov."))}
    wrist = _config_fields({p for p in fields if p.startswith("wrist.")}, "wrist.",
                           WristTrackConfig)
    mv = _config_fields({p for p in fields if p.startswith("mv.")}, "mv.", MultiViewConfig)
    arm = _config_fields({p for p in fields if p.startswith("arm.")}, "arm.", ArmFusionConfig)
    calib = _config_fields({p for p in fields if p.startswith("calib.")}, "calib.", ImuCalibConfig)
    oov = _config_fields({p for p in fields if p.startswith("oov.")}, "oov.", OutOfViewConfig)
    parts, fractions = _split_fractions(all_parts - fields)
    unknown = parts - KNOWN
    if unknown:
        raise SystemExit(f"unknown variant part(s) {sorted(unknown)}; known: {sorted(KNOWN)}")
    cfg = ReconstructorConfig(
        method=method, fit_shape=False, pose_params=False, orient_net=orient_net,
        infer_hidden_middle="infer" in parts, orient_mirror="mirror" in parts,
        orient_mirror_thighs="thigh-mirror" in parts,
        calibration_passes=2 if "two-pass" in parts else 1,
        orient_refeature="no-refeature" not in parts,
        orient_hold_frames=0 if "no-hold" in parts else ReconstructorConfig.orient_hold_frames,
        multiview=MultiViewConfig(length_prior="no-prior" not in parts,
                                  **({"hip_rescale_gain": 0.0} if "no-hip-rescale" in parts
                                     else {}),
                                  **({"length_prior_weight": 1.0} if "prior-once" in parts
                                     else {}), **mv),
        floor=FloorConfig(floor_z=None) if "no-floor" in parts else FloorConfig(
            **({"leg_prior_weight": fractions.get("leg-prior", 0.5)} if "leg-prior" in parts
               else {})),
        stature=StatureConfig(enabled="no-stature" not in parts),
        balance=BalanceConfig(weight=fractions.get("balance", BalanceConfig.weight)),
        wrist_track=WristTrackConfig(enabled="no-wrist-track" not in parts, **wrist),
        arm_fusion=ArmFusionConfig(enabled="no-arm-fusion" not in parts, **arm),
        imu_calib=ImuCalibConfig(**calib), out_of_view=OutOfViewConfig(**oov))
    errs = []
    for clip in sorted((folder / "captures").iterdir()):
        if clip.name in skip_clips:
            continue
        cap = capture_io.load(clip)
        gt = cap.groundtruth
        if detections == "gt":
            noise = GroundTruthNoise(px_sigma=2.0, depth_sigma_m=0.02, seed=1)
            det = detect_capture(cap, GroundTruthDetector(noise), progress=False)
        else:
            det = load_detections(cached_detections(folder, clip, cap, detections))
            if "no-depth-scale" in parts:
                det = without_depth_scale(det, cap.rig)
            if gt_joints:
                noise = GroundTruthNoise(px_sigma=2.0, depth_sigma_m=0.02, seed=1)
                truth = detect_capture(cap, GroundTruthDetector(noise), progress=False)
                det = with_true_joints(det, truth, joint_indices(gt_joints), gt_part, cap.rig)
        rec = Reconstructor(cap.rig, cfg, fps=cap.fps)
        if "oracle-rw" in parts:
            rec.calib.__class__ = _TrueOffsets
            rec.calib.true_R_W = np.asarray(gt["imu_offsets"])[rec._imu_idx]
        if "oracle-spine" in parts:
            rec.spine_oracle_m = float(np.asarray(gt["bone_lengths"])[0])
        for part, which in (("oracle-upper", (0, 1, 2, 3)), ("oracle-arms", (0, 1)),
                            ("oracle-thighs", (2, 3))):
            if part in parts and method == "ours":
                rec._orient = _TrueUpperBones(rec._orient, np.asarray(gt["bone_rot"]), which,
                                              fractions.get(part, 1.0))
        errs.append(frame_errors(gt, rec.run(cap, detections=det, progress=False)))
    s = summarize(errs, variant)
    return {k: {c: None if s[k][c]["mean"] is None else round(s[k][c]["mean"], 2)
                for c in ("total", "visible", "occluded", "outside")}
            for k in ("position_cm", "orientation_deg")}  # None: no joint of that class


def _fmt(means: dict) -> str:
    """``tot / vis / occ / out`` with ``-`` for a class without joints."""
    return " / ".join("-" if v is None else f"{v:.2f}" for v in means.values())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("compare_dir", type=Path)
    ap.add_argument("--variants", default="base,no-prior,no-floor,infer")
    ap.add_argument("--method", choices=["ours", "ours8"], default="ours")
    ap.add_argument("--detections", default="det_fast",
                    help="'gt', the name of the cached detections in results/<clip>/, or a "
                    "detector export MODEL.onnx to detect with (cached)")
    ap.add_argument("--gt-joints", default="", metavar="GROUPS",
                    help="replace these joints' network detections by ground-truth ones "
                    "(torso, arms, legs, hips, elbows, wrists, knees, ankles or joint names)")
    ap.add_argument("--gt-part", default="all", choices=list(GT_PARTS),
                    help="with --gt-joints: take only the true pixels (px) or only the true "
                    "ranges (depth) of those joints")
    ap.add_argument("--orient-net", default=None, metavar="MODEL.onnx",
                    help="run ours with this orientation network instead of the shipped one")
    ap.add_argument("--skip-clips", default="", metavar="CLIPS",
                    help="leave these captures out (comma separated), e.g. kick,punch for the "
                    "Bandai clips alone")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    skip = tuple(filter(None, args.skip_clips.split(",")))
    clips = {c.name for c in (args.compare_dir / "captures").iterdir()} \
        if (args.compare_dir / "captures").is_dir() else set()
    if not clips:
        raise SystemExit(f"{args.compare_dir}: no captures/ folder of an egovip compare run")
    if set(skip) - clips:
        raise SystemExit(f"--skip-clips: no capture named {sorted(set(skip) - clips)} in "
                         f"{args.compare_dir}")
    if args.orient_net is not None and not Path(args.orient_net).is_file():
        raise SystemExit(f"{args.orient_net}: orientation network not found")
    if args.detections.endswith(".onnx"):
        model = Path(args.detections)
        if not model.is_file() or not model.with_suffix(".json").is_file():
            raise SystemExit(f"{model}: detector export (.onnx with its .json card beside it) "
                             "not found")
    if args.gt_part != "all" and not args.gt_joints:
        raise SystemExit("--gt-part needs --gt-joints: which joints' pixels or ranges to replace")
    if args.gt_joints and args.detections == "gt":
        raise SystemExit("--gt-joints replaces some joints of the network's detections; "
                         "with --detections gt every joint is already from the ground truth")
    out = {}
    sys.stdout.write("| variant | position cm (tot / vis / occ / out) | orientation deg |\n"
                     "|---|---|---|\n")
    for v in args.variants.split(","):
        r = run_variant(args.compare_dir, v, args.method, args.detections, args.gt_joints,
                        args.orient_net, skip, args.gt_part)
        out[v] = r
        p, o = r["position_cm"], r["orientation_deg"]
        sys.stdout.write(f"| {v} | {_fmt(p)} | {_fmt(o)} |\n")
        sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(dict(method=args.method, detections=args.detections,
                                             orient_net=args.orient_net, results=out),
                                        indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
