"""ONNX export of a trained detector: ``egovip export CHECKPOINT --out MODEL.onnx``.

The ONNX graph is the network plus figure 6's regression module on the final stage, so the
runtime never parses heatmaps (paper 4.2):

* input ``image`` (B, 3, m, m) float32: RGB, ``(value / 255 - 0.5) / 0.25``, NCHW
  (:func:`egovip.vision.data.normalise_image`), B dynamic;
* outputs ``px`` (B, K, 2) pixels in the m x m input (OpenCV convention), ``conf`` (B, K)
  V(p) (threshold 0.05, :mod:`egovip.vision.dsnt`), ``depth`` (B, K) range from the optical
  centre in metres (``d_max (1 - clip(D(p), 0, 1))``, so at most d_max = 2 m), and optionally
  ``heatmaps`` (B, K, m/4, m/4), the confidence maps V.

Beside ``MODEL.onnx`` the export writes ``MODEL.json``, the model card that
:class:`egovip.vision.detector.Detector` reads: the network config, the input and output
specification, the camera the network was trained for (a rig camera block), the variant, the
threshold, the training run and its last validation numbers; and ``MODEL.md``, the same for
people. The export is checked: ONNX Runtime must reproduce PyTorch on a test batch.
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.vision.dsnt import CONF_THRESHOLD, decode
from egovip.vision.network import StackedHourglass3D
from egovip.vision.train import load_checkpoint, model_from_checkpoint

log = logging.getLogger(__name__)

CARD_FORMAT = "egovip-detector"
OPSET = 17
INPUT_SPEC = {
    "name": "image", "shape": ["B", 3, "m", "m"], "dtype": "float32", "layout": "NCHW",
    "color": "RGB", "normalisation": "(value / 255 - 0.5) / 0.25",
    "view": "a left-camera view; the right view is flipped left-right first",
}
OUTPUT_SPEC = {
    "px": "(B, K, 2) pixels in the m x m input, OpenCV convention",
    "conf": "(B, K) V(p): softmax probability at p; visible if > conf_threshold",
    "depth": "(B, K) range from the optical centre, metres (<= d_max)",
    "heatmaps": "(B, K, m/4, m/4) confidence maps V (optional)",
}


class ExportModel(nn.Module):
    """The network followed by the DSNT read-out of its final stage."""

    def __init__(self, net: StackedHourglass3D, heatmaps: bool = False):
        super().__init__()
        self.net = net
        self.heatmaps = heatmaps

    def forward(self, image: torch.Tensor):
        final = self.net(image)[-1]
        cfg = self.net.cfg
        d = decode(final.heatmaps, final.inv_depth, cfg.input_size, cfg.d_max)
        if self.heatmaps:
            return d.px, d.conf, d.depth, d.V
        return d.px, d.conf, d.depth


@dataclass
class ExportResult:
    onnx: Path
    card: Path
    max_abs_diff: float
    """Largest |ONNX Runtime - PyTorch| over the outputs of the check batch."""


def card_path(onnx_path: str | Path) -> Path:
    """The model card beside an ONNX file: ``MODEL.onnx`` -> ``MODEL.json``."""
    return Path(onnx_path).with_suffix(".json")


def compare_with_onnx(model: ExportModel, onnx_path: Path, image: torch.Tensor) -> float:
    """Largest difference between PyTorch and ONNX Runtime outputs on ``image``. The pixel
    output ``px`` is compared in units of the input width (px / m): float32 rounding of a
    coordinate of a few hundred pixels is ~1e-4 px, which an absolute bound would reject."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = [t.numpy() for t in model(image)]
    got = sess.run(None, {"image": image.numpy()})
    names = [o.name for o in sess.get_outputs()]
    m = float(image.shape[-1])
    return max(float(np.abs(a - b).max()) / (m if n == "px" else 1.0)
               for n, a, b in zip(names, ref, got))


