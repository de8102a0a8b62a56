"""The paper's metrics (section 5, tables 2, 4 and 5) for reconstruction results.

* **Position error** of a joint: Euclidean distance to the truth in the world frame (cm).
* **Orientation error** of a limb bone: the angle of ``R_est^T R_true`` (degrees; twist about
  the bone included, so a method that only knows bone directions pays for the twist).
* **Classes** (DESIGN.md): per frame a joint is ``visible`` if visible in either view, else
  ``occluded`` if it lies inside either image, else ``outside``; the torso joints (neck,
  shoulders, hips) are ``visible`` regardless (paper 3.2). A bone's class is its tip joint's.
* **Jitter**: mean magnitude of the joints' third time derivative (m/s^3, finite differences
  at the capture rate), the estimate's and the truth's.
* **Latency**: per-frame wall time of the method (median and 99th percentile).

A frame the method gave no estimate for (NaN) is counted in ``missing`` and left out of the
means, so a method cannot look better by abstaining without it showing.

:func:`frame_errors` gives the per-frame arrays (:class:`FrameErrors`); :func:`summarize`
pools any number of them (several captures); :func:`evaluate` is both for one capture;
:func:`format_report` prints tables 2, 4 and 5 as Markdown.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError

CLASSES = ("visible", "occluded", "outside")
VISIBLE, OCCLUDED, OUTSIDE = 0, 1, 2
_TORSO = np.array([sk.J[n] for n in sk.TORSO_JOINTS])

#: The rows of the paper's table 4 (left and right pooled).
JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "Neck": ("neck",), "Shoulder": ("l_shoulder", "r_shoulder"), "Hip": ("l_hip", "r_hip"),
    "Elbow": ("l_elbow", "r_elbow"), "Wrist": ("l_wrist", "r_wrist"),
    "Knee": ("l_knee", "r_knee"), "Ankle": ("l_ankle", "r_ankle"),
}
#: The rows of the paper's table 5.
BONE_GROUPS: dict[str, tuple[str, ...]] = {
    "Up Arm": ("l_upper_arm", "r_upper_arm"), "Thigh": ("l_thigh", "r_thigh"),
    "Forearm": ("l_forearm", "r_forearm"), "Lo Leg": ("l_lower_leg", "r_lower_leg"),
}


def joint_classes(visibility: np.ndarray) -> np.ndarray:
    """Per-view codes (T, 2, 13) (0 visible, 1 occluded, 2 outside) -> classes (T, 13)."""
    v = np.asarray(visibility)
    if v.ndim != 3 or v.shape[1:] != (2, sk.K):
        raise InputError("visibility", f"expected (T, 2, {sk.K}) codes, got {v.shape}")
    cls = np.where((v == VISIBLE).any(1), VISIBLE, np.where((v == OCCLUDED).any(1), OCCLUDED,
                                                            OUTSIDE))
    cls[:, _TORSO] = VISIBLE
    return cls


def rotation_angle_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Angle of ``R_est^T R_true`` in degrees, elementwise over (..., 3, 3)."""
    M = np.swapaxes(R_est, -1, -2) @ R_true
    c = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


@dataclass
class FrameErrors:
    """Per-frame errors of one capture.

    Attributes:
        position_cm: (T, 13) joint position errors (NaN where the method gave none).
        joint_class: (T, 13) classes (0 visible, 1 occluded, 2 outside).
        orientation_deg: (T, 8) limb-bone orientation errors (NaN where none).
        bone_class: (T, 8) the tip joint's class.
        jerk_est, jerk_gt: (T - 3,) mean joint jerk magnitude per frame, m/s^3.
        latency_ms: (T,) per-frame latency of the method (NaN when unknown).
        stage_ms: per-stage (T,) times, when the result has them.
        arm_imu_weight: (T, 2) the wrist tracker's share in the left and right upper arm
            (``ours``; ``WristTrackConfig``), None when the result has none.
        arm_raise_deg: (T, 2) the out-of-view step's turn of the left and right upper arm
            (``ours``; ``OutOfViewConfig``), None when the result has none.
    """

    position_cm: np.ndarray
    joint_class: np.ndarray
    orientation_deg: np.ndarray
    bone_class: np.ndarray
    jerk_est: np.ndarray
    jerk_gt: np.ndarray
    latency_ms: np.ndarray
    stage_ms: dict[str, np.ndarray]
    arm_imu_weight: np.ndarray | None = None
    arm_raise_deg: np.ndarray | None = None
    imu_offset_deg: np.ndarray | None = None
    """(T, S) the calibration's ``R^W`` against the true offset per sensor (degrees)."""
    imu_tilt_deg: np.ndarray | None = None
    """(T, S) the same for the up axis alone (the tilt part)."""
    imu_sites: tuple[str, ...] | None = None

    @property
    def n_frames(self) -> int:
        return int(len(self.position_cm))


