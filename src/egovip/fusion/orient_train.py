"""Training of the orientation network (paper 4.5): ``egovip train orient --data DIR --out DIR``.

``train_orient(data_dir, out_dir, config)`` trains ``OrientTransformer`` on the windows of
``DIR/sequences/train/*.npz`` (``egovip dataset``; ``data_dir`` may also be a list of such
folders, e.g. built-in motions and Bandai clips) with eq. 13 and AdamW, validates every epoch on
the ``val`` split (``test`` when ``val`` is empty), and writes into ``out_dir``:

* ``last.pt`` (model, optimizer, schedule, epoch, best so far: a killed run resumes from it),
  ``best.pt`` (the weights with the lowest validation upper-bone angle error),
* ``loss_log.jsonl`` (one JSON object per epoch), ``config.json``,
* ``orient_net.onnx`` (opset 17; checked against PyTorch, max |difference| < 1e-4),
* ``orient_net.md`` and ``orient_net.json``: the model card (data, exact command, seed, time,
  metrics on val and test against the baselines "upper bone = lower bone" and "the visual
  direction where seen").

Everything random derives from ``config.seed``: the weights' initialisation, each epoch's
augmentation pass (``(seed, epoch)``) and window order, so a resumed run draws what an
uninterrupted one would have (up to dropout masks, whose torch RNG state is restored too).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from egovip import geometry as geo
from egovip.errors import InputError, load_json, require_file
from egovip.fusion.orient_data import (
    ROT,
    UPPER_BONES,
    VIS_DIR,
    WINDOW,
    OrientAugmentConfig,
    OrientWindowDataset,
    decode_output,
    load_split,
)
from egovip.fusion.orient_net import (
    ARM_OUTPUTS,
    QUANT_KEY,
    THIGH_OUTPUTS,
    OrientationNetwork,
    OrientEnsemble,
    OrientLimbSplit,
    OrientMLP,
    OrientNetConfig,
    OrientTransformer,
    QuantizeConfig,
    build_orient_model,
    compose_limb_split_onnx,
    export_onnx,
    orient_loss,
    quantize_onnx,
    visual_skip,
)

log = logging.getLogger(__name__)

ONNX_NAME = "orient_net.onnx"


@dataclass
class OrientTrainConfig:
    """How the orientation network is trained (saved as ``config.json`` beside the weights)."""

    epochs: int = 40
    """Passes over the training windows (each with a fresh augmentation draw)."""
    batch_size: int = 128
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warm-up, then cosine decay to 5 %)."""
    weight_decay: float = 1e-2
    warmup_steps: int = 200
    grad_clip: float = 1.0
    """Clip the gradient norm at this value (0: off)."""
    dir_weight: float = 1.0
    """Weight of the acos direction term of eq. 13."""
    unseen_dir_weight: float = 0.0
    """egovip option (0: the paper): the direction term also for bones not seen, with this
    weight relative to the seen ones (``orient_loss``)."""
    bone_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """egovip option: weight of each upper bone (``UPPER_BONES`` order) in the loss and in the
    choice of ``best.pt`` (the weighted mean of the per-bone errors); ``0, 0, 1, 1`` trains a
    thighs-only network for ``orient-ensemble --leg-runs``."""
    outside_weight: float = 1.0
    """egovip option (1: the paper): weight in both loss terms of a bone whose limb (its tip
    or the lower bone's tip) is outside both fields of view in the window's last frame
    (``orient_data.upper_bone_outside``). Those are the frames the evaluation's outside-FoV
    class measures, and the network has only the IMU there."""
    seed: int = 0
    max_minutes: float | None = None
    """Stop after the epoch that exceeds this much training time (summed over resumes)."""
    resume: bool = True
    """Continue from ``out_dir/last.pt`` when it exists."""
    threads: int = 1
    """torch intra-op threads (1 on a shared 2-core machine: 2 threads on a busy CPU were 15x
    slower per step, measured)."""
    window_fraction: float = 0.5
    """Fraction of the training windows used per epoch (a random subset each epoch: windows one
    frame apart are nearly the same sample)."""
    val_split: str = "val"
    """Split for model selection; ``test`` is used when it is empty."""
    net: OrientNetConfig = field(default_factory=OrientNetConfig)
    augment: OrientAugmentConfig = field(default_factory=OrientAugmentConfig)

    def __post_init__(self) -> None:
        w = tuple(float(v) for v in self.bone_weights)
        if len(w) != 4 or not all(np.isfinite(v) and v >= 0 for v in w) or sum(w) <= 0:
            raise InputError("bone_weights", "must be 4 finite numbers >= 0, not all 0, got "
                             f"{list(self.bone_weights)}")
        self.bone_weights = w
        ow = self.outside_weight
        if isinstance(ow, bool) or not isinstance(ow, int | float) or not (
                np.isfinite(ow) and ow > 0):
            raise InputError("outside_weight", f"must be a finite number > 0, got {ow!r}")
        self.outside_weight = float(ow)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> OrientTrainConfig:
        d = dict(d)
        if "bone_weights" in d:
            d["bone_weights"] = tuple(d["bone_weights"])
        net = OrientNetConfig(**d.pop("net", {}))
        aug = dict(d.pop("augment", {}))
        for k in ("dir_noise_deg", "speed_range"):
            if k in aug:
                aug[k] = tuple(aug[k])
        return cls(net=net, augment=OrientAugmentConfig(**aug), **d)


@dataclass
class OrientTrainResult:
    """What ``train_orient`` produced."""

    onnx_path: Path
    card_path: Path
    epochs_done: int
    best_epoch: int
    metrics: dict
    """``{"val": evaluate_orient(...), "test": ...}`` of the exported network."""
    onnx_max_abs_diff: float
    train_seconds: float


# ----------------------------------------------------------------------------- evaluation


def _stats(err_deg: np.ndarray, mask: np.ndarray | None = None) -> dict:
    e = err_deg if mask is None else err_deg[mask]
    if e.size == 0:
        return {"mean": None, "median": None, "count": 0}
    return {"mean": float(e.mean()), "median": float(np.median(e)), "count": int(e.size)}


def orientation_errors(R_pred: np.ndarray, R_true: np.ndarray, seen: np.ndarray) -> dict:
    """Rotation angle (of ``R_pred^T R_true``) and direction (y axis) errors in degrees of
    (N, 4, 3, 3) predictions, overall, where the bone was seen (N, 4) and where not, per bone."""
    rot = np.degrees(geo.relative_angle(R_pred, R_true))
    dirs = np.degrees(geo.angle_between(R_pred[..., :, 1], R_true[..., :, 1]))
    def split(e):
        return {"all": _stats(e), "seen": _stats(e, seen), "unseen": _stats(e, ~seen)}

    return {"rot_deg": split(rot), "dir_deg": split(dirs),
            "per_bone_rot_deg": {b: float(rot[:, i].mean()) for i, b in enumerate(UPPER_BONES)}}