def export_onnx(checkpoint: str | Path, out: str | Path, heatmaps: bool = False,
                check_tolerance: float = 1e-4) -> ExportResult:
    """Export ``checkpoint`` (a .pt of :mod:`egovip.vision.train`) to ``out`` (.onnx) with its
    model card; raises InputError if ONNX Runtime disagrees with PyTorch by more than
    ``check_tolerance`` (pixel coordinates in units of the input width, see
    :func:`compare_with_onnx`)."""
    checkpoint, out = Path(checkpoint), Path(out)
    if out.suffix != ".onnx":
        raise InputError(out, "the output must be a .onnx file")
    ckpt = load_checkpoint(checkpoint)
    net = model_from_checkpoint(ckpt, str(checkpoint))
    model = ExportModel(net, heatmaps).eval()
    m = net.cfg.input_size
    out.parent.mkdir(parents=True, exist_ok=True)
    names = ["px", "conf", "depth", *(["heatmaps"] if heatmaps else [])]
    example = torch.randn(2, 3, m, m, generator=torch.Generator().manual_seed(0))
    # The TorchScript exporter (dynamo=False): the dynamo one needs onnxscript, not installed.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (example,), str(out), opset_version=OPSET, dynamo=False,
                          input_names=["image"], output_names=names,
                          dynamic_axes={n: {0: "batch"} for n in ["image", *names]})
    diff = compare_with_onnx(model, out, example)
    if not diff < check_tolerance:
        raise InputError(out, f"ONNX Runtime differs from PyTorch by {diff:.3g} "
                         f"(> {check_tolerance:g}); the export is not usable")
    train = ckpt.get("train", {})
    card = {
        "format": CARD_FORMAT,
        "version": 1,
        "name": out.stem,
        "variant": ckpt.get("loss", {}).get("variant", train.get("variant", "ours")),
        "detector": net.cfg.to_dict(),
        "joints": list(sk.JOINTS),
        "input": {**INPUT_SPEC, "size": m},
        "outputs": {k: OUTPUT_SPEC[k] for k in names},
        "conf_threshold": CONF_THRESHOLD,
        "camera": ckpt["camera"],
        "opset": OPSET,
        "onnx_max_abs_diff": diff,
        "data_license": data_license(train.get("data")),
        "training": {
            "checkpoint": str(checkpoint),
            "step": ckpt.get("step"),
            "epoch": ckpt.get("epoch"),
            "elapsed_s": ckpt.get("elapsed_s"),
            "data": train.get("data"),
            "config": train,
            "val": ckpt.get("val"),
        },
    }
    cpath = card_path(out)
    cpath.write_text(json.dumps(card, indent=2, default=str) + "\n")
    out.with_suffix(".md").write_text(model_card_markdown(card))
    log.info("exported %s (max |onnx - torch| = %.2g)", out, diff)
    return ExportResult(onnx=out, card=cpath, max_abs_diff=diff)


def _data_list(data: str | list[str] | None) -> list[str]:
    if not data:
        return []
    return [data] if isinstance(data, str) else [str(d) for d in data]


def data_license(data: str | list[str] | None) -> str:
    """The licence condition the training data puts on the weights: the Bandai-Namco motion
    clips are CC BY-NC 4.0, so weights trained on them are for non-commercial use only.
    ``data`` is one dataset folder or several (the strictest condition of them all)."""
    folders = _data_list(data)
    if not folders:
        return "unknown (the training set's dataset.json was not found)"
    clips: dict = {}
    for folder in folders:
        if not (Path(folder) / "dataset.json").is_file():
            return f"unknown (the training set's dataset.json was not found in {folder})"
        try:
            clips.update({f"{folder}/{k}": v for k, v in json.loads(
                (Path(folder) / "dataset.json").read_text()).get("clips", {}).items()})
        except json.JSONDecodeError:
            return f"unknown ({folder}/dataset.json is not valid JSON)"
    if any("bandai" in str(c.get("source", "")).lower() for c in clips.values()):
        return ("CC BY-NC 4.0: trained on the Bandai-Namco-Research-Motiondataset "
                "(c) 2022 Bandai Namco Research Inc.; non-commercial use only, with attribution")
    return "built-in procedural motions only: no condition from the motion data"


def _read_out_nodes(onnx_path: Path) -> list[str]:
    """Names of the last Conv node (the final [H, D] prediction) and every node after it."""
    import onnx

    nodes = onnx.load(str(onnx_path)).graph.node  # topologically sorted (ONNX requires it)
    last_conv = max(i for i, n in enumerate(nodes) if n.op_type == "Conv")
    return [n.name for n in nodes[last_conv:]]