def _jerk(joints: np.ndarray, fps: float) -> np.ndarray:
    if len(joints) < 4:
        return np.zeros(0)
    d3 = np.linalg.norm(np.diff(joints, n=3, axis=0) * fps**3, axis=-1)
    n = np.isfinite(d3).sum(-1)
    return np.where(n > 0, np.nansum(d3, axis=-1) / np.maximum(n, 1), np.nan)


def frame_errors(groundtruth: dict, result, fps: float | None = None,
                 imu_sites: Sequence[str] | None = None) -> FrameErrors:
    """Errors of a result (``egovip.pipeline.Result`` or anything with ``joints``,
    ``bone_rot``, ``fps``, ``latency_ms``) against a capture's ground truth (the
    ``groundtruth.npz`` dict: ``joints``, ``bone_rot``, ``visibility``). With the capture's
    IMU site order ``imu_sites`` (``capture.imu.sites``), a result that has the
    calibration's ``imu_R_W`` and a ground truth that has ``imu_offsets`` also get the
    offsets' errors per sensor."""
    if groundtruth is None:
        raise InputError("capture", "has no groundtruth.npz: nothing to evaluate against")
    gj = np.asarray(groundtruth["joints"], float)
    gR = np.asarray(groundtruth["bone_rot"], float)
    T = len(gj)
    J = np.asarray(result.joints, float)
    R = np.asarray(result.bone_rot, float)
    if J.shape != gj.shape:
        raise InputError("result", f"joints {J.shape} do not match the capture's ground truth "
                         f"{gj.shape} (a result of another capture?)")
    if R.shape != gR.shape:
        raise InputError("result", f"bone_rot {R.shape} does not match the ground truth {gR.shape}")
    cls = joint_classes(groundtruth["visibility"])
    bone_cls = cls[:, sk.LIMB_BONE_TIP]
    pos = np.linalg.norm(J - gj, axis=-1) * 100.0
    with np.errstate(invalid="ignore"):
        ori = rotation_angle_deg(R, gR)
    ori[~np.isfinite(R).all((-1, -2))] = np.nan
    fps = float(fps if fps is not None else getattr(result, "fps", 30.0))
    lat = getattr(result, "latency_ms", None)
    lat = np.full(T, np.nan) if lat is None else np.asarray(lat, float)
    return FrameErrors(position_cm=pos, joint_class=cls, orientation_deg=ori, bone_class=bone_cls,
                       jerk_est=_jerk(J, fps), jerk_gt=_jerk(gj, fps), latency_ms=lat,
                       stage_ms={k: np.asarray(v, float)
                                 for k, v in (getattr(result, "stage_ms", None) or {}).items()},
                       arm_imu_weight=_arm_weight(result, T),
                       arm_raise_deg=_arm_weight(result, T, "arm_raise_deg"),
                       **_imu_offset_errors(groundtruth, result, T, imu_sites))


def _imu_offset_errors(groundtruth: dict, result, T: int, imu_sites) -> dict:
    """``imu_offset_deg``, ``imu_tilt_deg`` and ``imu_sites`` of :class:`FrameErrors` (empty
    when the result, the ground truth or the site order lacks what they need)."""
    R = getattr(result, "imu_R_W", None)
    sites = getattr(result, "imu_sites", None)
    if R is None or sites is None or imu_sites is None or "imu_offsets" not in groundtruth:
        return {}
    R = np.asarray(R, float)
    if R.shape != (T, len(sites), 3, 3):
        raise InputError("result", f"imu_R_W {R.shape} does not match {T} frames and "
                         f"sensors {list(sites)}")
    order = list(imu_sites)
    unknown = [s for s in sites if s not in order]
    if unknown:
        raise InputError("result", f"IMU sites {unknown} are not in the capture "
                         f"({order}): a result of another capture?")
    true = np.asarray(groundtruth["imu_offsets"], float)[[order.index(s) for s in sites]]
    total = rotation_angle_deg(R, true[None])
    # the up axis in each sensor's global frame: (R^W)^T e_z, estimated against true
    up_est, up_true = R[..., 2, :], true[None, :, 2, :]
    tilt = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, -1), -1.0, 1.0)))
    return {"imu_offset_deg": total, "imu_tilt_deg": tilt, "imu_sites": tuple(sites)}