def evaluate_orient(predict, dataset: OrientWindowDataset, batch: int = 1024) -> dict:
    """Errors of ``predict(x (B, n, 72) float32) -> y (B, 36)`` on every window of ``dataset``
    (its current pass), next to two baselines: ``lower`` (the upper bone takes the calibrated
    lower bone's rotation, the last frame's input) and ``visual`` (the input visual direction,
    where seen; direction only)."""
    ys, xs_last, y_true, seen = [], [], [], []
    for i in range(0, len(dataset), batch):
        x, y, s = dataset.window_arrays(np.arange(i, min(i + batch, len(dataset))))
        ys.append(np.asarray(predict(x)))
        xs_last.append(x[:, -1])
        y_true.append(y)
        seen.append(s)
    y_pred, x_last = np.concatenate(ys), np.concatenate(xs_last)
    y_true, seen = np.concatenate(y_true), np.concatenate(seen).astype(bool)
    N = len(y_true)
    R_true = y_true.reshape(N, 4, 3, 3).astype(float)
    R_pred = geo.project_to_so3(y_pred.reshape(N, 4, 3, 3).astype(float))
    R_lower = geo.project_to_so3(x_last[:, ROT].reshape(N, 4, 3, 3).astype(float))
    d_vis = x_last[:, VIS_DIR].reshape(N, 4, 3).astype(float)
    vis_err = np.degrees(geo.angle_between(d_vis, R_true[..., :, 1]))
    outside = dataset.outside_at(np.arange(N))
    rot = np.degrees(geo.relative_angle(R_pred, R_true))
    return {
        "windows": N,
        "seen_fraction": float(seen.mean()),
        "outside_fraction": float(outside.mean()),
        "net": orientation_errors(R_pred, R_true, seen),
        "net_outside_rot_deg": {b: _stats(rot[:, i], outside[:, i])
                                for i, b in enumerate(UPPER_BONES)},
        "lower": orientation_errors(R_lower, R_true, seen),
        "visual": {"dir_deg": {"seen": _stats(vis_err, seen)}},
    }


def _torch_predict(model: OrientTransformer | OrientMLP):
    def predict(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model(torch.from_numpy(x)).numpy()

    return predict


# ----------------------------------------------------------------------------- training


def _lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        p = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * p))

    return f


def _eval_augment(aug: OrientAugmentConfig) -> OrientAugmentConfig:
    """Validation keeps the input corruption but not the window-level blinding (a random draw
    per call would make the numbers move), the limb rotations (they make new poses, not
    sensor errors) nor the time warp (held-out motions are scored at their own speed)."""
    return dataclasses.replace(aug, window_blind_prob=0.0, limb_rotation_prob=0.0,
                               speed_range=(1.0, 1.0))


def _data_dirs(data_dir) -> list[Path]:
    if isinstance(data_dir, str | Path):
        return [Path(data_dir)]
    dirs = [Path(d) for d in data_dir]
    if not dirs:
        raise InputError("data", "no dataset folder given")
    return dirs


def _load(dirs: list[Path], split: str) -> list:
    return [s for d in dirs for s in load_split(d, split)]


def _load_splits(dirs: list[Path], config: OrientTrainConfig):
    train = _load(dirs, "train")
    if not train:
        where = ", ".join(str(d / "sequences" / "train") for d in dirs)
        raise InputError(where, "no training sequences (*.npz); build them with "
                         "'egovip dataset ... --image-stride 0'")
    val_split = config.val_split
    val = _load(dirs, val_split)
    if not val:
        log.warning("split %r is empty; validating on 'test'", val_split)
        val_split, val = "test", _load(dirs, "test")
    if not val:
        where = ", ".join(str(d / "sequences") for d in dirs)
        raise InputError(where, "no validation sequences (val or test split)")
    return train, val_split, val


def _skip_numpy(skip: str, x: np.ndarray) -> np.ndarray | float:
    """The network's skip term for per-frame features x (N, 72) (for the initial output bias)."""
    if skip == "none":
        return 0.0
    if skip == "lower":
        return x[:, ROT]
    return visual_skip(torch.from_numpy(x)).numpy()


