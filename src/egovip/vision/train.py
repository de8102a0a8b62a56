"""Training of the joint detector: ``egovip train detector --data DIR --out DIR``.

Adam with a linear warm-up and a cosine (or step) learning-rate decay over ``epochs``, the
loss of :mod:`egovip.vision.losses` on every stage, label-exact augmentation
(:mod:`egovip.vision.data`). The output folder holds::

    config.json   the training, network and loss configs and the training camera
    log.jsonl     one JSON object per logged step and per validation
    last.pt       written every ``checkpoint_every`` steps, at each epoch end and at the end
    best.pt       the checkpoint with the lowest validation loss

A checkpoint holds the weights, the exact optimizer state, the step, the epoch and the batch
within it, so ``resume`` continues exactly where the run stopped: the sample order and the
augmentation are pure functions of (seed, epoch, index), the learning rate of the step.

Runs unchanged on a GPU (``device``) and under ``torchrun`` (``WORLD_SIZE`` set: DDP with one
shard of every epoch per rank; rank 0 logs and writes checkpoints).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from egovip.errors import InputError
from egovip.vision.data import (
    AugmentConfig,
    DetectorDataset,
    EpochSampler,
    data_roots,
    leg_oversampling_weights,
    make_loader,
)
from egovip.vision.dsnt import CONF_THRESHOLD, decode, normalised_to_pixels
from egovip.vision.losses import VARIANTS, LossConfig, detector_loss
from egovip.vision.network import DetectorConfig, StackedHourglass3D, StageOutput, count_parameters, preset
from egovip.vision.warm_start import freeze_batch_norms

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "egovip-detector-checkpoint"


@dataclass
class TrainConfig:
    """One training run (saved in ``config.json``)."""

    data: str | list[str]
    """Dataset folder written by ``egovip dataset``, or a list of them (their splits joined:
    ``egovip train detector --data A B``)."""
    out: str
    """Output folder (checkpoints, logs)."""
    preset: str = "fast"
    """Network preset (egovip.vision.network.PRESETS)."""
    variant: str = "ours"
    """'ours' (visibility aware) or 'hg3d' (the baseline without L_V)."""
    input_size: int | None = None
    """Override the preset's input size m."""
    network_overrides: dict | None = None
    """Other DetectorConfig fields overriding the preset's, e.g. {"features": 32}."""
    epochs: int = 20
    max_minutes: float | None = None
    """Stop (and save last.pt) once the run's training time, summed over resumes, reaches this."""
    max_steps: int | None = None
    """Stop (and save last.pt) after this many steps in total; the learning-rate schedule then
    spans ``min(max_steps, epochs x batches per epoch)`` steps, so a step-limited run anneals."""
    batch: int = 16
    leg_oversample: float = 1.0
    """Images with a visible knee or ankle are drawn this many times as often (1: uniform
    shuffling; see ``egovip.vision.data.leg_oversampling_weights``)."""
    lr: float = 2e-3
    schedule: str = "cosine"
    """'cosine' (to ``min_lr_fraction``) or 'step' (x0.1 at 60 % and 85 % of the steps)."""
    warmup_steps: int = 100
    min_lr_fraction: float = 0.02
    seed: int = 0
    threads: int | None = None
    """torch.set_num_threads (None: torch's default)."""
    workers: int = 1
    """DataLoader worker processes."""
    precision: str = "fp32"
    """'fp32', or 'bf16': the forward pass under ``torch.autocast`` in bfloat16 (weights,
    optimizer and loss stay float32), with channels-last tensors. On this machine's CPU (AVX-512
    with AMX) a ``fast`` step of batch 16 takes 0.54 s instead of 0.95 s."""
    device: str = "auto"
    """'auto' (cuda if available), 'cpu', 'cuda', 'cuda:1', ..."""
    checkpoint_every: int = 500
    log_every: int = 10
    val_every: int = 0
    """Validate every N steps (0: at the end of each epoch only)."""
    val_split: str = "val"
    val_max_samples: int | None = 512
    resume: bool = False
    init_from: str | None = None
    """Start from these weights instead of a random initialisation (ignored on resume): an
    egovip detector ONNX export with its model card (:mod:`egovip.vision.warm_start`; its
    batch norms are folded, so ``freeze_bn`` is switched on) or a checkpoint ``.pt`` of this
    module (weights only; a fresh optimizer and schedule). The network config must match."""
    freeze_bn: bool = False
    """Keep every batch norm in eval mode while training (fixed statistics). Implied by an
    ONNX ``init_from``."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig | None = None
    """Loss weights (default: LossConfig(variant=variant))."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise InputError("--variant", f"must be one of {VARIANTS}, got {self.variant!r}")
        if self.schedule not in ("cosine", "step"):
            raise InputError("--schedule", f"must be cosine or step, got {self.schedule!r}")
        if self.precision not in ("fp32", "bf16"):
            raise InputError("--precision", f"must be fp32 or bf16, got {self.precision!r}")
        if not self.leg_oversample >= 1.0:
            raise InputError("--leg-oversample", f"must be at least 1, got {self.leg_oversample}")
        for key in ("epochs", "batch"):
            if getattr(self, key) < 1:
                raise InputError(f"--{key}", f"must be at least 1, got {getattr(self, key)}")
        if self.warmup_steps < 0:
            raise InputError("--warmup-steps", f"must be >= 0, got {self.warmup_steps}")
        if self.init_from is not None and str(self.init_from).endswith(".onnx"):
            self.freeze_bn = True
        if self.loss is None:
            self.loss = LossConfig(variant=self.variant)
        elif self.loss.variant != self.variant:
            raise InputError("loss config", f"variant {self.loss.variant!r} differs from the run's "
                             f"{self.variant!r}")

    def network(self) -> DetectorConfig:
        d = preset(self.preset).to_dict()
        d.update(self.network_overrides or {})
        if self.input_size is not None:
            d["input_size"] = self.input_size
        return DetectorConfig.from_dict(d, "network config")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TrainResult:
    """What a run produced."""

    out: Path
    steps: int
    epochs_done: float
    best_val_loss: float | None
    last_val: dict | None
    last_checkpoint: Path
    best_checkpoint: Path | None
    elapsed_s: float
    parameters: int


