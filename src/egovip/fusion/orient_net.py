"""The temporal visual-inertial orientation network (paper 4.5, figure 9, eq. 13).

``OrientTransformer`` (torch) maps a window of n = 20 feature vectors (72 values each, eq. 12,
``egovip.fusion.orient_data``) to the 4 upper-bone rotations of the window's last frame in the
root frame (36 values). Figure 9 is not in the text we have; the layers here (docs/orient_net.md):

    x (B, 20, 72) --standardise--> Linear 72->64 + sinusoidal positions --dropout-->
    2 x TransformerEncoderLayer (64 wide, 4 heads, feed-forward 128, pre-norm, dropout 0.2)
    --> LayerNorm --> last time step (B, 64) --> Linear 64->36 (+ skip(x[:, -1])) = y

The skip (``OrientNetConfig.skip``, egovip's choice) adds a rotation made from the last frame's
inputs, so that the layers learn a correction: ``"lower"`` the lower bone's ``R^N``;
``"visual"`` (default) the same, but where the upper bone is seen, turned by the smallest
rotation that takes its y axis onto the visual direction (``visual_skip``: eq. 14 with
alpha = 1), which enforces the paper's ``d(R_u) = d_u^V`` by construction; ``"none"``.

The feature standardisation (the training set's mean and std) and the initial output bias (the
mean target) are buffers/parameters of the model, so the exported ONNX graph takes the raw
features of eq. 12.

``orient_loss`` is eq. 13. ``OrientationNetwork`` is the online ONNX Runtime path with explicit
state: ``from_file``, ``reset()``, ``step(x_t, R_world_root) -> (4, 3, 3)`` world rotations,
keeping its own window (padded by repeating the first frame, as the training windows are).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from egovip.errors import InputError, require_file
from egovip.fusion.orient_data import (
    BODY_CUES_LAYOUT,
    DIR_IDX,
    FEATURE_LAYOUT,
    N_BODY_CUES,
    N_FEATURES,
    N_OUTPUTS,
    UPPER_BONES,
    VIS_DIR,
    WINDOW,
    decode_output,
    mirror_features,
    mirror_outputs,
)

log = logging.getLogger(__name__)

#: Format tag written into the ONNX metadata.
ONNX_FORMAT = "egovip-orient-net/1"


@dataclass
class OrientNetConfig:
    """Layer sizes of the Transformer (saved with every checkpoint and ONNX file)."""

    arch: str = "transformer"
    """``transformer`` (paper figure 9) or ``mlp`` (egovip option: the window's frames, every
    ``mlp_stride``-th back from the last, flattened into a plain multi-layer perceptron of
    ``n_layers`` hidden layers ``d_model`` wide; :class:`OrientMLP`)."""
    mlp_stride: int = 2
    """``mlp`` only: every how many frames of the window the MLP reads (1: all of them)."""
    d_model: int = 64
    """Width of the embedding and of every encoder layer (``mlp``: of every hidden layer)."""
    n_heads: int = 4
    """Attention heads per layer."""
    n_layers: int = 2
    """Transformer encoder layers."""
    d_ff: int = 128
    """Hidden width of each layer's feed-forward block."""
    dropout: float = 0.2
    """Dropout of every layer in training (paper figure 9)."""
    window: int = WINDOW
    """Frames per input window (n of paper 4.5)."""
    skip: str = "visual"
    """What the last layer's output is added to: ``visual`` (the lower bone turned onto the
    visual direction where seen), ``lower`` (the lower bone), ``none``."""
    body_cues: bool = False
    """egovip addition: 5 body cues after the 72 features of eq. 12 (head velocity, head drop
    below the standing height, hip height; ``orient_data.body_cue_features``), 77 in all."""

    @property
    def n_features(self) -> int:
        return N_FEATURES + (N_BODY_CUES if self.body_cues else 0)

    def __post_init__(self) -> None:
        if self.skip not in SKIPS:
            raise InputError("skip", f"must be one of {', '.join(SKIPS)}, got {self.skip!r}")
        if self.arch not in ARCHS:
            raise InputError("arch", f"must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        if self.mlp_stride < 1 or self.n_layers < 1 or self.d_model < 1:
            raise InputError("OrientNetConfig", "mlp_stride, n_layers and d_model must be >= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


SKIPS = ("visual", "lower", "none")
ARCHS = ("transformer", "mlp")


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b along the last axis (written out: exports to any ONNX opset)."""
    i, j = [1, 2, 0], [2, 0, 1]
    return a[..., i] * b[..., j] - a[..., j] * b[..., i]


def _skew(v: torch.Tensor) -> torch.Tensor:
    """[v]x (..., 3, 3) of vectors (..., 3)."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)


def visual_skip(x_last: torch.Tensor) -> torch.Tensor:
    """(B, 72) last-frame features -> (B, 36): per limb the lower bone's ``R^N``, turned where
    the upper bone is seen by ``R^{v2v}(d(R_lower), d^V)`` (Rodrigues: ``I + K + K^2 / (1 + c)``
    with ``K = [a x b]x``, ``c = a . b``). A bone counts as seen when its ``v * d`` block has
    norm > 0.5 (seen: 1, unseen: 1.7e-3). Near-antiparallel directions (an elbow folded past
    ~175 degrees, not a human pose) are clamped, not exact."""
    B = x_last.shape[0]
    R = x_last[:, :N_OUTPUTS].reshape(B, 4, 3, 3)
    vd = x_last[:, VIS_DIR].reshape(B, 4, 3)
    n = vd.norm(dim=-1, keepdim=True)
    seen = (n > 0.5).to(x_last.dtype)[..., None]  # (B, 4, 1, 1)
    a = R[..., :, 1]
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    b = vd / n.clamp_min(1e-6)
    K = _skew(_cross(a, b))
    c = (a * b).sum(-1)[..., None, None]
    eye = torch.eye(3, dtype=x_last.dtype)
    R_turn = eye + K + (K @ K) / (1.0 + c).clamp_min(1e-3)
    out = seen * (R_turn @ R) + (1.0 - seen) * R
    return out.reshape(B, N_OUTPUTS)


def sinusoidal_positions(n: int, d: int) -> torch.Tensor:
    """The fixed positional encoding of Vaswani et al., (n, d)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)[:, : d // 2]
    return pe


def _register_stats(module: nn.Module, n_features: int, feature_mean, feature_std) -> None:
    """The input standardisation buffers ``feature_mean``, ``feature_std`` (n_features,) that
    every orientation network carries (zeros / ones when not given)."""
    def buf(v, default):
        return torch.as_tensor(default if v is None else v, dtype=torch.float32).clone()

    module.register_buffer("feature_mean", buf(feature_mean, np.zeros(n_features)))
    module.register_buffer("feature_std", buf(feature_std, np.ones(n_features)))


def _output_head(width: int, output_mean) -> nn.Linear:
    """The last layer: small weights and the bias at the mean target (or mean correction), so
    an untrained network outputs about its skip."""
    head = nn.Linear(width, N_OUTPUTS)
    with torch.no_grad():
        head.weight.mul_(0.1)
        if output_mean is not None:
            head.bias.copy_(torch.as_tensor(output_mean, dtype=torch.float32))
    return head


def _add_skip(skip: str, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """y plus the skip of ``OrientNetConfig.skip`` built from the window's last frame."""
    if skip == "lower":
        return y + x[:, -1, :N_OUTPUTS]  # the lower bones' R^N, block for block
    if skip == "visual":
        return y + visual_skip(x[:, -1])
    return y


class OrientTransformer(nn.Module):
    """f: x (B, n, 72) -> y (B, 36), the last frame's upper bones in the root frame."""

    def __init__(
        self,
        config: OrientNetConfig | None = None,
        feature_mean: np.ndarray | None = None,
        feature_std: np.ndarray | None = None,
        output_mean: np.ndarray | None = None,
    ):
        super().__init__()
        self.config = cfg = config or OrientNetConfig()
        nf = cfg.n_features
        _register_stats(self, nf, feature_mean, feature_std)
        self.register_buffer("positions", sinusoidal_positions(cfg.window, cfg.d_model))
        self.embed = nn.Linear(nf, cfg.d_model)
        self.drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, norm=nn.LayerNorm(cfg.d_model),
                                             enable_nested_tensor=False)
        self.head = _output_head(cfg.d_model, output_mean)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[1]  # x: (B, n, 72), frames oldest first
        h = self.embed((x - self.feature_mean) / self.feature_std) + self.positions[:n]
        h = self.encoder(self.drop(h))  # (B, n, d_model)
        return _add_skip(self.config.skip, self.head(h[:, -1]), x)  # (B, 36)


class OrientMLP(nn.Module):
    """f: x (B, n, 72|77) -> y (B, 36) as :class:`OrientTransformer`, by a plain MLP (egovip
    option ``OrientNetConfig.arch = "mlp"``).

    The frames ``n - 1, n - 1 - s, ...`` (s = ``mlp_stride``; the last one always) of the
    standardised window are flattened and go through ``n_layers`` blocks ``Linear -> GELU ->
    dropout`` of width ``d_model``, then a linear head; the skip and the head's initialisation
    are the Transformer's. Measured on clean inputs (benchmarks/thigh_bound.py), an MLP of
    this shape told the thighs better than the shipped Transformer (docs/orient_net.md)."""

    def __init__(
        self,
        config: OrientNetConfig | None = None,
        feature_mean: np.ndarray | None = None,
        feature_std: np.ndarray | None = None,
        output_mean: np.ndarray | None = None,
    ):
        super().__init__()
        self.config = cfg = config or OrientNetConfig(arch="mlp")
        nf = cfg.n_features
        _register_stats(self, nf, feature_mean, feature_std)
        frames = torch.arange(cfg.window - 1, -1, -cfg.mlp_stride)
        self.register_buffer("frames", frames)
        layers: list[nn.Module] = []
        width_in = len(frames) * nf
        for _ in range(cfg.n_layers):
            layers += [nn.Linear(width_in, cfg.d_model), nn.GELU(), nn.Dropout(cfg.dropout)]
            width_in = cfg.d_model
        self.body = nn.Sequential(*layers)
        self.head = _output_head(cfg.d_model, output_mean)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] != self.config.window:
            raise InputError("OrientMLP", f"takes windows of {self.config.window} frames, got "
                             f"{x.shape[1]}")
        h = ((x - self.feature_mean) / self.feature_std).index_select(1, self.frames)
        return _add_skip(self.config.skip, self.head(self.body(h.flatten(1))), x)