def _save(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


@dataclass
class EpochRun:
    """The resumable state of an epoch-based training run (the orientation network, DIP):
    AdamW with warm-up + cosine, the run's ``last.pt``, ``config.json`` and ``loss_log.jsonl``."""

    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    start_epoch: int
    best: float
    best_epoch: int
    elapsed: float
    log_path: Path

    @classmethod
    def start(cls, model: torch.nn.Module, cfg, state: dict | None, steps_per_epoch: int,
              out: Path, unit: str) -> EpochRun:
        """Build the optimizer and schedule (``cfg``: lr, weight_decay, warmup_steps, epochs),
        restore them from ``state`` (a ``last.pt``) when resuming, write ``config.json``, and
        start a fresh loss log for a fresh run."""
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, _lr_lambda(cfg.warmup_steps, cfg.epochs * steps_per_epoch))
        run = cls(opt, sched, 0, math.inf, -1, 0.0, out / "loss_log.jsonl")
        if state is not None:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            torch.set_rng_state(state["torch_rng"])
            run.start_epoch, run.best, run.best_epoch = state["epoch"], state["best"], state["best_epoch"]
            run.elapsed = state["elapsed_s"]
            log.info("resuming %s at epoch %d (best %.2f %s at epoch %d)", out / "last.pt",
                     run.start_epoch, run.best, unit, run.best_epoch)
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        if state is None:
            run.log_path.unlink(missing_ok=True)  # a fresh run starts a fresh log
        return run

    def optimize(self, model: torch.nn.Module, loss: torch.Tensor, grad_clip: float) -> None:
        """One step: backward, gradient clip, AdamW, schedule."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        self.opt.step()
        self.sched.step()

    def end_epoch(self, out: Path, model: torch.nn.Module, cfg, stats: dict, epoch: int,
                  row: dict, score: float, best_extra: dict) -> None:
        """Log ``row``; keep ``best.pt`` when ``score`` (lower is better) improves; write
        ``last.pt`` (the resume state)."""
        with self.log_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if score < self.best:
            self.best, self.best_epoch = score, epoch + 1
            _save(out / "best.pt", {"model": model.state_dict(), "config": cfg.to_dict(),
                                    "stats": stats, "epoch": epoch + 1, **best_extra})
        _save(out / "last.pt", {"model": model.state_dict(), "optimizer": self.opt.state_dict(),
                                "scheduler": self.sched.state_dict(),
                                "torch_rng": torch.get_rng_state(), "epoch": epoch + 1,
                                "best": self.best, "best_epoch": self.best_epoch,
                                "elapsed_s": self.elapsed, "config": cfg.to_dict(), "stats": stats})


def train_orient(
    data_dir: str | Path | list[str | Path],
    out_dir: str | Path,
    config: OrientTrainConfig | None = None,
    command: str | None = None,
) -> OrientTrainResult:
    """Train, export and document the orientation network (see the module docstring).
    ``command`` is recorded in the model card (default: this process's command line)."""
    from tqdm import tqdm

    cfg = config or OrientTrainConfig()
    data_dir, out = _data_dirs(data_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    command = command or shlex.join(["egovip", *sys.argv[1:]])
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    train_seqs, val_split, val_seqs = _load_splits(data_dir, cfg)
    train_ds = OrientWindowDataset(train_seqs, cfg.augment, seed=cfg.seed, window=cfg.net.window,
                                   body_cues=cfg.net.body_cues)
    val_ds = OrientWindowDataset(val_seqs, _eval_augment(cfg.augment), seed=cfg.seed + 1,
                                 window=cfg.net.window, fixed=True, body_cues=cfg.net.body_cues)
    log.info("train: %d sequences, %d windows; %s: %d sequences, %d windows", len(train_seqs),
             len(train_ds), val_split, len(val_seqs), len(val_ds))

    ckpt_path, best_path = out / "last.pt", out / "best.pt"
    state = torch.load(ckpt_path, weights_only=False) if cfg.resume and ckpt_path.exists() else None
    if state is not None and OrientNetConfig(**state["config"]["net"]) != cfg.net:
        raise InputError(ckpt_path, f"was trained with network {state['config']['net']}, not "
                         f"{cfg.net.to_dict()}; use another --out or --no-resume")
    if state is None:
        mean, std = train_ds.feature_stats()
        y0 = train_ds.y - _skip_numpy(cfg.net.skip, train_ds.x)
        stats = {"feature_mean": mean, "feature_std": std, "output_mean": y0.mean(0)}
    else:
        stats = state["stats"]
    model = build_orient_model(cfg.net, **stats)
    if not 0.0 < cfg.window_fraction <= 1.0:
        raise InputError("window_fraction", f"must be in (0, 1], got {cfg.window_fraction}")
    n_per_epoch = max(1, round(cfg.window_fraction * len(train_ds)))
    steps_per_epoch = math.ceil(n_per_epoch / cfg.batch_size)
    w_bone = torch.tensor(cfg.bone_weights, dtype=torch.float32)
    run = EpochRun.start(model, cfg, state, steps_per_epoch, out, "deg")
    start_epoch, elapsed = run.start_epoch, run.elapsed
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if cfg.max_minutes is not None and elapsed > 60.0 * cfg.max_minutes:
            log.info("time budget of %.1f min reached after %d epochs", cfg.max_minutes, epoch)
            break
        t0 = time.perf_counter()
        train_ds.set_epoch(epoch)
        order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train_ds))[:n_per_epoch]
        if len(order) < n_per_epoch:  # a time-warped pass can be shorter than the first one
            order = np.resize(order, n_per_epoch)
        model.train()
        sums = np.zeros(3)
        bar = tqdm(range(steps_per_epoch), desc=f"orient epoch {epoch + 1}/{cfg.epochs}",
                   leave=False, disable=None)
        for k in bar:
            b = train_ds.get_batch(order[k * cfg.batch_size : (k + 1) * cfg.batch_size])
            w_out = (None if cfg.outside_weight == 1.0
                     else 1.0 + (cfg.outside_weight - 1.0) * b.outside)
            loss = orient_loss(model(b.x), b.y, b.seen, cfg.dir_weight,
                               unseen_dir_weight=cfg.unseen_dir_weight, bone_weights=w_bone,
                               sample_weights=w_out)
            run.optimize(model, loss.total, cfg.grad_clip)
            sums += [loss.total.item(), loss.mse.item(), loss.direction.item()]
            bar.set_postfix(loss=f"{sums[0] / (k + 1):.4f}")
        train_loss = sums / steps_per_epoch

        model.eval()
        val_loss = _val_loss(model, val_ds, cfg.dir_weight)
        metrics = evaluate_orient(_torch_predict(model), val_ds)
        rot = score = metrics["net"]["rot_deg"]["all"]["mean"]
        if cfg.bone_weights != (1.0, 1.0, 1.0, 1.0):  # choose best.pt by the weighted bones
            per = metrics["net"]["per_bone_rot_deg"]
            score = float(np.average([per[b] for b in UPPER_BONES], weights=cfg.bone_weights))
        elapsed += time.perf_counter() - t0
        run.elapsed = elapsed
        row = {"epoch": epoch + 1, "step": (epoch + 1) * steps_per_epoch,
               "lr": run.opt.param_groups[0]["lr"], "train_loss": train_loss[0],
               "train_mse": train_loss[1], "train_dir": train_loss[2], "val_loss": val_loss,
               "val_rot_deg": rot, "val_dir_deg": metrics["net"]["dir_deg"]["all"]["mean"],
               "elapsed_s": elapsed}
        log.info("epoch %d: train %.4f, %s loss %.4f, upper-bone error %.2f deg (dir %.2f)",
                 epoch + 1, train_loss[0], val_split, val_loss, rot, row["val_dir_deg"])
        if score != rot:
            row["val_score_deg"] = score
        run.end_epoch(out, model, cfg, stats, epoch, row, score, {"val_rot_deg": rot})
    else:
        epoch = max(cfg.epochs, start_epoch)
    if not best_path.exists():
        raise InputError(out, "no epoch was trained (epochs already done or a zero time budget), "
                         "and there is no best.pt")

    best_state = torch.load(best_path, weights_only=False)
    model.load_state_dict(best_state["model"])
    model.eval()
    return _finish(model, cfg, data_dir, out, command, epoch, best_state["epoch"], elapsed,
                   {val_split: val_ds}, train_seqs)


def _val_loss(model: OrientTransformer | OrientMLP, ds: OrientWindowDataset, dir_weight: float) -> float:
    total, n = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(ds), 1024):
            b = ds.get_batch(np.arange(i, min(i + 1024, len(ds))))
            total += orient_loss(model(b.x), b.y, b.seen, dir_weight).total.item() * len(b.y)
            n += len(b.y)
    return total / n


def _onnx_latency_ms(net: OrientationNetwork, x: np.ndarray, n: int = 300) -> float:
    """Median wall time of one ``step`` (a single window, batch 1), milliseconds."""
    R = np.eye(3)
    net.reset()
    for k in range(20):
        net.step(x[k % len(x)], R)
    times = []
    for k in range(n):
        t0 = time.perf_counter()
        net.step(x[k % len(x)], R)
        times.append(time.perf_counter() - t0)
    net.reset()
    return float(np.median(times) * 1e3)


def _export_and_evaluate(model, out: Path, metadata: dict, eval_sets: dict):
    """Export ``model`` to ``out/orient_net.onnx``, check the ONNX file against PyTorch (an
    error beyond 1e-4), evaluate it on every split of ``eval_sets`` and time one ``step``.
    Returns (onnx_path, max |difference|, metrics, step latency in ms)."""
    onnx_path = export_onnx(model, out / ONNX_NAME, metadata=metadata)
    net = OrientationNetwork.from_file(onnx_path)
    ds0 = next(iter(eval_sets.values()))
    x, _, _ = ds0.window_arrays(np.arange(min(256, len(ds0))))
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    diff = float(np.abs(net.predict_root(x) - ref).max())
    if diff > 1e-4:
        raise RuntimeError(f"ONNX export {onnx_path} differs from PyTorch by {diff:.2e} (> 1e-4)")
    log.info("ONNX == PyTorch within %.2e", diff)
    return onnx_path, diff, _evaluate_onnx(net, eval_sets), _onnx_latency_ms(net, x[:, -1])


def _evaluate_onnx(net: OrientationNetwork, eval_sets: dict) -> dict:
    """``evaluate_orient`` of an exported network on every split of ``eval_sets``."""
    metrics = {}
    for split, ds in eval_sets.items():
        metrics[split] = evaluate_orient(net.predict_root, ds)
        metrics[split]["sequences"] = len(ds.sequences)
    return metrics


def _licence_lines(data: dict) -> list[str]:
    """The model card's licence line when Bandai clips were in the data (else none)."""
    if not data.get("bandai"):
        return []
    return ["- Licence: trained on Bandai-Namco-Research-Motiondataset clips (CC BY-NC 4.0, "
            "(c) 2022 Bandai Namco Research Inc.): these weights are for non-commercial use "
            "only."]


def _write_card_md(out: Path, lines: list[str], metrics: dict) -> Path:
    """``out/orient_net.md``: the card's lines, then its tables of held-out errors."""
    path = out / "orient_net.md"
    path.write_text("\n".join(lines + _metric_lines(metrics)) + "\n")
    return path