def learning_rate(step: int, total: int, cfg: TrainConfig) -> float:
    """The learning rate of (0-based) ``step`` of ``total``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = min((step - cfg.warmup_steps) / max(total - cfg.warmup_steps, 1), 1.0)
    if cfg.schedule == "cosine":
        lo = cfg.min_lr_fraction
        return cfg.lr * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * frac)))
    return cfg.lr * (0.1 ** ((frac >= 0.6) + (frac >= 0.85)))


# -- distributed helpers ------------------------------------------------------------------
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_arg: str) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    want_cuda = device_arg.startswith("cuda") or (
        device_arg == "auto" and torch.cuda.is_available())
    if world > 1:
        import torch.distributed as dist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        dist.init_process_group(backend="nccl" if want_cuda else "gloo")
        d = _Dist(dist.get_rank(), dist.get_world_size(), local)
        device = torch.device(f"cuda:{local}") if want_cuda else torch.device("cpu")
        if want_cuda:
            torch.cuda.set_device(device)
        return d, device
    if device_arg == "auto":
        return _Dist(), torch.device("cuda" if want_cuda else "cpu")
    try:
        device = torch.device(device_arg)
    except RuntimeError:
        raise InputError("--device", f"unknown device {device_arg!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError("--device", "CUDA is not available on this machine")
    return _Dist(), device


def _any_rank(flag: bool, d: _Dist, device: torch.device) -> bool:
    if d.world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# -- checkpoints ------------------------------------------------------------------------------
def save_checkpoint(path: Path, state: dict) -> Path:
    """Write a checkpoint atomically (a killed run never leaves half a file)."""
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by :func:`train_detector`; InputError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(path, f"not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not an egovip detector checkpoint (format {CHECKPOINT_FORMAT!r})")
    return ckpt


def model_from_checkpoint(ckpt: dict, source: str = "checkpoint") -> StackedHourglass3D:
    net = StackedHourglass3D(DetectorConfig.from_dict(ckpt["detector"], source))
    net.load_state_dict(ckpt["model"])
    return net.eval()


# -- validation -------------------------------------------------------------------------------
@torch.no_grad()
def validate(model: torch.nn.Module, loader, cfg: TrainConfig, net_cfg: DetectorConfig,
             image_size: int, device: torch.device) -> dict:
    """Mean loss terms over ``loader`` and, on the final stage: the 2D error (pixels of the
    original image) and depth error (cm) of visible joints, and the visibility precision and
    recall at ``CONF_THRESHOLD``."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    err_px, err_depth = [], []
    tp = fp = fn = 0
    for batch in loader:
        image = batch["image"].to(device)
        p, inv = batch["p"].to(device), batch["inv_depth"].to(device)
        code = batch["code"].to(device)
        outs = model(image)
        terms = detector_loss(outs, p, inv, code, cfg.loss)
        B = image.shape[0]
        for k, v in terms.as_dict().items():
            sums[k] = sums.get(k, 0.0) + v * B
        n += B
        dec = decode(outs[-1].heatmaps, outs[-1].inv_depth, net_cfg.input_size, net_cfg.d_max)
        scale = image_size / net_cfg.input_size
        px_true = normalised_to_pixels(p, image_size)
        vis = code == 0
        e = ((dec.px + 0.5) * scale - 0.5 - px_true).norm(dim=-1)
        err_px.append(e[vis].cpu())
        err_depth.append((dec.depth - batch["depth"].to(device)).abs()[vis].cpu())
        pred = dec.conf > CONF_THRESHOLD
        tp += int((pred & vis).sum())
        fp += int((pred & ~vis).sum())
        fn += int((~pred & vis).sum())
    if was_training:
        model.train()
    if n == 0:
        return {}
    out = {k: v / n for k, v in sums.items()}
    ep = torch.cat(err_px) if err_px else torch.zeros(0)
    ed = torch.cat(err_depth) if err_depth else torch.zeros(0)
    out["visible_2d_px"] = float(ep.mean()) if len(ep) else float("nan")
    out["visible_depth_cm"] = float(ed.mean() * 100) if len(ed) else float("nan")
    out["precision"] = tp / max(tp + fp, 1)
    out["recall"] = tp / max(tp + fn, 1)
    out["samples"] = n
    return out