def build_orient_model(config: OrientNetConfig, **stats) -> OrientTransformer | OrientMLP:
    """The network of ``config.arch`` (``stats``: feature_mean, feature_std, output_mean)."""
    return (OrientMLP if config.arch == "mlp" else OrientTransformer)(config, **stats)


def output_directions(y: torch.Tensor) -> torch.Tensor:
    """d(R) = R[:, 1] (eq. 2) of each 9-block of y (..., 36), normalised: (..., 4, 3)."""
    d = y.reshape(*y.shape[:-1], 4, 9)[..., torch.as_tensor(DIR_IDX)]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-8)


@dataclass
class OrientLoss:
    """Eq. 13 per batch: ``total = mse + dir_weight * direction`` (batch means)."""

    total: torch.Tensor
    mse: torch.Tensor
    direction: torch.Tensor


def orient_loss(
    y: torch.Tensor, y_gt: torch.Tensor, seen: torch.Tensor, dir_weight: float = 1.0,
    eps: float = 1e-6, unseen_dir_weight: float = 0.0,
    bone_weights: torch.Tensor | None = None,
    sample_weights: torch.Tensor | None = None,
) -> OrientLoss:
    """Eq. 13: ``||y - y_gt||^2 + sum_i v_i acos(d(R_i^o) . d_i^gt)`` averaged over the batch.

    y, y_gt (B, 36); seen (B, 4) the visual-input flags v_i of the last frame. d(R^o) is the
    normalised y column of the raw output; the cosine is clamped to [-1 + eps, 1 - eps] so that
    acos keeps a finite gradient when the directions agree exactly. ``unseen_dir_weight``
    (egovip option, 0 = the paper) also weights the direction term of unseen bones,
    ``v_i + w (1 - v_i)``: the bone direction is what places the elbows and knees.
    ``bone_weights`` (4,) (egovip option, None = all 1) weights both terms per upper bone, so a
    network trained only for its thighs (``--bone-weights 0,0,1,1``) spends itself on them.
    ``sample_weights`` (B, 4) (egovip option, None = all 1) weights both terms per window and
    bone (``--outside-weight``: the windows whose limb is outside the fields of view).
    """
    w_bone = torch.ones(4, dtype=y.dtype) if bone_weights is None else bone_weights
    if sample_weights is not None:
        w_bone = w_bone * sample_weights
    sq = ((y - y_gt) ** 2).reshape(*y.shape[:-1], 4, 9).sum(-1)
    mse = (w_bone * sq).sum(-1).mean()
    cos = (output_directions(y) * output_directions(y_gt)).sum(-1).clamp(-1 + eps, 1 - eps)
    weight = (seen + unseen_dir_weight * (1.0 - seen)) * w_bone
    direction = (weight * torch.acos(cos)).sum(-1).mean()
    return OrientLoss(total=mse + dir_weight * direction, mse=mse, direction=direction)