def _eval_sets(dirs: list[Path], cfg: OrientTrainConfig, given: dict | None = None) -> dict:
    """val and test window sets (those in ``given`` reused) with the evaluation corruption."""
    sets = {}
    for split in ("val", "test"):
        ds = (given or {}).get(split)
        if ds is None:
            seqs = _load(dirs, split)
            if not seqs:
                continue
            ds = OrientWindowDataset(seqs, _eval_augment(cfg.augment), seed=cfg.seed + 1,
                                     window=cfg.net.window, fixed=True,
                                     body_cues=cfg.net.body_cues)
        sets[split] = ds
    return sets


def _finish(model, cfg, data_dir, out, command, epochs_done, best_epoch, elapsed, eval_sets,
            train_seqs) -> OrientTrainResult:
    sets = _eval_sets(data_dir, cfg, eval_sets)
    onnx_path, diff, metrics, latency = _export_and_evaluate(model, out, {
        "fps": next(iter(sets.values())).fps, "seed": cfg.seed, "epoch": best_epoch}, sets)
    card = write_model_card(out, cfg, data_dir, command, epochs_done, best_epoch, elapsed, metrics,
                            diff, latency, train_seqs, model)
    return OrientTrainResult(onnx_path=onnx_path, card_path=card, epochs_done=epochs_done,
                             best_epoch=best_epoch, metrics=metrics, onnx_max_abs_diff=diff,
                             train_seconds=elapsed)


# ----------------------------------------------------------------------------- model card