def _arm_weight(result, T: int, name: str = "arm_imu_weight") -> np.ndarray | None:
    w = getattr(result, name, None)
    if w is None:
        return None
    w = np.asarray(w, float)
    if w.shape != (T, 2):
        raise InputError("result", f"{name} {w.shape} does not match {T} frames")
    return w


#: Per arm (l, r): its elbow and wrist among the 13 joints (the wrist tracker's report).
_ARM_JOINTS = ((sk.J["l_elbow"], sk.J["l_wrist"]), (sk.J["r_elbow"], sk.J["r_wrist"]))


def _arm_joints(errors: list[FrameErrors], name: str) -> np.ndarray:
    """(T, 2 arms, 2 joints) of a per-joint (T, 13) field of the pooled errors: each arm's
    elbow and wrist."""
    v = np.concatenate([getattr(e, name) for e in errors])
    return np.stack([v[:, list(j)] for j in _ARM_JOINTS], axis=1)


def _arm_imu_report(errors: list[FrameErrors]) -> dict | None:
    """Where the wrist tracker moved an arm: the share of arm-frames, its mean weight there,
    and the elbow and wrist errors (cm) in those arm-frames and in the others."""
    if any(e.arm_imu_weight is None for e in errors):
        return None
    w = np.concatenate([e.arm_imu_weight for e in errors])  # (T, 2)
    arm = _arm_joints(errors, "position_cm")
    on = w > 0
    return {"arm_frames_fraction": float(on.mean()),
            "mean_weight": float(w[on].mean()) if on.any() else None,
            "arm_joints_cm_bridged": _stats(arm[on]),
            "arm_joints_cm_other": _stats(arm[~on])}


def _arm_raise_report(errors: list[FrameErrors]) -> dict | None:
    """Where the out-of-view step raised an arm: the share of arm-frames, the mean turn
    there, the elbow and wrist errors (cm) in those arm-frames and in the others, and the
    share of the moved joints that are outside the field of view in truth."""
    if any(e.arm_raise_deg is None for e in errors):
        return None
    a = np.concatenate([e.arm_raise_deg for e in errors])  # (T, 2)
    arm, arm_cls = _arm_joints(errors, "position_cm"), _arm_joints(errors, "joint_class")
    on = a > 0
    return {"arm_frames_fraction": float(on.mean()),
            "mean_turn_deg": float(a[on].mean()) if on.any() else None,
            "arm_joints_cm_raised": _stats(arm[on]),
            "arm_joints_cm_other": _stats(arm[~on]),
            "raised_joints_outside_fraction": (float(np.mean(arm_cls[on] == OUTSIDE))
                                               if on.any() else None)}


def _finite_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float).ravel()
    n_all = x.size
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "std": None, "count": 0, "missing": int(n_all)}
    return {"mean": float(x.mean()), "std": float(x.std()), "count": int(x.size),
            "missing": int(n_all - x.size)}


def _by_class(err: np.ndarray, cls: np.ndarray) -> dict:
    out = {"total": _stats(err)}
    for c, name in enumerate(CLASSES):
        out[name] = _stats(err[cls == c])
    return out