class OrientEnsemble(nn.Module):
    """The mean raw output of several trained :class:`OrientTransformer` s with the same
    inputs (egovip addition; ``egovip train orient-ensemble``). Averaging the 36 raw values
    before the SVD projection is the chordal mean of the members' rotations: independent
    training runs err differently, so the mean errs less (docs/orient_net.md, measured)."""

    def __init__(self, members: Sequence[OrientTransformer | OrientMLP]):
        super().__init__()
        members = list(members)
        if not members:
            raise InputError("OrientEnsemble", "needs at least one member")
        first = members[0].config
        for m in members[1:]:
            if (m.config.window, m.config.n_features) != (first.window, first.n_features):
                raise InputError("OrientEnsemble", "members differ in window or features: "
                                 f"{m.config.to_dict()} vs {first.to_dict()}")
        self.members = nn.ModuleList(members)
        self.config = first

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(0)


#: Output columns of the upper arms and of the thighs (blocks of 9 in ``UPPER_BONES`` order).
ARM_OUTPUTS = [9 * i + k for i, b in enumerate(UPPER_BONES) if "arm" in b for k in range(9)]
THIGH_OUTPUTS = [9 * i + k for i, b in enumerate(UPPER_BONES) if "thigh" in b for k in range(9)]


class OrientLimbSplit(nn.Module):
    """The upper arms from one network and the thighs from another, as one network (egovip
    addition; ``egovip train orient-ensemble --leg-runs``). Both read the same window; the
    output is the arms' network's 36 values with the thighs' blocks replaced. Measured on the
    validation captures, MLP thighs and Transformer arms beat either network alone
    (docs/orient_net.md)."""

    def __init__(self, arms: nn.Module, legs: nn.Module):
        super().__init__()
        a, b = arms.config, legs.config
        if (a.window, a.n_features) != (b.window, b.n_features):
            raise InputError("OrientLimbSplit", "the arms' and the legs' networks differ in window "
                             f"or features: {a.window} x {a.n_features} vs {b.window} x "
                             f"{b.n_features}")
        self.arms, self.legs = arms, legs
        self.config = a
        self.register_buffer("thigh_mask", torch.zeros(N_OUTPUTS))
        self.thigh_mask[THIGH_OUTPUTS] = 1.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.arms(x) * (1.0 - self.thigh_mask) + self.legs(x) * self.thigh_mask