def quantize_int8(onnx_path: str | Path, data: str | Path, out: str | Path | None = None,
                  samples: int = 32) -> Path:
    """Static int8 quantisation (QDQ, per-channel weights) of an exported detector with ONNX
    Runtime, calibrated on ``samples`` training images of the dataset ``data``. Writes
    ``MODEL_int8.onnx`` (or ``out``) and its card (``int8`` notes the calibration)."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from egovip.vision.data import DetectorDataset

    onnx_path = Path(onnx_path)
    card = json.loads(card_path(onnx_path).read_text())
    out = Path(out) if out else onnx_path.with_name(onnx_path.stem + "_int8.onnx")
    ds = DetectorDataset(data, "train", int(card["input"]["size"]))
    if len(ds) == 0:
        raise InputError(data, "no training images to calibrate the int8 model on")
    picks = np.linspace(0, len(ds) - 1, min(samples, len(ds))).astype(int)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(picks)

        def get_next(self):
            i = next(self.it, None)
            return None if i is None else {"image": ds[int(i)]["image"].numpy()[None]}

    pre = out.with_name(out.stem + ".pre.onnx")
    quant_pre_process(str(onnx_path), str(pre), skip_symbolic_shape=True)
    try:
        # The final prediction convolution and the softmax / DSNT read-out after it stay
        # float: a quantised softmax moves the expectation of a broad map by pixels.
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, nodes_to_exclude=_read_out_nodes(pre))
    finally:
        pre.unlink(missing_ok=True)
    card = {**card, "name": out.stem, "int8": {"calibration": str(data), "samples": len(picks)}}
    card_path(out).write_text(json.dumps(card, indent=2, default=str) + "\n")
    return out


def model_card_markdown(card: dict) -> str:
    """A short human-readable model card."""
    d, t = card["detector"], card["training"]
    lines = [
        f"# Joint detector `{card['name']}` ({card['variant']})",
        "",
        f"Stacked hourglass (paper 4.2, fig. 6): {d['stacks']} stacks, {d['features']} features, "
        f"{d['block']} blocks, {d['stem']} stem, input {d['input_size']} px, heatmaps "
        f"{d['input_size'] // 4} px.",
        "",
        f"- input: {card['input']['normalisation']}, RGB, NCHW, left-camera view "
        "(the right view flipped)",
        f"- outputs: {', '.join(card['outputs'])}; visible if conf > {card['conf_threshold']}",
        f"- trained on: `{' '.join(_data_list(t.get('data')))}`, {t.get('step')} steps "
        f"({t.get('epoch')} epochs), "
        f"{(t.get('elapsed_s') or 0) / 60:.1f} min",
        f"- ONNX check: max |onnx - torch| = {card['onnx_max_abs_diff']:.2g}",
        f"- data licence: {card['data_license']}",
        "- pre-training: none. The paper pre-trains on MPII; that cannot be done here (no MPII "
        "data, no internet), so the network is trained from scratch on the synthetic captures",
    ]
    if t.get("val"):
        lines.append("- validation: " + ", ".join(f"{k} {v:.4g}" for k, v in t["val"].items()
                                                   if isinstance(v, int | float)))
    cfg = t.get("config") or {}
    if cfg:
        lines += ["", "Command:", "", "```",
                  f"egovip train detector --data {' '.join(_data_list(cfg.get('data')))} "
                  f"--preset {cfg.get('preset')} "
                  f"--variant {cfg.get('variant')} --epochs {cfg.get('epochs')} "
                  + (f"--max-steps {cfg['max_steps']} " if cfg.get("max_steps") else "")
                  + (f"--max-minutes {cfg['max_minutes']:g} " if cfg.get("max_minutes") else "")
                  + f"--batch {cfg.get('batch')} "
                  + (f"--lr {cfg['lr']:g} " if cfg.get("lr", 2e-3) != 2e-3 else "")
                  + (f"--input-size {cfg['input_size']} " if cfg.get("input_size") else "")
                  + (f"--leg-oversample {cfg['leg_oversample']:g} "
                     if cfg.get("leg_oversample", 1.0) != 1.0 else "")
                  + (f"--precision {cfg['precision']} "
                     if cfg.get("precision", "fp32") != "fp32" else "")
                  + (f"--init {cfg['init_from']} " if cfg.get("init_from") else "")
                  + (f"--warmup-steps {cfg['warmup_steps']} "
                     if cfg.get("warmup_steps", 100) != 100 else "")
                  + (f"--val-every {cfg['val_every']} " if cfg.get("val_every") else "")
                  + f"--threads {cfg.get('threads')} "
                  f"--workers {cfg.get('workers')} --seed {cfg.get('seed')} --out {cfg.get('out')}",
                  "```", "",
                  "A stopped run continues with the same command plus `--resume` (the time "
                  "budget counts training time over resumes)."]
    return "\n".join(lines) + "\n"
