"""How well can the thighs be told from the sensors at all? A check with clean inputs.

The thighs carry no IMU and are seen in 4-7 % of the frames, so ``ours`` takes them from the
orientation network (4.5), and its thigh error is what keeps ``ours`` above the paper's 3.3 cm
(docs/results.md, "What the missed targets would take"). This script asks whether a better
estimator could be trained from the same data, by removing every run-time error:

* **clean inputs**: the features of eq. 11-12 plus the body cues, computed with the true IMU
  offsets ``R^W``, the true root and exact visual directions wherever the stereo rule sees a
  bone (``OrientAugmentConfig.clean()``), on every window of the dataset's test split;
* **the shipped network** (or ``--orient-net``) on those windows;
* **a fresh estimator** trained on the train split's clean windows for the thighs alone: a
  two-layer MLP over every ``--stride``-th frame of the same 20-frame window, loss
  ``1 - cos`` of the thighs' directions (what the knee and ankle positions depend on), AdamW,
  ``--epochs`` passes;
* **the baseline** "thigh = lower leg" (the knee straight).

It prints the thighs' direction error (degrees, test windows; the MLP's train error too)::

    .venv/bin/python benchmarks/thigh_bound.py build/ds_bandai --json build/thigh_bound.json

Reading it: the MLP's train error against its test error says how much is generalisation
(more varied training motion would help) rather than information (no estimator could).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from egovip import geometry as geo
from egovip.errors import InputError
from egovip.fusion.orient_data import (
    LOWER_BONES,
    UPPER_BONES,
    OrientAugmentConfig,
    decode_output,
    load_split,
    sequence_features,
    window_indices,
)
from egovip.fusion.orient_net import OrientationNetwork
from egovip.pipeline import default_orient_path

log = logging.getLogger("thigh_bound")

THIGHS = [UPPER_BONES.index("l_thigh"), UPPER_BONES.index("r_thigh")]
LOWER_LEGS = [LOWER_BONES.index("l_lower_leg"), LOWER_BONES.index("r_lower_leg")]


def clean_windows(sequences, window: int, body_cues: bool) -> tuple[np.ndarray, np.ndarray]:
    """Clean features of every window (N, window, F) and the true thigh directions in the
    root frame (N, 2, 3) of its last frame."""
    xs, ds = [], []
    for seq in sequences:
        f = sequence_features(seq, OrientAugmentConfig.clean(), body_cues=body_cues)
        xs.append(f.x[window_indices(len(f.x), window)])
        ds.append(f.y.reshape(-1, 4, 3, 3)[..., 1][:, THIGHS])  # y columns: the directions
    return np.concatenate(xs), np.concatenate(ds)


def direction_error_deg(d_pred: np.ndarray, d_true: np.ndarray) -> np.ndarray:
    """Angles (degrees) between direction arrays (..., 3); the prediction need not be unit."""
    return np.degrees(geo.angle_between(d_pred, d_true))


def network_thighs(net: OrientationNetwork, x: np.ndarray, batch: int = 1024) -> np.ndarray:
    """The network's thigh directions in the root frame (N, 2, 3) for windows x."""
    y = np.concatenate([net.predict_root(x[i : i + batch]) for i in range(0, len(x), batch)])
    return decode_output(y)[..., 1][:, THIGHS]