def summarize(errors: list[FrameErrors] | FrameErrors, method: str = "",
              clips: list[str] | None = None) -> dict:
    """Pool per-frame errors (one or several captures) into the report of DESIGN.md's
    ``egovip eval --json``, plus the paper's grouped rows (tables 4 and 5)."""
    if isinstance(errors, FrameErrors):
        errors = [errors]
    if not errors:
        raise InputError("summarize", "no errors to summarize")
    pos = np.concatenate([e.position_cm for e in errors])
    cls = np.concatenate([e.joint_class for e in errors])
    ori = np.concatenate([e.orientation_deg for e in errors])
    bcls = np.concatenate([e.bone_class for e in errors])
    lat = np.concatenate([e.latency_ms for e in errors])
    per_joint = {n: _by_class(pos[:, j], cls[:, j]) for j, n in enumerate(sk.JOINTS)}
    per_bone = {n: _by_class(ori[:, b], bcls[:, b]) for b, n in enumerate(sk.LIMB_BONES)}
    groups = {g: _by_class(pos[:, [sk.J[n] for n in names]], cls[:, [sk.J[n] for n in names]])
              for g, names in JOINT_GROUPS.items()}
    bidx = {n: i for i, n in enumerate(sk.LIMB_BONES)}
    bgroups = {g: _by_class(ori[:, [bidx[n] for n in names]], bcls[:, [bidx[n] for n in names]])
               for g, names in BONE_GROUPS.items()}
    finite_lat = lat[np.isfinite(lat)]
    stages: dict[str, dict] = {}
    for name in errors[0].stage_ms:
        v = np.concatenate([e.stage_ms.get(name, np.full(e.n_frames, np.nan)) for e in errors])
        v = v[np.isfinite(v)]
        if v.size:
            stages[name] = {"median": float(np.median(v)), "mean": float(v.mean()),
                            "p99": float(np.percentile(v, 99))}
    report = {
        "method": method,
        "frames": int(len(pos)),
        "position_cm": _by_class(pos, cls),
        "orientation_deg": _by_class(ori, bcls),
        "per_joint_cm": per_joint,
        "per_bone_deg": per_bone,
        "per_joint_group_cm": groups,
        "per_bone_group_deg": bgroups,
        "jitter": _finite_mean(np.concatenate([e.jerk_est for e in errors])),
        "jitter_gt": _finite_mean(np.concatenate([e.jerk_gt for e in errors])),
        "latency_ms": ({"median": float(np.median(finite_lat)),
                        "p99": float(np.percentile(finite_lat, 99))}
                       if finite_lat.size else {"median": None, "p99": None}),
        "stage_ms": stages,
        "class_fraction": {name: float(np.mean(cls == c)) for c, name in enumerate(CLASSES)},
    }
    arm_imu = _arm_imu_report(errors)
    if arm_imu is not None:
        report["arm_imu"] = arm_imu
    arm_raise = _arm_raise_report(errors)
    if arm_raise is not None:
        report["arm_out_of_view"] = arm_raise
    imu = _imu_offset_report(errors)
    if imu is not None:
        report["imu_offset_deg"] = imu
    if clips is not None:
        report["clips"] = list(clips)
    return report


def _imu_offset_report(errors: list[FrameErrors]) -> dict | None:
    """Per sensor: the calibration's ``R^W`` error against the truth over all frames (total
    and tilt) and at each capture's last frame (the mean over captures)."""
    if any(e.imu_offset_deg is None for e in errors) or len({e.imu_sites for e in errors}) != 1:
        return None
    sites = errors[0].imu_sites
    tot = np.concatenate([e.imu_offset_deg for e in errors])
    tilt = np.concatenate([e.imu_tilt_deg for e in errors])
    last = np.stack([e.imu_offset_deg[-1] for e in errors if e.n_frames])
    return {s: {"total": _stats(tot[:, i]), "tilt": _stats(tilt[:, i]),
                "last_frame_mean": float(last[:, i].mean())} for i, s in enumerate(sites)}


def evaluate(groundtruth: dict, result, method: str | None = None,
             imu_sites: Sequence[str] | None = None) -> dict:
    """:func:`frame_errors` then :func:`summarize` for one capture."""
    return summarize(frame_errors(groundtruth, result, imu_sites=imu_sites),
                     method=method or str(getattr(result, "method", "")))


# ----------------------------------------------------------------------------- tables
def _cell(s: dict) -> tuple[str, str]:
    if not s or s.get("mean") is None:
        return "N/A", "N/A"
    return f"{s['mean']:.2f}", f"{s['std']:.2f}"


_HEAD = ["tot", "vis", "occ", "out"]
_KEYS = ["total", "visible", "occluded", "outside"]


