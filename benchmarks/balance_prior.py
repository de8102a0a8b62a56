"""The quiet-standing balance prior's offset (``BalanceConfig.ankle_offset_m``) from a dataset.

Over every training sequence of an ``egovip dataset`` folder (``sequences/<split>/*.npz``:
the ground-truth joints and root rotations, the simulated ankle sensors), the frames that
the pipeline's own stillness test (:class:`egovip.pipeline.QuietStandingBalance`, from the
ankle sensors' reported orientations and specific force) calls quiet standing, and there the
true mid-ankle point's offset from the true upper body's centre of mass along the heading.
Prints its median (the shipped value), mean, spread and the test's precision and recall
against the true ankles' stillness (both slower than 0.1 m/s)::

    .venv/bin/python benchmarks/balance_prior.py build/ds_trb5 --split train
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_npz
from egovip.geometry import quat_wxyz_to_matrix
from egovip.pipeline import BalanceConfig, QuietStandingBalance, upper_body_com

_ANKLES = [sk.J["l_ankle"], sk.J["r_ankle"]]


def sequence_offsets(path: Path, config: BalanceConfig) -> tuple[np.ndarray, np.ndarray]:
    """(offsets at the frames called standing, (called, truly still) flags per frame)."""
    a = load_npz(path, "sequence file")
    missing = [k for k in ("imu_sites", "imu_quat", "imu_acc", "gt_joints", "gt_root_rot", "fps")
               if k not in a]
    if missing:
        raise InputError(path, f"not an egovip dataset sequence: lacks {', '.join(missing)}")
    sites = [str(s) for s in a["imu_sites"]]
    if "l_ankle" not in sites or "r_ankle" not in sites:
        raise InputError(path, f"has no ankle sensors (sites {sites})")
    idx = [sites.index("l_ankle"), sites.index("r_ankle")]
    fps = float(a["fps"])
    J = a["gt_joints"]
    R_I = quat_wxyz_to_matrix(a["imu_quat"][:, idx])
    acc = a["imu_acc"][:, idx]
    test = QuietStandingBalance(config, fps)
    called = np.array([test._is_still(R_I[t], acc[t]) for t in range(len(J))])
    speed = np.linalg.norm(np.gradient(J[:, _ANKLES], axis=0), axis=-1) * fps
    still = (speed < 0.1).all(1)
    fwd = a["gt_root_rot"][:, :, 1].copy()
    fwd[:, 2] = 0.0
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    off = np.array([(J[t, _ANKLES].mean(0) - upper_body_com(J[t])) @ fwd[t]
                    for t in np.flatnonzero(called)])
    return off, np.stack([called, still], 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--split", default="train", choices=["train", "val"])
    args = ap.parse_args(argv)
    files = sorted((args.dataset / "sequences" / args.split).glob("*.npz"))
    if not files:
        raise SystemExit(f"{args.dataset}: no sequences/{args.split}/*.npz (an egovip dataset)")
    config = BalanceConfig()
    offs, flags = [], []
    for f in files:
        try:
            o, fl = sequence_offsets(f, config)
        except InputError as e:
            raise SystemExit(f"balance_prior: {e}") from None
        offs.append(o)
        flags.append(fl)
    o, fl = np.concatenate(offs), np.concatenate(flags)
    tp = int((fl[:, 0] & fl[:, 1]).sum())
    sys.stdout.write(
        f"{len(files)} sequences, {len(fl)} frames, {len(o)} called quiet standing "
        f"(precision {tp / max(int(fl[:, 0].sum()), 1):.3f}, recall "
        f"{tp / max(int(fl[:, 1].sum()), 1):.3f} against the true ankles' stillness)\n"
        f"mid-ankle minus upper-body centre of mass along the heading: median "
        f"{np.median(o):+.4f} m, mean {o.mean():+.4f}, "
        f"std {o.std():.4f}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