def train_mlp(x_tr, d_tr, x_te, d_te, width: int, dropout: float, epochs: int, lr: float,
              seed: int, threads: int) -> dict:
    """The fresh estimator: thigh directions from flattened windows. Returns its errors."""
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-3
    X_tr = torch.from_numpy(((x_tr - mu) / sd).astype(np.float32))
    X_te = torch.from_numpy(((x_te - mu) / sd).astype(np.float32))
    D_tr = torch.from_numpy(d_tr.astype(np.float32))
    net = torch.nn.Sequential(
        torch.nn.Linear(X_tr.shape[1], width), torch.nn.GELU(), torch.nn.Dropout(dropout),
        torch.nn.Linear(width, width), torch.nn.GELU(), torch.nn.Dropout(dropout),
        torch.nn.Linear(width, 6))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-2)
    steps = epochs * ((len(X_tr) + 255) // 256)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)

    def predict(X) -> np.ndarray:
        net.eval()
        with torch.no_grad():
            return np.concatenate([net(X[i : i + 4096]).view(-1, 2, 3).numpy()
                                   for i in range(0, len(X), 4096)])

    for epoch in range(epochs):
        net.train()
        perm = torch.randperm(len(X_tr), generator=gen)
        for i in range(0, len(perm), 256):
            b = perm[i : i + 256]
            p = net(X_tr[b]).view(-1, 2, 3)
            loss = (1.0 - torch.nn.functional.cosine_similarity(p, D_tr[b], dim=-1)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if (epoch + 1) % 10 == 0 or epoch + 1 == epochs:
            log.info("MLP epoch %d: test thigh error %.2f deg", epoch + 1,
                     direction_error_deg(predict(X_te), d_te).mean())
    sub = np.random.default_rng(seed).choice(len(X_tr), min(len(X_tr), 20000), replace=False)
    return {"train": direction_error_deg(predict(X_tr[sub]), d_tr[sub]),
            "test": direction_error_deg(predict(X_te), d_te)}


def _row(name: str, err: np.ndarray) -> dict:
    return {"estimator": name, "mean_deg": round(float(err.mean()), 2),
            "l_thigh_deg": round(float(err[:, 0].mean()), 2),
            "r_thigh_deg": round(float(err[:, 1].mean()), 2),
            "median_deg": round(float(np.median(err)), 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="an egovip dataset folder (sequences/train, test)")
    ap.add_argument("--orient-net", type=Path, default=None,
                    help="orientation network (default: the shipped one)")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--dropout", type=float, default=0.4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--stride", type=int, default=2, help="MLP: every n-th frame of the window")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.epochs < 1 or args.width < 1 or args.stride < 1:
            raise InputError("thigh_bound", "--epochs, --width and --stride must be >= 1")
        net = OrientationNetwork.from_file(args.orient_net or default_orient_path(body_cues=True))
        train, test = load_split(args.dataset, "train"), load_split(args.dataset, "test")
        if not train or not test:
            raise InputError(args.dataset, "needs sequences in both sequences/train and "
                                           "sequences/test (egovip dataset --image-stride 0)")
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    x_tr, d_tr = clean_windows(train, net.window, net.body_cues)
    x_te, d_te = clean_windows(test, net.window, net.body_cues)
    log.info("%d train / %d test windows (%d / %d sequences), %.0f s", len(x_tr), len(x_te),
             len(train), len(test), time.perf_counter() - t0)
    rows = []
    # the last frame's lower legs (the window's last row, eq. 11 R^N, y column)
    lower = x_te[:, -1, :36].reshape(-1, 4, 3, 3)[..., 1][:, LOWER_LEGS]
    rows.append(_row("thigh = lower leg (clean)", direction_error_deg(lower, d_te)))
    rows.append(_row("shipped network (clean inputs)",
                     direction_error_deg(network_thighs(net, x_te), d_te)))
    flat = lambda x: x[:, :: -args.stride][:, ::-1].reshape(len(x), -1)  # noqa: E731
    mlp = train_mlp(flat(x_tr), d_tr, flat(x_te), d_te, args.width, args.dropout, args.epochs,
                    args.lr, args.seed, args.threads)
    rows.append(_row("fresh MLP (clean inputs), train windows", mlp["train"]))
    rows.append(_row("fresh MLP (clean inputs), test windows", mlp["test"]))
    print("| estimator | thighs, mean deg | l_thigh | r_thigh | median |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['estimator']} | {r['mean_deg']:.2f} | {r['l_thigh_deg']:.2f} | "
              f"{r['r_thigh_deg']:.2f} | {r['median_deg']:.2f} |")
    if args.json:
        args.json.write_text(json.dumps({"dataset": str(args.dataset), "config": vars(args) | {
            "dataset": str(args.dataset), "orient_net": str(args.orient_net),
            "json": str(args.json)}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