# ----------------------------------------------------------------------------- ONNX


def export_onnx(model: nn.Module, path: str | Path,
                metadata: dict | None = None) -> Path:
    """Write ``model`` as ONNX (opset 17): input ``x`` (B, n, 72) float32, output ``y`` (B, 36);
    the config, fps and layout go into the metadata (``OrientationNetwork.from_file`` reads it)."""
    import warnings

    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    x = torch.zeros(1, model.config.window, model.config.n_features)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
        torch.onnx.export(model, (x,), str(path), opset_version=17, dynamo=False,
                          input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}})
    proto = onnx.load(str(path))
    meta = {"format": ONNX_FORMAT, "window": str(model.config.window),
            "n_features": str(model.config.n_features), "n_outputs": str(N_OUTPUTS),
            "feature_layout": FEATURE_LAYOUT + (", " + BODY_CUES_LAYOUT
                                                if model.config.body_cues else ""),
            "body_cues": str(int(model.config.body_cues)), "upper_bones": ",".join(UPPER_BONES),
            "config": json.dumps(model.config.to_dict())}
    meta.update({k: str(v) for k, v in (metadata or {}).items()})
    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def _prune(nodes: list, inits: list, output: str) -> tuple[list, list]:
    """The nodes (in order) and initializers that ``output`` depends on."""
    need, keep = {output}, []
    for n in reversed(nodes):
        if any(o in need for o in n.output):
            keep.append(n)
            need.update(n.input)
    return keep[::-1], [t for t in inits if t.name in need]