def table2_rows(reports: list[dict]) -> tuple[list[str], list[list[str]]]:
    """The paper's table 2: per method, position (cm) and orientation (deg) mean and std for
    total, visible, occluded and outside-FoV."""
    header = ["method"]
    for unit in ("cm", "deg"):
        for h in _HEAD:
            header += [f"mu_{unit}^{h}", f"sigma_{unit}^{h}"]
    rows = []
    for r in reports:
        row = [r["method"]]
        for key in ("position_cm", "orientation_deg"):
            for k in _KEYS:
                row += list(_cell(r[key][k]))
        rows.append(row)
    return header, rows


def _group_rows(groups: dict, unit: str) -> tuple[list[str], list[list[str]]]:
    header = [""] + [f"{m}_{unit}^{h}" for h in _HEAD for m in ("mu", "sigma")]
    rows = []
    for name, by in groups.items():
        row = [name]
        for k in _KEYS:
            row += list(_cell(by[k]))
        rows.append(row)
    return header, rows


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def format_report(report: dict, per_joint: bool = True) -> str:
    """Tables 2, 4 and 5 (Markdown) plus jitter, latency and stage times of one report."""
    out = [f"## {report['method']}: {report['frames']} frames", "",
           "Table 2 (position cm, orientation deg; mean and std):", "",
           markdown_table(*table2_rows([report])), "",
           "Table 4 (per joint, cm):", "",
           markdown_table(*_group_rows(report["per_joint_group_cm"], "cm")), "",
           "Table 5 (per bone, deg):", "",
           markdown_table(*_group_rows(report["per_bone_group_deg"], "deg")), ""]
    if per_joint:
        out += ["Per joint (cm):", "", markdown_table(*_group_rows(report["per_joint_cm"], "cm")),
                "", "Per bone (deg):", "",
                markdown_table(*_group_rows(report["per_bone_deg"], "deg")), ""]
    lat = report["latency_ms"]
    jit = report["jitter"]
    out.append(f"jitter {jit:.1f} m/s^3 (ground truth {report['jitter_gt']:.1f}); "
               if jit is not None else "jitter n/a; ")
    if lat["median"] is not None:
        out[-1] += f"latency median {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms"
    if report.get("stage_ms"):
        out.append("stages (median ms): " + ", ".join(
            f"{k} {v['median']:.2f}" for k, v in report["stage_ms"].items()))
    frac = report["class_fraction"]
    out.append("joint classes: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in frac.items()))
    def arm_line(what: str, rep: dict, acted: str, detail: str, tail: str = "") -> str:
        here, other = rep[f"arm_joints_cm_{acted}"], rep["arm_joints_cm_other"]
        rest = f", {other['mean']:.2f} cm elsewhere" if other["mean"] is not None else ""
        return (f"{what} an arm in {100 * rep['arm_frames_fraction']:.1f} % of arm-frames "
                f"({detail}): its elbow and wrist {here['mean']:.2f} cm off there{rest}{tail}")

    arm = report.get("arm_imu")
    if arm is not None and arm["mean_weight"] is not None:
        out.append(arm_line("wrist IMUs bridged", arm, "bridged",
                            f"mean share {arm['mean_weight']:.2f}"))
    up = report.get("arm_out_of_view")
    if up is not None and up["mean_turn_deg"] is not None:
        out.append(arm_line("out-of-view step raised", up, "raised",
                            f"mean turn {up['mean_turn_deg']:.1f} deg",
                            f"; {100 * up['raised_joints_outside_fraction']:.0f} % of them "
                            "outside the view in truth"))
    imu = report.get("imu_offset_deg")
    if imu:
        out.append("IMU offsets against the truth, deg (mean over frames, tilt, at the end): " +
                   "; ".join(f"{s} {v['total']['mean']:.1f} / {v['tilt']['mean']:.1f} / "
                             f"{v['last_frame_mean']:.1f}" for s, v in imu.items()
                             if v["total"]["mean"] is not None))
    return "\n".join(out) + "\n"


__all__ = [
    "BONE_GROUPS",
    "CLASSES",
    "JOINT_GROUPS",
    "FrameErrors",
    "evaluate",
    "format_report",
    "frame_errors",
    "joint_classes",
    "markdown_table",
    "rotation_angle_deg",
    "summarize",
    "table2_rows",
]