def _data_summary(dirs: list[Path], train_seqs) -> dict:
    info: dict = {"dirs": [], "train_sequences": len(train_seqs),
                  "train_frames": int(sum(s.n_frames for s in train_seqs)), "bandai": False,
                  "clips_per_split": {s: 0 for s in ("train", "val", "test")}}
    for data_dir in dirs:
        row: dict = {"dir": str(data_dir.resolve())}
        manifest = data_dir / "dataset.json"
        if manifest.is_file():
            d = json.loads(manifest.read_text())
            clips = d.get("clips", {})
            row["dataset_config"] = d.get("config", {})
            row["clips_per_split"] = {s: sum(1 for c in clips.values() if c.get("split") == s)
                                      for s in ("train", "val", "test")}
            for s, n in row["clips_per_split"].items():
                info["clips_per_split"][s] += n
            sources = [str(c.get("source", "")) for c in clips.values()]
            row["bandai"] = any("bandai" in s.lower() for s in sources)
            info["bandai"] |= row["bandai"]
        info["dirs"].append(row)
    return info


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _metric_lines(metrics: dict) -> list[str]:
    """The model card's tables of held-out upper-bone errors."""
    lines = ["", "Upper-bone errors (degrees, mean) on held-out windows with the training input "
              "corruption (IMU offset error, root noise, visual noise and drop-out):", "",
              "| split | windows | seen | net rot | net rot seen | net rot unseen | net dir | "
              "net dir seen | lower=upper rot | lower=upper dir | visual dir seen |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for split, m in metrics.items():
        n, lo = m["net"], m["lower"]
        cells = [n["rot_deg"]["all"], n["rot_deg"]["seen"], n["rot_deg"]["unseen"],
                 n["dir_deg"]["all"], n["dir_deg"]["seen"], lo["rot_deg"]["all"],
                 lo["dir_deg"]["all"], m["visual"]["dir_deg"]["seen"]]
        lines.append(f"| {split} | {m['windows']} | {m['seen_fraction']:.2f} | "
                     + " | ".join(_fmt(c["mean"]) for c in cells) + " |")
    lines += ["", "Per bone (net, rotation, degrees):", ""]
    for split, m in metrics.items():
        per = ", ".join(f"{b} {v:.2f}" for b, v in m["net"]["per_bone_rot_deg"].items())
        lines.append(f"- {split}: {per}")
    return lines


def write_model_card(out: Path, cfg, data_dir: list[Path], command: str, epochs_done: int,
                     best_epoch: int, elapsed: float, metrics: dict, onnx_diff: float,
                     latency_ms: float, train_seqs, model) -> Path:
    """``orient_net.json`` (everything) and ``orient_net.md`` (the readable card)."""
    data = _data_summary(data_dir, train_seqs)
    params = int(sum(p.numel() for p in model.parameters()))
    card = {"model": "egovip orientation network (paper 4.5)", "onnx": ONNX_NAME,
            "command": command, "seed": cfg.seed, "config": cfg.to_dict(), "parameters": params,
            "epochs_done": epochs_done, "best_epoch": best_epoch, "train_seconds": elapsed,
            "written": time.strftime("%Y-%m-%d %H:%M:%S %z"), "data": data, "metrics": metrics,
            "onnx_max_abs_diff": onnx_diff, "onnx_step_latency_ms": latency_ms}
    (out / "orient_net.json").write_text(json.dumps(card, indent=2))
    lines = [
        "# Orientation network (paper 4.5)", "",
        f"`{ONNX_NAME}`: input `x` (B, {cfg.net.window}, {cfg.net.n_features}) raw eq. 12 features"
        + (" and the 5 body cues" if cfg.net.body_cues else "")
        + ", output `y` (B, 36) upper-bone rotations in the root frame (docs/orient_net.md).", "",
        f"- Command: `{command}`",
        f"- Seed: {cfg.seed}; written {card['written']}",
        f"- Network: {cfg.net.to_dict()}, {params} parameters",
        f"- Training: {epochs_done} epochs, best at epoch {best_epoch}, "
        f"{elapsed / 60:.1f} min on CPU ({cfg.threads} threads)",
        f"- Data: {', '.join('`' + r['dir'] + '`' for r in data['dirs'])}, "
        f"{data['train_sequences']} training sequences "
        f"({data['train_frames']} frames); clips per split {data.get('clips_per_split', '?')}",
        f"- ONNX == PyTorch within {onnx_diff:.1e}; one `step` takes {latency_ms:.2f} ms "
        "(ONNX Runtime, 1 thread, median)",
    ]
    return _write_card_md(out, lines + _licence_lines(data), metrics)


# ----------------------------------------------------------------------------- ensembles


def _load_member(run: Path) -> tuple[OrientTransformer | OrientMLP, OrientTrainConfig, dict]:
    """The best model of a finished ``train_orient`` run folder, its config and its card."""
    run = Path(run)
    cfg_d = load_json(run / "config.json", "orientation run config (a train orient --out folder)")
    try:
        cfg = OrientTrainConfig.from_dict(cfg_d)
    except (TypeError, ValueError) as e:
        raise InputError(run / "config.json", f"not an orientation training config: {e}") from None
    best = run / "best.pt"
    if not best.is_file():
        raise InputError(best, "not found (the run has not finished an epoch)")
    state = torch.load(best, weights_only=False)
    model = build_orient_model(cfg.net)
    model.load_state_dict(state["model"])
    card_path = run / "orient_net.json"
    card = load_json(card_path, "member model card") if card_path.is_file() else {}
    return model.eval(), cfg, card


def ensemble_orient(runs: Sequence[str | Path], data_dir, out_dir: str | Path,
                    command: str = "", leg_runs: Sequence[str | Path] = ()) -> OrientTrainResult:
    """One ONNX network averaging the best models of several finished runs (``OrientEnsemble``),
    evaluated like a single run on val and test of ``data_dir``, with a model card that lists
    every member's command, seed, time and score. With ``leg_runs`` the thighs come from the
    mean of those runs instead and the upper arms from the mean of ``runs``
    (``OrientLimbSplit``; then one run in each group is enough)."""
    runs, leg_runs = list(runs), list(leg_runs)
    if len(runs) + len(leg_runs) < 2 or not runs:
        raise InputError("--runs", f"an ensemble needs at least 2 runs, got {len(runs)}"
                         + (f" and {len(leg_runs)} --leg-runs" if leg_runs else ""))
    members = [_load_member(r) for r in runs + leg_runs]
    cfg0 = members[0][1]
    for (_, c, _), r in zip(members[1:], (runs + leg_runs)[1:]):
        if c.net.n_features != cfg0.net.n_features or c.net.window != cfg0.net.window:
            raise InputError(r, f"takes {c.net.n_features} features x {c.net.window} frames, "
                             f"the first run {cfg0.net.n_features} x {cfg0.net.window}")
    arms = OrientEnsemble([m for m, _, _ in members[: len(runs)]])
    if leg_runs:
        model = OrientLimbSplit(arms, OrientEnsemble([m for m, _, _ in members[len(runs):]]))
    else:
        model = arms
    model = model.eval()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dirs = _data_dirs(data_dir)
    eval_sets = _eval_sets(dirs, cfg0)
    if not eval_sets:
        raise InputError(data_dir, "no val or test sequences to evaluate the ensemble on")
    onnx_path, diff, metrics, latency = _export_and_evaluate(model, out, {
        "fps": next(iter(eval_sets.values())).fps, "members": len(members),
        "leg_members": len(leg_runs), "seed": ",".join(str(c.seed) for _, c, _ in members)}, eval_sets)
    rows = []
    for k, (r, (_, c, card)) in enumerate(zip(runs + leg_runs, members)):
        val = card.get("metrics", {}).get("val", {}).get("net", {}).get("rot_deg", {})
        limbs = "all" if not leg_runs else ("upper arms" if k < len(runs) else "thighs")
        rows.append({"run": str(r), "limbs": limbs, "command": card.get("command"), "seed": c.seed,
                     "train_seconds": card.get("train_seconds"),
                     "best_epoch": card.get("best_epoch"),
                     "val_rot_deg": val.get("all", {}).get("mean"), "config": c.to_dict()})
    params = int(sum(p.numel() for p in model.parameters()))
    data = _data_summary(dirs, [])
    doc = {"model": "egovip orientation network ensemble (paper 4.5)", "onnx": ONNX_NAME,
           "command": command, "members": rows, "parameters": params,
           "written": time.strftime("%Y-%m-%d %H:%M:%S %z"), "data": data, "metrics": metrics,
           "onnx_max_abs_diff": diff, "onnx_step_latency_ms": latency,
           "train_seconds": float(sum(r["train_seconds"] or 0.0 for r in rows))}
    (out / "orient_net.json").write_text(json.dumps(doc, indent=2))
    lines = [
        "# Orientation network: an ensemble of " + str(len(rows)) + " runs (paper 4.5)"
        + (f": upper arms from {len(runs)}, thighs from {len(leg_runs)}" if leg_runs else ""), "",
        f"`{ONNX_NAME}`: input `x` (B, {cfg0.net.window}, {cfg0.net.n_features}) raw eq. 12 "
        "features" + (" and the 5 body cues" if cfg0.net.body_cues else "")
        + ", output `y` (B, 36) upper-bone rotations in the root frame, the mean of the "
        "members' raw outputs" + (" (the upper arms' blocks from the first group, the thighs' "
                                  "from the second)" if leg_runs else "")
        + " (docs/orient_net.md).", "",
        f"- Command: `{command}`",
        f"- Written {doc['written']}; {params} parameters in all; training time "
        f"{doc['train_seconds'] / 60:.1f} min summed over the members (CPU, 1 thread each)",
        f"- ONNX == PyTorch within {diff:.1e}; one `step` takes {latency:.2f} ms "
        "(ONNX Runtime, 1 thread, median)",
        f"- Evaluated on {', '.join('`' + r['dir'] + '`' for r in data['dirs'])} with the "
        "first member's input corruption", "",
        "| member | used for | seed | best epoch | train min | val rot (deg) | command |",
        "|---|---|---|---|---|---|---|"]
    for r in rows:
        mins = "-" if r["train_seconds"] is None else f"{r['train_seconds'] / 60:.1f}"
        lines.append(f"| `{r['run']}` | {r['limbs']} | {r['seed']} | {r['best_epoch']} | {mins} | "
                     f"{_fmt(r['val_rot_deg'])} | `{r['command']}` |")
    card_path = _write_card_md(out, [*lines, "", *_licence_lines(data)], metrics)
    return OrientTrainResult(onnx_path=onnx_path, card_path=card_path, epochs_done=0,
                             best_epoch=0, metrics=metrics, onnx_max_abs_diff=diff,
                             train_seconds=doc["train_seconds"])


def compose_orient(arms_onnx: str | Path, leg_runs: Sequence[str | Path], data_dir,
                   out_dir: str | Path, command: str = "",
                   legs_onnx: str | Path | None = None) -> OrientTrainResult:
    """The upper arms of an exported network file (``arms_onnx``, e.g. the shipped one, whose
    own card records how it was trained) with the thighs of finished runs (their mean), as one
    ONNX file (``compose_limb_split_onnx``), evaluated on val and test of ``data_dir``, with a
    model card naming both parts. The thighs' network is ``out_dir/legs/orient_net.onnx``
    (its own card beside it; a single run's file when one run is given). With ``legs_onnx``
    instead of ``leg_runs`` the thighs come from that exported file (e.g. the shipped one,
    whose runs are gone); its card is kept whole in the new card (``legs.card``)."""
    from egovip.paths import weights_digest

    leg_runs = list(leg_runs)
    if bool(leg_runs) == (legs_onnx is not None):
        raise InputError("--leg-runs", "the thighs need either runs (--leg-runs) or an exported "
                         "network (--legs-onnx)")
    arms_onnx = require_file(arms_onnx, "--arms-onnx network")
    arms_net = OrientationNetwork.from_file(arms_onnx)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    legs_card: dict = {}
    if legs_onnx is not None:
        legs_onnx = require_file(legs_onnx, "--legs-onnx network")
        legs_card_path = Path(legs_onnx).with_suffix(".json")
        legs_card = load_json(require_file(legs_card_path, "the thighs network's model card"),
                              "model card")
        if not isinstance(legs_card, dict):
            raise InputError(legs_card_path, "the model card must be a JSON object")
        cfg0 = _source_config(legs_card, legs_card_path)
        members = []
    else:
        if len(leg_runs) >= 2:
            legs_onnx = ensemble_orient(leg_runs, data_dir, out / "legs",
                                        command=command + "  # its thighs' part").onnx_path
        else:
            legs_onnx = require_file(Path(leg_runs[0]) / ONNX_NAME, "the leg run's network")
        members = [_load_member(r) for r in leg_runs]
        cfg0 = members[0][1]
    if cfg0.net.n_features != arms_net.n_features or cfg0.net.window != arms_net.window:
        raise InputError(leg_runs[0] if leg_runs else legs_onnx,
                         f"takes {cfg0.net.n_features} features x "
                         f"{cfg0.net.window} frames, {arms_onnx} {arms_net.n_features} x "
                         f"{arms_net.window}")
    onnx_path = compose_limb_split_onnx(arms_onnx, legs_onnx, out / ONNX_NAME, {
        "arms": weights_digest(arms_onnx), "legs": weights_digest(legs_onnx),
        "seed": ",".join(str(c.seed) for _, c, _ in members) or "see legs card"})
    net = OrientationNetwork.from_file(onnx_path)
    dirs = _data_dirs(data_dir)
    eval_sets = _eval_sets(dirs, cfg0)
    if not eval_sets:
        raise InputError(data_dir, "no val or test sequences to evaluate the network on")
    legs_net = OrientationNetwork.from_file(legs_onnx)
    ds0 = next(iter(eval_sets.values()))
    x, _, _ = ds0.window_arrays(np.arange(min(256, len(ds0))))
    y = net.predict_root(x)
    diff = float(max(np.abs(y[:, ARM_OUTPUTS] - arms_net.predict_root(x)[:, ARM_OUTPUTS]).max(),
                     np.abs(y[:, THIGH_OUTPUTS] - legs_net.predict_root(x)[:, THIGH_OUTPUTS]).max()))
    if diff > 1e-5:
        raise RuntimeError(f"{onnx_path} differs from its parts by {diff:.2e} (> 1e-5)")
    metrics = _evaluate_onnx(net, eval_sets)
    latency = _onnx_latency_ms(net, x[:, -1])
    arms_card_path = Path(arms_onnx).with_suffix(".json")
    arms_card = load_json(arms_card_path, "the arms network's card") if arms_card_path.is_file() else {}
    rows = []
    for r, (_, c, card) in zip(leg_runs, members):
        per = card.get("metrics", {}).get("val", {}).get("net", {}).get("per_bone_rot_deg", {})
        thighs = [per[b] for b in ("l_thigh", "r_thigh") if b in per]
        rows.append({"run": str(r), "limbs": "thighs", "command": card.get("command"),
                     "seed": c.seed, "train_seconds": card.get("train_seconds"),
                     "best_epoch": card.get("best_epoch"),
                     "val_thigh_rot_deg": float(np.mean(thighs)) if thighs else None,
                     "config": c.to_dict()})
    data = _data_summary(dirs, [])
    doc = {"model": "egovip orientation network: upper arms of one network, thighs of another "
                    "(paper 4.5)", "onnx": ONNX_NAME, "command": command,
           "arms": {"file": str(arms_onnx), "digest": weights_digest(arms_onnx),
                    "command": arms_card.get("command"), "members": arms_card.get("members")},
           "legs": {"file": str(legs_onnx), "digest": weights_digest(legs_onnx),
                    **({"card": legs_card} if legs_card else {})},
           "members": rows, "written": time.strftime("%Y-%m-%d %H:%M:%S %z"), "data": data,
           "metrics": metrics, "onnx_max_abs_diff": diff, "onnx_step_latency_ms": latency,
           "train_seconds": float(sum(r["train_seconds"] or 0.0 for r in rows))
           + float(arms_card.get("train_seconds") or 0.0)
           + float(_card_train_seconds(legs_card))}
    (out / "orient_net.json").write_text(json.dumps(doc, indent=2))
    lines = [
        "# Orientation network: upper arms of one network, thighs of another (paper 4.5)", "",
        f"`{ONNX_NAME}`: input `x` (B, {arms_net.window}, {arms_net.n_features}) raw eq. 12 "
        "features" + (" and the 5 body cues" if arms_net.body_cues else "")
        + ", output `y` (B, 36) upper-bone rotations in the root frame: the upper arms' blocks "
        f"from `{arms_onnx}`, the thighs' from `{legs_onnx}` (docs/orient_net.md).", "",
        f"- Command: `{command}`",
        f"- Written {doc['written']}; training time {doc['train_seconds'] / 60:.1f} min summed "
        "over every member of both parts (CPU, 1 thread each)",
        f"- Equal to its parts within {diff:.1e}; one `step` takes {latency:.2f} ms (ONNX "
        "Runtime, 1 thread, median)",
        f"- Upper arms: `{arms_onnx}` ({doc['arms']['digest']}), made by "
        f"`{arms_card.get('command')}`; its members:"]
    src_card = (arms_card.get("source") or {}).get("card") or {}  # an int8 file's source
    for m in arms_card.get("members") or src_card.get("members") or []:
        lines.append(f"  - seed {m.get('seed')}, best epoch {m.get('best_epoch')}: "
                     f"`{m.get('command')}`")
    if legs_card:
        lines.append(f"- Thighs: `{legs_onnx}` ({doc['legs']['digest']}), made by "
                     f"`{legs_card.get('command')}`; its card is kept whole in this card's "
                     "JSON (`legs.card`)")
    lines += [f"- Evaluated on {', '.join('`' + r['dir'] + '`' for r in data['dirs'])} with the "
              "thighs' first member's input corruption", "",
              "| thighs member | seed | best epoch | train min | val thighs rot (deg) | command |",
              "|---|---|---|---|---|---|"]
    legs_src = (legs_card.get("source") or {}).get("card") or legs_card
    shown = rows or [{"run": m.get("run"), "seed": m.get("seed"), "best_epoch": m.get("best_epoch"),
                      "train_seconds": m.get("train_seconds"),
                      "val_thigh_rot_deg": m.get("val_thigh_rot_deg"), "command": m.get("command")}
                     for m in legs_src.get("members") or []]  # the thighs file's own members
    for r in shown:
        mins = "-" if r["train_seconds"] is None else f"{r['train_seconds'] / 60:.1f}"
        lines.append(f"| `{r['run']}` | {r['seed']} | {r['best_epoch']} | {mins} | "
                     f"{_fmt(r['val_thigh_rot_deg'])} | `{r['command']}` |")
    card_path = _write_card_md(out, [*lines, "", *_licence_lines(data)], metrics)
    return OrientTrainResult(onnx_path=onnx_path, card_path=card_path, epochs_done=0,
                             best_epoch=0, metrics=metrics, onnx_max_abs_diff=diff,
                             train_seconds=doc["train_seconds"])


def _card_train_seconds(card: dict) -> float:
    """The training time a model card records: its own, else its source's (an int8 file)."""
    if not card:
        return 0.0
    t = card.get("train_seconds")
    if t is None and isinstance(card.get("source"), dict):
        return _card_train_seconds(card["source"].get("card") or {})
    return float(t or 0.0)


def _source_config(card: dict, card_path: Path) -> OrientTrainConfig:
    """The training config whose input corruption an exported network's card was evaluated
    with: its own (one run) or its first member's (an ensemble; the thighs' first member of a
    composed file)."""
    d = card.get("config") or next((m.get("config") for m in card.get("members") or []
                                    if m.get("config")), None)
    if not isinstance(d, dict):
        raise InputError(card_path, "names no training config (a 'config' or members' "
                         "'config'), so the network cannot be evaluated as it was")
    try:
        return OrientTrainConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise InputError(card_path, f"not an orientation training config: {e}") from None


def _step_latencies_ms(nets: dict[str, OrientationNetwork], x: np.ndarray, n: int = 200,
                       flush_mb: int = 64) -> dict[str, dict[str, float]]:
    """Median ``step`` time of each network, measured interleaved in one run: warm (the call
    right after another) and cold (right after touching ``flush_mb`` MB, as the detector's
    run does in the pipeline), milliseconds."""
    R = np.eye(3)
    big = np.ones(flush_mb * 2**20 // 8)
    times = {k: {"warm": [], "cold": []} for k in nets}
    for net in nets.values():
        net.reset()
        for k in range(20):
            net.step(x[k % len(x)], R)
    for k in range(n):
        for name, net in nets.items():
            big *= 1.0  # every cache line of the buffer, read and written
            for kind in ("cold", "warm"):
                t0 = time.perf_counter()
                net.step(x[k % len(x)], R)
                times[name][kind].append(time.perf_counter() - t0)
    for net in nets.values():
        net.reset()
    return {k: {kind: float(np.median(v) * 1e3) for kind, v in t.items()}
            for k, t in times.items()}


def _rotation_change_deg(y_a: np.ndarray, y_b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the decoded rotations of two raw outputs (B, 36) -> (B, 4)."""
    eye = np.broadcast_to(np.eye(3), (len(y_a), 3, 3))
    Ra, Rb = decode_output(y_a, eye), decode_output(y_b, eye)
    c = (np.einsum("bkij,bkij->bk", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def quantize_orient(onnx_in: str | Path, data_dir, out_dir: str | Path, command: str = "",
                    config: QuantizeConfig | None = None) -> OrientTrainResult:
    """``onnx_in`` (an exported network with its card beside it) quantized to int8
    (``quantize_onnx``) as ``out_dir/orient_net.onnx``, evaluated on val and test of
    ``data_dir`` with the input corruption its card names, next to the float file on the same
    windows: the change of every decoded rotation, both files' errors and step times. The
    card keeps the source's card whole, so the training provenance goes with the file."""

    config = config or QuantizeConfig()
    onnx_in = require_file(onnx_in, "--onnx network")
    net_f = OrientationNetwork.from_file(onnx_in)
    if net_f.quantized:
        raise InputError(onnx_in, f"is quantized already ({net_f.metadata.get(QUANT_KEY)})")
    card_path = onnx_in.with_suffix(".json")
    src_card = load_json(require_file(card_path, "the network's model card"), "model card")
    if not isinstance(src_card, dict):
        raise InputError(card_path, "the model card must be a JSON object")
    cfg = _source_config(src_card, card_path)
    if cfg.net.n_features != net_f.n_features or cfg.net.window != net_f.window:
        raise InputError(card_path, f"its config takes {cfg.net.n_features} features x "
                         f"{cfg.net.window} frames, the network {net_f.n_features} x {net_f.window}")
    out = Path(out_dir)
    onnx_path = out / ONNX_NAME
    if onnx_path.resolve() == onnx_in.resolve():
        raise InputError("--out", f"{out} holds the source network: its int8 file and card "
                         "would replace it")
    dirs = _data_dirs(data_dir)
    eval_sets = _eval_sets(dirs, cfg)
    if not eval_sets:
        raise InputError(data_dir, "no val or test sequences to evaluate the network on")
    # written under another name until its card is: a stopped run leaves no card-less file
    partial = out / f".{ONNX_NAME}.partial"
    try:
        quantize_onnx(onnx_in, partial, config)
        net_q = OrientationNetwork.from_file(partial)
        result = _quantized_card(net_q, net_f, onnx_in, src_card, cfg, config, eval_sets,
                                 dirs, out, partial, command)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    partial.replace(onnx_path)
    return dataclasses.replace(result, onnx_path=onnx_path)


def _quantized_card(net_q: OrientationNetwork, net_f: OrientationNetwork, onnx_in: Path,
                    src_card: dict, cfg: OrientTrainConfig, config: QuantizeConfig,
                    eval_sets: dict, dirs: list[Path], out: Path, q_path: Path,
                    command: str) -> OrientTrainResult:
    """``quantize_orient``'s evaluation and model card (``out/orient_net.json`` and ``.md``)
    of the int8 file ``q_path`` against the float ``onnx_in``."""
    from egovip.paths import weights_digest

    t0 = time.perf_counter()
    metrics = _evaluate_onnx(net_q, eval_sets)
    metrics_float = _evaluate_onnx(net_f, eval_sets)
    change: dict = {}
    for split, ds in eval_sets.items():
        x, _, _ = ds.window_arrays(np.arange(len(ds)))
        yq, yf = net_q.predict_root(x), net_f.predict_root(x)
        ang = _rotation_change_deg(yq, yf)
        change[split] = {"windows": len(x), "max_abs_output": float(np.abs(yq - yf).max()),
                         "per_bone_deg": {b: {"mean": float(ang[:, i].mean()),
                                              "p99": float(np.percentile(ang[:, i], 99)),
                                              "max": float(ang[:, i].max())}
                                          for i, b in enumerate(UPPER_BONES)}}
    log.info("evaluated both files in %.0f s", time.perf_counter() - t0)
    ds0 = next(iter(eval_sets.values()))
    xs, _, _ = ds0.window_arrays(np.arange(min(256, len(ds0))))
    lat = _step_latencies_ms({"int8": net_q, "float": net_f}, xs[:, -1])
    sizes = {"int8": q_path.stat().st_size, "float": onnx_in.stat().st_size}
    data = _data_summary(dirs, [])
    if src_card.get("data", {}).get("bandai"):
        data["bandai"] = True
    doc = {"model": "egovip orientation network, int8 (paper 4.5)", "onnx": ONNX_NAME,
           "command": command, "quantization": config.describe(),
           "quantize_config": dataclasses.asdict(config), "config": cfg.to_dict(),
           "source": {"file": str(onnx_in), "digest": weights_digest(onnx_in), "card": src_card},
           "written": time.strftime("%Y-%m-%d %H:%M:%S %z"), "data": data, "metrics": metrics,
           "metrics_float": metrics_float, "change_vs_float": change,
           "onnx_step_latency_ms": lat["int8"]["warm"], "step_latency_ms": lat,
           "size_bytes": sizes, "train_seconds": src_card.get("train_seconds"),
           "members": src_card.get("members")}
    (out / "orient_net.json").write_text(json.dumps(doc, indent=2))
    test = change.get("test") or next(iter(change.values()))
    lines = [
        "# Orientation network, int8 (paper 4.5)", "",
        f"`{ONNX_NAME}`: `{onnx_in}` with its weights in int8, inputs and outputs as there "
        f"(B, {net_f.window}, {net_f.n_features}) -> (B, 36) (docs/orient_net.md).", "",
        f"- Command: `{command}`",
        f"- Quantization: {config.describe()}; written {doc['written']}",
        f"- Source: `{onnx_in}` ({doc['source']['digest']}), made by `{src_card.get('command')}`"
        "; its card is kept whole in this card's JSON (`source.card`)",
        f"- Size {sizes['int8'] / 1e6:.1f} MB against {sizes['float'] / 1e6:.1f} MB; one `step` "
        f"{lat['int8']['warm']:.2f} ms against {lat['float']['warm']:.2f} warm, "
        f"{lat['int8']['cold']:.2f} against {lat['float']['cold']:.2f} right after a "
        "64 MB memory sweep (ONNX Runtime, 1 thread, medians, measured interleaved in one run)",
        f"- Change of the decoded rotations against the float file on the {test['windows']} "
        "test windows (degrees, mean / p99 / max): " + "; ".join(
            f"{b} {v['mean']:.2f} / {v['p99']:.2f} / {v['max']:.1f}"
            for b, v in test["per_bone_deg"].items()),
        f"- Evaluated on {', '.join('`' + r['dir'] + '`' for r in data['dirs'])} with the input "
        "corruption of the source card's (first member's) config",
    ]
    split = "test" if "test" in metrics else next(iter(metrics))
    lines.append(f"- Upper-bone error on the {split} windows (all bones, rotation): "
                 f"{_fmt(metrics[split]['net']['rot_deg']['all']['mean'])} deg, the float file "
                 f"{_fmt(metrics_float[split]['net']['rot_deg']['all']['mean'])} (tables below: "
                 "this file)")
    card_md = _write_card_md(out, [*lines, "", *_licence_lines(data)], metrics)
    return OrientTrainResult(onnx_path=q_path, card_path=card_md, epochs_done=0, best_epoch=0,
                             metrics=metrics, onnx_max_abs_diff=float(test["max_abs_output"]),
                             train_seconds=float(src_card.get("train_seconds") or 0.0))


def cli_quantize_orient(args) -> int:
    """Handler of ``egovip train orient-quantize``."""
    command = "egovip train orient-quantize " + " ".join(
        ["--onnx", shlex.quote(args.onnx), "--data", *map(shlex.quote, args.data), "--out",
         shlex.quote(args.out)] + (["--per-tensor"] if args.per_tensor else [])
        + (["--full-range"] if args.full_range else []))
    cfg = QuantizeConfig(per_channel=not args.per_tensor, reduce_range=not args.full_range)
    res = quantize_orient(args.onnx, [Path(d) for d in args.data], Path(args.out), command, cfg)
    m = res.metrics.get("test") or next(iter(res.metrics.values()))
    sys.stdout.write(f"wrote {res.onnx_path} and {res.card_path}: upper-bone error "
                     f"{m['net']['rot_deg']['all']['mean']:.2f} deg\n")
    return 0


def cli_ensemble_orient(args) -> int:
    """Handler of ``egovip train orient-ensemble``."""
    leg_runs = list(getattr(args, "leg_runs", None) or [])
    runs = list(getattr(args, "runs", None) or [])
    arms_onnx = getattr(args, "arms_onnx", None)
    legs_onnx = getattr(args, "legs_onnx", None)
    if bool(runs) == bool(arms_onnx):
        raise InputError("orient-ensemble", "give either --runs or --arms-onnx (the upper arms' "
                         "source)")
    if legs_onnx and leg_runs:
        raise InputError("--legs-onnx", "replaces --leg-runs: give one of them")
    command = "egovip train orient-ensemble " + " ".join(
        (["--runs", *map(shlex.quote, runs)] if runs else ["--arms-onnx", shlex.quote(arms_onnx)])
        + (["--leg-runs", *map(shlex.quote, leg_runs)] if leg_runs else [])
        + (["--legs-onnx", shlex.quote(legs_onnx)] if legs_onnx else [])
        + ["--data", *map(shlex.quote, args.data), "--out", shlex.quote(args.out)])
    if legs_onnx and arms_onnx:
        res = compose_orient(arms_onnx, [], [Path(d) for d in args.data], Path(args.out),
                             command, legs_onnx=legs_onnx)
    elif legs_onnx:  # the upper arms' ensemble first, then the thighs of the given file
        arms = ensemble_orient(runs, [Path(d) for d in args.data], Path(args.out) / "arms",
                               command + "  # its upper arms' part")
        res = compose_orient(arms.onnx_path, [], [Path(d) for d in args.data], Path(args.out),
                             command, legs_onnx=legs_onnx)
    elif arms_onnx:
        res = compose_orient(arms_onnx, leg_runs, [Path(d) for d in args.data], Path(args.out),
                             command)
    else:
        res = ensemble_orient(runs, [Path(d) for d in args.data], Path(args.out), command,
                              leg_runs=leg_runs)
    m = res.metrics.get("test") or next(iter(res.metrics.values()))
    sys.stdout.write(f"wrote {res.onnx_path} and {res.card_path}: upper-bone error "
                     f"{m['net']['rot_deg']['all']['mean']:.2f} deg\n")
    return 0


# ----------------------------------------------------------------------------- command line


def load_augment_config(path: str | Path) -> OrientAugmentConfig:
    """An :class:`OrientAugmentConfig` from a JSON object of some of its fields (the others
    keep their defaults); unknown fields and wrong types are one-line errors naming the file."""
    d = load_json(path, "--augment")
    if not isinstance(d, dict):
        raise InputError(str(path), "expected a JSON object of OrientAugmentConfig fields")
    fields = {f.name: f for f in dataclasses.fields(OrientAugmentConfig)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise InputError(str(path), f"unknown field(s) {unknown}; known: {sorted(fields)}")
    out = {}
    for k, v in d.items():
        default = getattr(OrientAugmentConfig(), k)
        if isinstance(default, tuple):
            ok = isinstance(v, list) and len(v) == len(default) and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            v = tuple(float(x) for x in v) if ok else v
        else:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if ok and isinstance(default, int):
                ok = float(v).is_integer()  # a frame count, not a fraction
            v = type(default)(v) if ok else v
        if not ok or (isinstance(v, float) and not np.isfinite(v)):
            raise InputError(str(path), f"field {k!r} must be like {default!r}, got {d[k]!r}")
        out[k] = v
    try:
        return OrientAugmentConfig(**out)
    except InputError as e:  # a value out of range (speed_range): name the file
        raise InputError(str(path), str(e)) from None


def _bone_weights(text: str | None) -> tuple[float, float, float, float]:
    """``--bone-weights 0,0,1,1`` -> (0, 0, 1, 1); None -> all 1."""
    if text is None:
        return (1.0, 1.0, 1.0, 1.0)
    try:
        w = tuple(float(v) for v in text.split(","))
    except ValueError:
        w = ()
    if len(w) != 4:
        raise InputError("--bone-weights", "must be 4 comma-separated numbers (l_upper_arm, "
                         f"r_upper_arm, l_thigh, r_thigh), got {text!r}")
    return w


def cli_train_orient(args) -> int:
    """Handler of ``egovip train orient`` (argparse namespace; see docs/orient_net.md)."""
    window = int(getattr(args, "window", WINDOW))
    if window < 1:
        raise InputError("--window", f"must be at least 1 frame, got {window}")
    net = OrientNetConfig(arch=getattr(args, "arch", "transformer"),
                          mlp_stride=int(getattr(args, "mlp_stride", 2)),
                          d_model=args.d_model, n_layers=args.layers, n_heads=args.heads,
                          d_ff=args.d_ff, skip=args.skip, window=window,
                          body_cues=bool(getattr(args, "body_cues", False)))
    augment = OrientAugmentConfig()
    if getattr(args, "augment", None):
        augment = load_augment_config(args.augment)
    cfg = OrientTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                            seed=args.seed, max_minutes=args.max_minutes,
                            resume=not args.no_resume, threads=args.threads, net=net,
                            augment=augment,
                            dir_weight=float(getattr(args, "dir_weight", 1.0)),
                            bone_weights=_bone_weights(getattr(args, "bone_weights", None)),
                            unseen_dir_weight=float(getattr(args, "unseen_dir_weight", 0.0)),
                            outside_weight=float(getattr(args, "outside_weight", 1.0)))
    if not (np.isfinite(cfg.dir_weight) and cfg.dir_weight >= 0):
        raise InputError("--dir-weight", f"must be a finite number >= 0, got {cfg.dir_weight}")
    res = train_orient([Path(d) for d in args.data], Path(args.out), cfg)
    m = res.metrics.get("test") or next(iter(res.metrics.values()))
    sys.stdout.write(
        f"wrote {res.onnx_path} and {res.card_path}: upper-bone error "
        f"{m['net']['rot_deg']['all']['mean']:.2f} deg (lower=upper baseline "
        f"{m['lower']['rot_deg']['all']['mean']:.2f} deg)\n")
    return 0


__all__ = [
    "OrientTrainConfig",
    "OrientTrainResult",
    "cli_ensemble_orient",
    "cli_train_orient",
    "ensemble_orient",
    "evaluate_orient",
    "orientation_errors",
    "train_orient",
    "write_model_card",
]