def thigh_branch_onnx(path: str | Path) -> bytes | None:
    """The thighs' network of a limb-split file (``compose_limb_split_onnx``) as a model of
    its own (serialized, input ``x``, output ``y`` with the 36 outputs of that network, whose
    thigh blocks are the file's), or None for a file of one network. The thighs' mirror pass
    (``OrientationNetwork.mirror_thighs``) runs only this branch on the mirrored window."""
    import onnx
    from onnx import helper

    m = onnx.load(str(path))
    meta = {q.key: q.value for q in m.metadata_props}
    produced = {o for n in m.graph.node for o in n.output}
    out = next((t for t in ("legs/legs/y", "legs/y") if t in produced), None)
    if "limbs" not in meta or out is None:
        return None
    nodes, inits = _prune(list(m.graph.node), list(m.graph.initializer), out)
    nodes.append(helper.make_node("Identity", [out], ["y"]))
    graph = helper.make_graph(nodes, "thigh_branch", [m.graph.input[0]], [m.graph.output[0]],
                              inits)
    model = helper.make_model(graph, opset_imports=list(m.opset_import), ir_version=m.ir_version)
    return model.SerializeToString()


def compose_limb_split_onnx(arms_path: str | Path, legs_path: str | Path, path: str | Path,
                            metadata: dict | None = None) -> Path:
    """One ONNX file from two exported orientation networks: the upper arms' outputs of
    ``arms_path``, the thighs' of ``legs_path`` (``OrientLimbSplit`` at the ONNX level, for
    an arms network whose training runs are gone but whose file and card ship). Both graphs
    read the same input ``x``; their node and tensor names are prefixed ``arms/`` and
    ``legs/``. A part that is itself such a split contributes only the branch used (its own
    ``arms/`` or ``legs/`` network): nodes no output depends on are dropped, so composing
    with a shipped split file does not run its other half. The metadata is the arms file's
    (window, fps, features), updated by ``metadata``."""
    import onnx
    from onnx import compose, helper, numpy_helper

    models = []
    for p, prefix in ((arms_path, "arms/"), (legs_path, "legs/")):
        p = require_file(p, "orientation network")
        try:
            m = onnx.load(str(p))
        except Exception as e:
            raise InputError(p, f"not a loadable ONNX model ({type(e).__name__}: {e})") from None
        meta = {q.key: q.value for q in m.metadata_props}
        if meta.get("format") != ONNX_FORMAT:
            raise InputError(p, f"not an egovip orientation network (format {meta.get('format')!r})")
        models.append((compose.add_prefix(m, prefix), meta, prefix))
    (a, meta_a, _), (_, meta_b, _) = models
    for key in ("window", "n_features"):
        if meta_a.get(key) != meta_b.get(key):
            raise InputError(legs_path, f"its {key} is {meta_b.get(key)}, the arms network's "
                             f"{meta_a.get(key)}: they must read the same windows")
    nodes, inits = [], []
    for m, _, prefix in models:
        for n in m.graph.node:
            n.input[:] = ["x" if name == prefix + "x" else name for name in n.input]
        nodes += list(m.graph.node)
        inits += list(m.graph.initializer)
    # the output of each part: a split part's own branch for that limb group (when its graph
    # has it, as compose_limb_split_onnx names it), else its y
    produced = {o for n in nodes for o in n.output}
    outs = [prefix + prefix + "y" if "limbs" in meta and prefix + prefix + "y" in produced
            else prefix + "y" for _, meta, prefix in models]
    mask = np.zeros(N_OUTPUTS, np.float32)
    mask[THIGH_OUTPUTS] = 1.0
    inits += [numpy_helper.from_array(mask, "split/thigh_mask"),
              numpy_helper.from_array(1.0 - mask, "split/arm_mask")]
    nodes += [helper.make_node("Mul", [outs[0], "split/arm_mask"], ["split/arms"]),
              helper.make_node("Mul", [outs[1], "split/thigh_mask"], ["split/legs"]),
              helper.make_node("Add", ["split/arms", "split/legs"], ["y"])]
    nodes, inits = _prune(nodes, inits, "y")
    x_in = a.graph.input[0]
    x_in.name = "x"
    y_out = a.graph.output[0]
    y_out.name = "y"
    graph = helper.make_graph(nodes, "orient_limb_split", [x_in], [y_out], inits)
    model = helper.make_model(graph, opset_imports=list(a.opset_import),
                              ir_version=a.ir_version)
    meta = dict(meta_a)
    meta.update({"limbs": "upper arms from the first network, thighs from the second",
                 "legs_config": meta_b.get("config", "")})
    quant = [f"{part}: {m[QUANT_KEY]}" for part, m in (("arms", meta_a), ("legs", meta_b))
             if QUANT_KEY in m]
    meta.pop(QUANT_KEY, None)
    if quant:  # an int8 part quantizes its activations per call: run one window at a time
        meta[QUANT_KEY] = "; ".join(quant)
    meta.update({k: str(v) for k, v in (metadata or {}).items()})
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


