"""The cut points a network of the user's own offers (``cuts = "auto"``): module outputs that are a new
feature map, in the order the forward pass makes them, each with its shape.

A candidate is a block, not a layer inside one: a child of the model, or a child of a container
(``nn.Sequential``, ``nn.ModuleList``) that has layers of its own (``layer1.0`` of a torchvision ResNet).
The layers inside a block (a ``stem``'s conv and batch norm, a residual block's ``conv1``) are left out,
and so is a pointwise module (activation, normalisation, dropout, identity): its output is the feature
map of the module before it, activated.  Two candidates whose outputs are the same tensor (a container
and its last child) are one cut point, named by the outer one.  Each kept point must also split (one
value crosses it, :func:`tasknet_edge.split.cut.split_model`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from tasknet_edge.errors import UserError
from tasknet_edge.models.programs import has_module_stacks
from tasknet_edge.split.cut import is_splittable, list_cuts, split_model

CONTAINERS = (nn.Sequential, nn.ModuleList, nn.ModuleDict)
POINTWISE = (nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.PReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish,
             nn.Hardswish, nn.Hardsigmoid, nn.Hardtanh, nn.Sigmoid, nn.Tanh, nn.Softplus, nn.Identity,
             nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.AlphaDropout,
             nn.modules.batchnorm._BatchNorm, nn.GroupNorm, nn.LayerNorm, nn.modules.instancenorm._InstanceNorm,
             nn.LocalResponseNorm)


@dataclass(frozen=True)
class CutPoint:
    path: str
    shape: tuple[int, ...]  # one input's feature map at the cut (C, H, W)


def _candidates(model: nn.Module, max_depth: int) -> list[str]:
    modules = dict(model.named_modules())
    out = []
    for path, m in modules.items():
        if not path or path.count(".") >= max_depth or isinstance(m, POINTWISE):
            continue
        parent = path.rpartition(".")[0]
        if parent and not (isinstance(modules[parent], CONTAINERS) and any(True for _ in m.children())):
            continue  # a layer inside a block (or a container's plain layer)
        out.append(path)
    return out


@torch.no_grad()
def auto_cut_points(model: nn.Module, input_shape: Sequence[int], max_depth: int = 2) -> list[CutPoint]:
    """The distinct cut points of ``model`` (see the module docstring), in forward order."""
    candidates = _candidates(model, max_depth)
    modules = dict(model.named_modules())
    finished: list[tuple[str, torch.Tensor]] = []
    hooks = [modules[p].register_forward_hook(lambda _m, _i, o, p=p: finished.append((p, o))) for p in candidates]
    was_training = model.training
    model.eval()
    try:
        # a random input: on zeros, the maps of an untrained network could be equal by coincidence
        model(torch.rand(1, *(int(d) for d in input_shape), generator=torch.Generator().manual_seed(0)))
    except Exception as e:  # the user's network and its declared input are the user's to reconcile
        raise UserError(f"the network does not take one input of shape {tuple(input_shape)}: "
                        f"{type(e).__name__}: {str(e)[:200]}") from None
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    calls: dict[str, int] = {}
    for p, _ in finished:
        calls[p] = calls.get(p, 0) + 1
    points: list[CutPoint] = []
    seen: list[tuple[str, torch.Tensor]] = []
    for p, out in finished:
        if calls[p] != 1 or not isinstance(out, torch.Tensor) or out.ndim != 4:
            continue  # called twice (no one place to cut), or not a feature map (N, C, H, W)
        same = next((q for q, o in seen if o.shape == out.shape and (o.data_ptr() == out.data_ptr()
                                                                      or torch.equal(o, out))), None)
        if same is not None:  # one feature map: the outer module names it
            if same.startswith(p + ".") or p.count(".") < same.count("."):
                points = [c for c in points if c.path != same]
                seen = [(q, o) for q, o in seen if q != same]
            else:
                continue
        try:
            split_model(model, p, input_shape)
        except UserError:
            continue  # a skip connection crosses it, or fx cannot trace it
        seen.append((p, out))
        points.append(CutPoint(p, tuple(int(d) for d in out.shape[1:])))
    return points


def auto_cuts(model: nn.Module, input_shape: Sequence[int], max_depth: int = 2) -> list[str]:
    """The cut points a model offers by itself: its named blocks (EfficientNet, nn.Sequential), else its
    distinct block outputs (:func:`tasknet_edge.split.cut_points.auto_cut_points`); a saved program, every
    module path up to ``max_depth`` levels deep where one (C, H, W) feature map crosses, in forward order."""
    if is_splittable(model):
        return list_cuts(model)
    if not has_module_stacks(model):
        return [c.path for c in auto_cut_points(model, input_shape, max_depth)]
    found: list[str] = []
    for path, _ in model.named_modules():
        if not path or path.count(".") >= max_depth:
            continue
        try:
            sp = split_model(model, path, input_shape)
        except UserError:
            continue
        if len(sp.feature_shape) == 3:
            found.append(path)
    return found