# -- the run ----------------------------------------------------------------------------------
def _warm_start(model: StackedHourglass3D, cfg: TrainConfig, net_cfg: DetectorConfig) -> None:
    """Load ``cfg.init_from`` (ONNX export or checkpoint) into ``model``."""
    src = Path(cfg.init_from)
    if src.suffix == ".onnx":
        from egovip.vision.warm_start import model_from_onnx

        init, card = model_from_onnx(src)
        found = card["detector"]
    else:
        ckpt = load_checkpoint(src)
        found = ckpt["detector"]
        init = None
        if ckpt.get("train", {}).get("freeze_bn"):  # its batch norms hold folded weights
            cfg.freeze_bn = True
    if found != net_cfg.to_dict():
        raise InputError(src, f"its network {found} differs from this run's {net_cfg.to_dict()} "
                         "(choose the matching --preset)")
    model.load_state_dict(init.state_dict() if init is not None else ckpt["model"])
    log.info("initialised from %s", src)


def train_detector(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) one detector run; see the module docstring."""
    from tqdm import tqdm

    t_start = time.monotonic()
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    dist_info, device = _init_distributed(cfg.device)
    out = Path(cfg.out)
    data = data_roots(cfg.data)
    net_cfg = cfg.network()
    last_path, best_path = out / "last.pt", out / "best.pt"
    if last_path.exists() and not cfg.resume:
        raise InputError(out, "a run already exists here (last.pt); pass --resume to continue it "
                         "or choose another --out")
    if cfg.resume and not last_path.exists():
        raise InputError(last_path, "nothing to resume: checkpoint not found")

    train_set = DetectorDataset(data, "train", net_cfg.input_size, cfg.augment, cfg.seed)
    if len(data) > 1:  # a folder that adds nothing is a mistake, not a smaller run
        for root, n in zip(data, train_set.counts):
            if n == 0:
                raise InputError(root / "detector" / "train", "no training images (built with "
                                 "--image-stride 0, or its images were deleted): drop it from --data")
    if len(train_set) < cfg.batch * dist_info.world:
        raise InputError(data[0] / "detector" / "train", f"{len(train_set)} training images, fewer "
                         f"than one batch of {cfg.batch} per rank")
    val_set = DetectorDataset(data, cfg.val_split, net_cfg.input_size, None, cfg.seed)
    if len(val_set) == 0:
        log.warning("%s has no %r images: best.pt follows the training loss",
                    ", ".join(map(str, data)), cfg.val_split)
    val_loader = None
    if len(val_set):
        n_val = len(val_set) if cfg.val_max_samples is None else min(len(val_set),
                                                                      cfg.val_max_samples)
        idx = np.random.default_rng([cfg.seed, 1]).permutation(len(val_set))[:n_val]
        val_loader = torch.utils.data.DataLoader(
            torch.utils.data.Subset(val_set, sorted(idx.tolist())), batch_size=cfg.batch,
            shuffle=False, num_workers=0)

    torch.manual_seed(cfg.seed)
    model = StackedHourglass3D(net_cfg)
    if cfg.init_from is not None and not cfg.resume:
        _warm_start(model, cfg, net_cfg)
    memory_format = torch.channels_last if cfg.precision == "bf16" else torch.contiguous_format
    if cfg.precision == "bf16" and device.type == "cpu" and not (
            torch.backends.cpu.get_cpu_capability().startswith("AVX512")):
        log.warning("--precision bf16 on a CPU without AVX-512 (%s): bfloat16 is emulated and "
                    "a step can be ~10x slower than fp32", torch.backends.cpu.get_cpu_capability())
    model = model.to(device).to(memory_format=memory_format)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    weights = (leg_oversampling_weights(train_set.labels["code"], cfg.leg_oversample)
               if cfg.leg_oversample != 1.0 else None)
    sampler = EpochSampler(len(train_set), cfg.batch, cfg.seed, True, dist_info.rank,
                           dist_info.world, weights=weights)
    per_epoch = sampler.batches_per_epoch()
    total_steps = per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    step, epoch, batch_in_epoch = 0, 0, 0
    best_val: float | None = None
    last_val: dict | None = None
    elapsed_before = 0.0
    if cfg.resume:
        ckpt = load_checkpoint(last_path)
        if ckpt["detector"] != net_cfg.to_dict():
            raise InputError(last_path, "the checkpoint's network config differs from this run's")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("train", {}).get("freeze_bn") and not cfg.freeze_bn:
            log.info("%s was trained with frozen batch norms: they stay frozen", last_path)
            cfg.freeze_bn = True
        step, epoch, batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
        best_val, last_val = ckpt.get("best_val_loss"), ckpt.get("val")
        elapsed_before = float(ckpt.get("elapsed_s", 0.0))
        log.info("resumed %s at step %d (epoch %d, batch %d)", last_path, step, epoch,
                 batch_in_epoch)
    train_model: torch.nn.Module = model
    if dist_info.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        train_model = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    if dist_info.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(dict(
            train=cfg.to_dict(), detector=net_cfg.to_dict(),
            camera=train_set.camera.to_dict(), parameters=count_parameters(model),
            world_size=dist_info.world, device=str(device)), indent=2) + "\n")
    log_file = open(out / "log.jsonl", "a") if dist_info.main else None

    def write_log(row: dict) -> None:
        if log_file is not None:
            log_file.write(json.dumps(row) + "\n")
            log_file.flush()

    def state() -> dict:
        return dict(format=CHECKPOINT_FORMAT, version=1, model=model.state_dict(),
                    optimizer=optimizer.state_dict(), step=step, epoch=epoch,
                    batch_in_epoch=batch_in_epoch, best_val_loss=best_val, val=last_val,
                    detector=net_cfg.to_dict(), loss=dataclasses.asdict(cfg.loss),
                    train=cfg.to_dict(), camera=train_set.camera.to_dict(),
                    elapsed_s=elapsed_before + time.monotonic() - t_start)

    def run_validation(train_loss: float) -> None:
        nonlocal best_val, last_val
        if not dist_info.main:
            return
        if val_loader is not None:
            last_val = validate(model, val_loader, cfg, net_cfg, train_set.image_size, device)
            score = last_val["loss"]
        else:
            last_val, score = {"train_loss": train_loss}, train_loss
        write_log(dict(kind="val", step=step, epoch=epoch, **last_val))
        log.info("step %d val %s", step, json.dumps({k: round(v, 4) for k, v in last_val.items()}))
        if np.isfinite(score) and (best_val is None or score < best_val):
            best_val = score
            save_checkpoint(best_path, state())
        set_train_mode()

    def set_train_mode() -> None:
        model.train()
        if cfg.freeze_bn:
            freeze_batch_norms(model)

    bar = tqdm(total=total_steps, initial=min(step, total_steps), desc="train detector",
               unit="step", disable=not dist_info.main)
    stop = False
    running: list[float] = []

    def recent_loss() -> float:
        """The mean training loss over the last epoch's steps of this process (NaN if it ran
        none, e.g. resumed at the end of an epoch)."""
        return float(np.mean(running[-per_epoch:])) if running else float("nan")

    set_train_mode()
    while epoch < cfg.epochs and not stop:
        sampler.set_epoch(epoch, batch_in_epoch)
        train_set.set_epoch(epoch)
        loader = make_loader(train_set, sampler, cfg.workers)
        for batch in loader:
            lr = learning_rate(step, total_steps, cfg)
            for g in optimizer.param_groups:
                g["lr"] = lr
            image = batch["image"].to(device, non_blocking=True).contiguous(
                memory_format=memory_format)
            with torch.autocast(device.type, dtype=torch.bfloat16,
                                enabled=cfg.precision == "bf16"):
                outs = train_model(image)
            outs = [StageOutput(o.heatmaps.float(), o.inv_depth.float()) for o in outs]
            terms = detector_loss(outs, batch["p"].to(device), batch["inv_depth"].to(device),
                                  batch["code"].to(device), cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            optimizer.step()
            step += 1
            batch_in_epoch += 1
            row = terms.as_dict()
            running.append(row["loss"])
            bar.update(1)
            if step % cfg.log_every == 0 or step == 1:
                write_log(dict(kind="train", step=step, epoch=epoch, lr=lr, **row,
                               time_s=round(elapsed_before + time.monotonic() - t_start, 2)))
                bar.set_postfix(loss=f"{np.mean(running[-cfg.log_every:]):.4f}")
            if cfg.val_every and step % cfg.val_every == 0:
                run_validation(recent_loss())
            if dist_info.main and step % cfg.checkpoint_every == 0:
                save_checkpoint(last_path, state())
            minutes = (elapsed_before + time.monotonic() - t_start) / 60
            over = (cfg.max_steps is not None and step >= cfg.max_steps) or (
                cfg.max_minutes is not None and minutes >= cfg.max_minutes)
            if _any_rank(over, dist_info, device):
                stop = True
                break
        if not stop:  # the epoch is complete
            epoch, batch_in_epoch = epoch + 1, 0
            if not cfg.val_every or epoch == cfg.epochs:
                run_validation(recent_loss())
            if dist_info.main:
                save_checkpoint(last_path, state())
    bar.close()
    if stop and running and not (cfg.val_every and step % cfg.val_every == 0):
        run_validation(recent_loss())  # the state we stop in
    if dist_info.main:
        save_checkpoint(last_path, state())
    if log_file is not None:
        log_file.close()
    if dist_info.world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return TrainResult(out=out, steps=step, epochs_done=epoch + batch_in_epoch / max(per_epoch, 1),
                       best_val_loss=best_val, last_val=last_val, last_checkpoint=last_path,
                       best_checkpoint=best_path if best_path.exists() else None,
                       elapsed_s=elapsed_before + time.monotonic() - t_start,
                       parameters=count_parameters(model))