#: ONNX metadata key of a quantized network (its value says how; ``quantize_onnx``).
QUANT_KEY = "quantization"


@dataclass(frozen=True)
class QuantizeConfig:
    """How ``quantize_onnx`` quantizes (ONNX Runtime's dynamic quantization: int8 weights,
    activations quantized per call from their own range)."""

    per_channel: bool = True
    """One scale per output channel of each weight matrix (measured on the shipped network's
    test windows: p99 of the per-bone change 1.0-1.6 degrees, against 1.0-2.1 per tensor)."""
    reduce_range: bool = True
    """7-bit weights: the u8 x s8 products of CPUs without VNNI (AVX2's VPMADDUBSW) then
    cannot saturate, so the file gives the same numbers on every x86 CPU."""

    def describe(self) -> str:
        return (f"int8 dynamic (ONNX Runtime quantize_dynamic: weights QInt8"
                f"{', per channel' if self.per_channel else ', per tensor'}"
                f"{', reduced range (7 bit)' if self.reduce_range else ''}; activations per call)")


class _DropQuantAdvice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "pre-processing before quantization" not in record.getMessage()


def quantize_onnx(src: str | Path, dst: str | Path, config: QuantizeConfig | None = None) -> Path:
    """``src`` (an exported orientation network) with its MatMul / Gemm weights in int8
    (``QuantizeConfig``), its metadata kept and ``QUANT_KEY`` added. The weights take a quarter
    of the memory, so the network runs faster when the detector has just flushed the caches
    (docs/orient_net.md, measured). The activations are quantized over the whole input
    tensor, so a batch's outputs depend on the batch: ``OrientationNetwork`` runs a quantized
    file one window at a time."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    config = config or QuantizeConfig()
    src = require_file(src, "orientation network")
    try:
        model = onnx.load(str(src))
    except Exception as e:
        raise InputError(src, f"not a loadable ONNX model ({type(e).__name__}: {e})") from None
    meta = {q.key: q.value for q in model.metadata_props}
    if meta.get("format") != ONNX_FORMAT:
        raise InputError(src, f"not an egovip orientation network (format {meta.get('format')!r})")
    if QUANT_KEY in meta:
        raise InputError(src, f"is quantized already ({meta[QUANT_KEY]})")
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    root, advice = logging.getLogger(), _DropQuantAdvice()
    root.addFilter(advice)  # its "consider pre-processing" warning, on every call
    try:
        quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8,
                         per_channel=config.per_channel, reduce_range=config.reduce_range)
    finally:
        root.removeFilter(advice)
    out = onnx.load(str(dst))
    kept = {q.key: q.value for q in out.metadata_props}
    del out.metadata_props[:]
    for k, v in {**meta, **kept, QUANT_KEY: config.describe()}.items():
        out.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(out)
    onnx.save(out, str(dst))
    return dst


class OrientationNetwork:
    """Online upper-bone orientations from an exported network (ONNX Runtime, CPU).

    State: the last ``window`` feature vectors. Before ``window`` frames have been seen, the
    window is padded by repeating the first frame (as in training). Use ``reset()`` between
    sequences. Not thread-safe (one instance per stream).
    """

    def __init__(self, session, window: int, fps: float | None, metadata: dict[str, str],
                 n_features: int = N_FEATURES, step_session=None, mirror: bool = False,
                 thigh_session=None, mirror_thighs: bool = False):
        self._session = session
        #: mirror test-time augmentation: every window also goes in mirrored
        #: (``orient_data.mirror_features``) and the output is the mean of the direct one and
        #: the mirrored one mapped back (egovip addition; docs/orient_net.md)
        self.mirror = bool(mirror)
        #: the mirror pass for the thighs alone (egovip addition; ignored with ``mirror``):
        #: the mirrored window goes through ``thigh_session`` (the thighs' branch of a
        #: limb-split file, ``thigh_branch_onnx``) and only the thighs' outputs are averaged.
        #: A file of one network has no such branch and runs without it (``from_file``)
        self.mirror_thighs = bool(mirror_thighs) and not self.mirror and thigh_session is not None
        self._thigh_session = thigh_session
        #: a session of the same model with the batch fixed to 1 for ``step`` (its shape
        #: computations fold away: 0.54 against 0.64 ms a call, measured); else ``session``
        self._step_session = step_session or session
        self.window = window
        self.fps = fps
        self.metadata = metadata
        self.n_features = int(n_features)
        #: the network takes the 5 body cues after eq. 12's 72 features (OrientNetConfig.body_cues)
        self.body_cues = self.n_features == N_FEATURES + N_BODY_CUES
        #: an int8 file (``quantize_onnx``): its activations are quantized over the whole
        #: input, so every window goes in alone and a batch gives what ``step`` would
        self.quantized = QUANT_KEY in metadata
        self._buf = np.zeros((window, self.n_features), np.float32)
        self._head = 0  # ring index of the oldest frame once full
        self._count = 0

    @classmethod
    def from_file(cls, path: str | Path, threads: int = 1, mirror: bool = False,
                  mirror_thighs: bool = False) -> OrientationNetwork:
        """Load ``orient_net.onnx`` (written by ``export_onnx``); ``threads`` intra-op threads
        (1 is fastest for this small model); ``mirror``: the mirror test-time augmentation
        (``OrientationNetwork.mirror``); ``mirror_thighs``: the same for the thighs alone,
        through the file's thighs' branch (``OrientationNetwork.mirror_thighs``; a file of one
        network has none, and runs without it: its thighs were not chosen with it)."""
        import onnxruntime as ort

        path = require_file(path, "orientation network")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise InputError(path, f"not a loadable ONNX model ({type(e).__name__}: {e})") from None
        meta = dict(session.get_modelmeta().custom_metadata_map)
        if meta.get("format") != ONNX_FORMAT:
            raise InputError(path, f"not an egovip orientation network (format "
                                   f"{meta.get('format')!r}, expected {ONNX_FORMAT!r})")
        inp = session.get_inputs()[0]
        sizes = (N_FEATURES, N_FEATURES + N_BODY_CUES)
        if inp.name != "x" or len(inp.shape) != 3 or inp.shape[2] not in sizes:
            raise InputError(path, f"input must be x (B, n, {N_FEATURES} or "
                                   f"{N_FEATURES + N_BODY_CUES}), got {inp.name} {inp.shape}")
        fps = float(meta["fps"]) if "fps" in meta else None
        step_session = None
        if mirror and not isinstance(inp.shape[0], str) and inp.shape[0] != 2:
            raise InputError(path, f"has a fixed batch of {inp.shape[0]}: the mirror pass needs a "
                                   "free batch dimension (files of export_onnx have one)")
        if isinstance(inp.shape[0], str):  # a named free batch dimension: fix it for step()
            one_call = mirror and QUANT_KEY not in meta  # a quantized file: one window a call
            opts.add_free_dimension_override_by_name(inp.shape[0], 2 if one_call else 1)
            step_session = ort.InferenceSession(str(path), opts,
                                                providers=["CPUExecutionProvider"])
        thigh_session = None
        if mirror_thighs and not mirror:
            branch = thigh_branch_onnx(path)
            if branch is not None:
                thigh_session = ort.InferenceSession(branch, opts,
                                                     providers=["CPUExecutionProvider"])
        return cls(session, int(meta.get("window", WINDOW)), fps, meta, int(inp.shape[2]),
                   step_session, mirror, thigh_session, mirror_thighs)

    def reset(self) -> None:
        self._count = 0
        self._head = 0

    def window_features(self) -> np.ndarray:
        """The current window (n, 72), oldest frame first."""
        if self._count == 0:
            raise InputError("OrientationNetwork", "no frame yet: call step() first")
        if self._count < self.window:
            first = self._buf[0]
            pad = np.repeat(first[None], self.window - self._count, axis=0)
            return np.concatenate([pad, self._buf[: self._count]])
        return np.roll(self._buf, -self._head, axis=0)

    def push(self, features_t: np.ndarray) -> None:
        """Add one frame's features (72,) to the window."""
        x = np.asarray(features_t, dtype=np.float32)
        if x.shape != (self.n_features,) or not np.all(np.isfinite(x)):
            raise InputError("OrientationNetwork.step", f"features must be ({self.n_features},) "
                             f"finite, got shape {x.shape}")
        if self._count < self.window:
            self._buf[self._count] = x
            self._count += 1
        else:
            self._buf[self._head] = x
            self._head = (self._head + 1) % self.window

    def predict_root(self, windows: np.ndarray) -> np.ndarray:
        """Batched windows (B, n, 72) -> raw outputs (B, 36) (root frame, not projected);
        a quantized file's one window at a time (``quantized``)."""
        x = np.ascontiguousarray(windows, dtype=np.float32)
        if self.quantized and len(x) > 1:
            return np.concatenate([self._run_one(w[None]) for w in x])
        return self._session.run(None, {"x": x})[0]

    def _run_one(self, w: np.ndarray) -> np.ndarray:
        """One window (1, n, F) of a quantized file, on its batch-1 session."""
        return self._step_session.run(None, {"x": w})[0]

    def step(self, features_t: np.ndarray, R_world_root: np.ndarray) -> np.ndarray:
        """One frame: features (72,) and the same ``R_world_root`` (3, 3) the features were
        normalised with -> upper-bone rotations (4, 3, 3) in the world (``UPPER_BONES``)."""
        R_world_root = np.asarray(R_world_root, dtype=float)
        if R_world_root.shape != (3, 3):
            raise InputError("OrientationNetwork.step",
                             f"R_world_root must be (3, 3), got {R_world_root.shape}")
        self.push(features_t)
        return self.predict(R_world_root)

    def load_window(self, window: np.ndarray) -> None:
        """Replace the window with ``window`` (k, F), oldest frame first, k <= ``window``
        (``ReconstructorConfig.orient_refeature``: the past frames' features recomputed with
        the current IMU calibration)."""
        x = np.asarray(window, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features or not 1 <= len(x) <= self.window \
                or not np.all(np.isfinite(x)):
            raise InputError("OrientationNetwork.load_window", f"window must be (1..{self.window}, "
                             f"{self.n_features}) finite, got {x.shape}")
        self._buf[: len(x)] = x
        self._count = len(x)
        self._head = 0

    def predict(self, R_world_root: np.ndarray) -> np.ndarray:
        """The upper-bone rotations (4, 3, 3) in the world from the current window."""
        R_world_root = np.asarray(R_world_root, dtype=float)
        w = self.window_features()
        if not self.mirror:
            y = self._step_session.run(None, {"x": w[None]})[0][0]
            if self.mirror_thighs:
                ym = self._thigh_session.run(None, {"x": mirror_features(w)[None]})[0]
                y = y.copy()
                y[THIGH_OUTPUTS] = 0.5 * (y[THIGH_OUTPUTS] + mirror_outputs(ym)[0][THIGH_OUTPUTS])
            return decode_output(y, R_world_root)
        if self.quantized:
            y = np.concatenate([self._run_one(w[None]), self._run_one(mirror_features(w)[None])])
        else:
            y = self._step_session.run(None, {"x": np.stack([w, mirror_features(w)])})[0]
        return decode_output(0.5 * (y[0] + mirror_outputs(y[1])), R_world_root)

    def run(self, features: np.ndarray, R_world_root: np.ndarray, batch: int = 512) -> np.ndarray:
        """Offline over a whole sequence: features (T, 72), roots (T, 3, 3) -> (T, 4, 3, 3),
        the same as ``reset()`` and T calls of ``step`` (independent of the current state)."""
        from egovip.fusion.orient_data import window_indices

        features = np.asarray(features, dtype=np.float32)
        if features.ndim != 2 or features.shape[1] != self.n_features:
            raise InputError("OrientationNetwork.run",
                             f"features must be (T, {self.n_features}), got {features.shape}")
        windows = features[window_indices(len(features), self.window)]

        def raw(w: np.ndarray) -> np.ndarray:
            return np.concatenate([self.predict_root(w[i : i + batch])
                                   for i in range(0, len(w), batch)])

        y = raw(windows)
        if self.mirror:
            y = 0.5 * (y + mirror_outputs(raw(mirror_features(windows))))
        elif self.mirror_thighs:  # one window a call, as step() (an int8 branch)
            ym = np.concatenate([self._thigh_session.run(None, {"x": w[None]})[0]
                                 for w in mirror_features(windows)])
            y = y.copy()
            y[:, THIGH_OUTPUTS] = 0.5 * (y[:, THIGH_OUTPUTS] + mirror_outputs(ym)[:, THIGH_OUTPUTS])
        return decode_output(y, R_world_root)
