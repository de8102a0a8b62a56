"""Warm start of a detector training from an ONNX export (``egovip train detector --init``).

An :mod:`egovip.vision.export` ONNX file holds the trained weights with every batch norm
folded into the convolution before it (``W' = W gamma / sqrt(var + eps)``,
``b' = beta - mean gamma / sqrt(var + eps)``; the exporter does this in eval mode). The
PyTorch network is rebuilt from the card's network config and given those weights: each
convolution gets ``W'`` and its batch norm becomes the identity affine (mean 0, variance
``1 - eps``, gamma 1, beta ``b'``). The result computes exactly what the ONNX model computes
(checked on a random batch, else InputError). Such a network must train with its batch norms
frozen (``TrainConfig.freeze_bn``): batch statistics would renormalise features whose
statistics were folded away. gamma and beta stay trainable (a per-channel affine).

This lets a user fine-tune the shipped ``detector_fast.onnx`` on their own captures or rig
without the training checkpoint, which is not shipped.
"""

from __future__ import annotations

import json
import logging
from itertools import pairwise
from pathlib import Path

import numpy as np
import torch
from torch import nn

from egovip.errors import InputError
from egovip.vision.network import DetectorConfig, StackedHourglass3D

log = logging.getLogger(__name__)


def _conv_bn_pairs(model: nn.Module) -> dict[nn.Conv2d, nn.BatchNorm2d]:
    """Each convolution directly followed by a batch norm in a Sequential."""
    pairs = {}
    for mod in model.modules():
        if isinstance(mod, nn.Sequential):
            for a, b in pairwise(mod):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    pairs[a] = b
    return pairs


def _execution_order(model: StackedHourglass3D) -> list[nn.Conv2d]:
    """The convolutions in the order one forward pass runs them (the ONNX node order)."""
    order: list[nn.Conv2d] = []
    hooks = [m.register_forward_hook(lambda mod, i, o: order.append(mod))
             for m in model.modules() if isinstance(m, nn.Conv2d)]
    m = model.cfg.input_size
    with torch.no_grad():
        model.eval()(torch.zeros(1, 3, m, m))
    for h in hooks:
        h.remove()
    return order


def model_from_onnx(path: str | Path, tolerance: float = 1e-4) -> tuple[StackedHourglass3D, dict]:
    """The PyTorch network of an egovip detector export, batch norms as identity affines.

    Returns (network in eval mode, the model card). InputError if the file or its card is
    missing, the graph's convolutions do not match the card's network, or the rebuilt
    network's outputs differ from ONNX Runtime's by more than ``tolerance``.
    """
    import onnx
    from onnx import numpy_helper

    from egovip.vision.export import ExportModel, card_path, compare_with_onnx

    path = Path(path)
    card_file = card_path(path)
    if not path.is_file():
        raise InputError(path, "ONNX model not found")
    if not card_file.is_file():
        raise InputError(card_file, "model card not found beside the ONNX file")
    try:
        card = json.loads(card_file.read_text())
        net_cfg = DetectorConfig.from_dict(card["detector"], str(card_file))
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(card_file, f"not a detector model card ({type(e).__name__}: {e})") from None
    try:
        graph = onnx.load(str(path)).graph
    except Exception as e:  # any parse failure is a bad file
        raise InputError(path, f"not a readable ONNX file ({type(e).__name__})") from None
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    nodes = [n for n in graph.node if n.op_type == "Conv"]
    model = StackedHourglass3D(net_cfg)
    convs = _execution_order(model)
    bn_of = _conv_bn_pairs(model)
    if len(nodes) != len(convs):
        raise InputError(path, f"{len(nodes)} convolutions in the graph, the card's network "
                         f"has {len(convs)}")
    with torch.no_grad():
        for k, (node, conv) in enumerate(zip(nodes, convs)):
            try:
                W = inits[node.input[1]]
                b = inits[node.input[2]] if len(node.input) > 2 else np.zeros(W.shape[0], np.float32)
            except KeyError:
                raise InputError(path, f"convolution {k} has no stored weights") from None
            if tuple(W.shape) != tuple(conv.weight.shape):
                raise InputError(path, f"convolution {k}: weights {W.shape}, the network "
                                 f"expects {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(W)))
            bn = bn_of.get(conv)
            if bn is None:
                if conv.bias is None:
                    raise InputError(path, f"convolution {k} has a bias, but the card's network has "
                                     "neither a bias nor a batch norm there")
                conv.bias.copy_(torch.from_numpy(np.array(b)))
            else:
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
                bn.weight.fill_(1.0)
                bn.bias.copy_(torch.from_numpy(np.array(b)))
    model.eval()
    m = net_cfg.input_size
    image = torch.randn(2, 3, m, m, generator=torch.Generator().manual_seed(1))
    diff = compare_with_onnx(ExportModel(model).eval(), path, image)
    if not diff < tolerance:
        raise InputError(path, f"the rebuilt network differs from ONNX Runtime by {diff:.3g}: "
                         "the graph is not an egovip detector export")
    log.info("warm start from %s (%d convolutions, max diff %.2g)", path, len(convs), diff)
    return model, card


def freeze_batch_norms(model: nn.Module) -> None:
    """Put every batch norm in eval mode (running statistics fixed); call after
    ``model.train()``."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
