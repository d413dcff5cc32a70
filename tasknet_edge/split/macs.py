"""Exact multiply-accumulate (MAC) and parameter counts, from forward hooks on one dummy input of batch 1.

Counted, per call (a module called twice counts twice):

* ``Conv1d/2d/3d`` (incl. grouped and depthwise): ``out_elements * (C_in / groups) * prod(kernel)``,
  where ``out_elements = C_out * prod(out_spatial)``.  Padding positions are multiplied too, as every
  direct/im2col kernel does.
* ``ConvTranspose1d/2d/3d``: ``in_elements * (C_out / groups) * prod(kernel)`` -- each input value is
  scattered through the kernel once, including products later cropped by ``padding``.
* ``Linear``: ``out_elements * in_features`` (for inputs with extra leading dims, per row).

Not counted (by the usual convention, e.g. EfficientNet-B0's "0.39 B FLOPs"): bias adds, batch norm,
activations, pooling, element-wise adds/multiplies (squeeze-excitation scaling, residuals) and any
``torch.nn.functional`` call made outside a module.  Leaf modules that own parameters but are none of
the above are listed in ``Count.uncounted`` so nothing is silently missed.

A ``torch.export`` program (:mod:`tasknet_edge.models.programs`: an fx graph of aten ops, no modules called) is
counted op by op from its graph, with the same rules (``aten.conv*``, ``aten.linear``), shapes from one
propagation of the same input.

``int8_bytes`` is the parameter storage of a full-integer TFLite model after batch-norm folding: one
byte per conv/linear weight plus an int32 bias (4 bytes) per output channel; norm layers fold away;
any other parameter is one byte.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from torch import nn

_CONV = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
_TCONV = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORM = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.LayerNorm, nn.GroupNorm, nn.InstanceNorm1d,
         nn.InstanceNorm2d, nn.InstanceNorm3d)


@dataclass
class LayerCount:
    """One module's share: MACs summed over its calls, its own (non-recursive) parameters."""

    name: str
    type: str
    macs: int
    params: int
    calls: int
    out_shape: tuple[int, ...]


@dataclass
class Count:
    """Totals and the per-module breakdown (leaf modules that were called, in call order)."""

    macs: int
    params: int
    int8_bytes: int
    layers: list[LayerCount] = field(default_factory=list)
    uncounted: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"macs": self.macs, "params": self.params, "int8_bytes": self.int8_bytes,
                "uncounted": self.uncounted,
                "layers": [{"name": lc.name, "type": lc.type, "macs": lc.macs, "params": lc.params,
                            "calls": lc.calls, "out_shape": list(lc.out_shape)} for lc in self.layers]}


def layer_macs(module: nn.Module, inp: torch.Tensor, out: torch.Tensor) -> int:
    """MACs of one call of a conv / transposed conv / linear module (0 for anything else)."""
    if isinstance(module, _CONV):
        k = math.prod(module.kernel_size)
        return out.numel() * (module.in_channels // module.groups) * k
    if isinstance(module, _TCONV):
        k = math.prod(module.kernel_size)
        return inp.numel() * (module.out_channels // module.groups) * k
    if isinstance(module, nn.Linear):
        return out.numel() * module.in_features
    return 0


_GRAPH_CONV = {"conv1d", "conv2d", "conv3d", "convolution"}
_GRAPH_TCONV = {"conv_transpose1d", "conv_transpose2d", "conv_transpose3d"}
_GRAPH_NORM = {"batch_norm", "_native_batch_norm_legit_no_training", "layer_norm", "group_norm", "instance_norm"}


def is_aten_graph(module: nn.Module) -> bool:
    """An fx graph of aten ops (what a torch.export program becomes): its modules hold weights, never run."""
    from torch import fx

    return isinstance(module, fx.GraphModule) and not any(n.op == "call_module" for n in module.graph.nodes) \
        and any(isinstance(n.target, torch._ops.OpOverload) for n in module.graph.nodes)


def _op(n) -> str:
    return str(getattr(n.target, "__name__", n.target)).split(".")[0]


def _graph_layers(gm: nn.Module, example: torch.Tensor) -> list[LayerCount]:
    """Per-op counts of an aten graph on ``example`` (conv / transposed conv / linear by the rules above)."""
    from torch.fx.passes.shape_prop import ShapeProp

    ShapeProp(gm).propagate(example)
    layers = []
    for n in gm.graph.nodes:
        op = _op(n) if n.op == "call_function" else ""
        if op not in _GRAPH_CONV | _GRAPH_TCONV | {"linear"}:
            continue
        out, w, x = (a.meta.get("tensor_meta") if hasattr(a, "meta") else None for a in (n, n.args[1], n.args[0]))
        if out is None or w is None or x is None:
            continue
        if op == "convolution" and len(n.args) > 6 and n.args[6]:  # transposed
            op = "conv_transpose"
        k = math.prod(w.shape[2:])
        if op in _GRAPH_CONV:
            macs = math.prod(out.shape[1:]) * w.shape[1] * k
        elif op == "linear":
            macs = math.prod(out.shape[1:]) * w.shape[1]
        else:
            macs = math.prod(x.shape[1:]) * w.shape[1] * k
        stack = n.meta.get("nn_module_stack") or {}
        path = str(list(stack.values())[-1][0]) if stack else n.name
        layers.append(LayerCount(path, f"aten.{op}", macs, math.prod(w.shape), 1, tuple(out.shape[1:])))
    return layers


def _graph_int8_bytes(gm: nn.Module) -> int:
    """int8 storage of an aten graph's parameters: conv/linear weights a byte each plus an int32 bias per
    output channel, norm parameters folded away, anything else a byte per value."""
    roles: dict[str, str] = {}
    for n in gm.graph.nodes:
        op = _op(n) if n.op == "call_function" else ""
        args = [a for a in n.args if getattr(a, "op", None) == "get_attr"]
        if op in _GRAPH_CONV | _GRAPH_TCONV | {"linear"} and len(n.args) > 1 and getattr(n.args[1], "op", None) == "get_attr":
            transposed = op in _GRAPH_TCONV or (op == "convolution" and len(n.args) > 6 and bool(n.args[6]))
            roles[n.args[1].target] = "weight_t" if transposed else "weight"  # [C_in, C_out/groups, k...]
            if len(n.args) > 2 and getattr(n.args[2], "op", None) == "get_attr":
                roles[n.args[2].target] = "bias"
        elif op in _GRAPH_NORM:
            for a in args:
                roles[a.target] = "norm"
    total = 0
    for name, p in gm.named_parameters():
        role = roles.get(name, "other")
        if role in ("weight", "weight_t"):
            total += p.numel() + 4 * p.shape[1 if role == "weight_t" else 0]
        elif role == "other":
            total += p.numel()
    return total


def _int8_bytes(module: nn.Module) -> int:
    if isinstance(module, _CONV + _TCONV + (nn.Linear,)):
        out_ch = module.out_features if isinstance(module, nn.Linear) else module.out_channels
        return module.weight.numel() + 4 * out_ch
    if isinstance(module, _NORM):
        return 0
    return sum(p.numel() for p in module.parameters(recurse=False))


def _layer_hook(stats: dict[str, LayerCount], name: str):
    """A forward hook adding one call of a leaf module (or conv/linear) to ``stats[name]``."""
    def fn(mod: nn.Module, args: tuple, out: object) -> None:
        inp = args[0] if args and isinstance(args[0], torch.Tensor) else None
        o = out if isinstance(out, torch.Tensor) else None
        macs = layer_macs(mod, inp, o) if inp is not None and o is not None else 0
        lc = stats.get(name)
        if lc is None:
            stats[name] = LayerCount(name, type(mod).__name__, macs,
                                     sum(p.numel() for p in mod.parameters(recurse=False)), 1,
                                     tuple(o.shape[1:]) if o is not None else ())
        else:
            lc.macs += macs
            lc.calls += 1
    return fn


def _graph_hook(stats: dict[str, LayerCount], prefix: str):
    """A forward hook adding the layers of an aten graph module (a torch.export program) to ``stats``."""
    def fn(mod: nn.Module, args: tuple, out: object) -> None:
        for lc in _graph_layers(mod, args[0]):
            key = f"{prefix}.{lc.name}" if prefix else lc.name
            if key in stats:
                stats[key].macs += lc.macs
                stats[key].calls += 1
            else:
                stats[key] = replace(lc, name=key)
    return fn


def _sizes(model: nn.Module, graphs: list[tuple[str, nn.Module]], inside_graph) -> tuple[int, int, list[str]]:
    """(distinct parameters, int8 bytes, modules whose parameters no rule counts)."""
    params = sum(p.numel() for p in model.parameters())  # parameters() already de-duplicates shared tensors
    int8 = sum(_graph_int8_bytes(g) for _, g in graphs)
    uncounted = []
    seen_mods: set[int] = set()
    for name, mod in model.named_modules():
        if id(mod) in seen_mods or inside_graph(name):
            continue
        seen_mods.add(id(mod))
        int8 += _int8_bytes(mod)
        own = sum(p.numel() for p in mod.parameters(recurse=False))
        if own and not isinstance(mod, _CONV + _TCONV + _NORM + (nn.Linear,)):
            uncounted.append(f"{name or type(mod).__name__} ({type(mod).__name__})")
    return params, int8, uncounted


def count(model: nn.Module, input_shape: Sequence[int] | None = None, *, example: torch.Tensor | None = None,
          ) -> Count:
    """Count MACs and parameters of ``model`` on one input of shape ``input_shape`` (no batch dim).

    ``example`` may be given instead (it must have batch 1).  The model is run once under
    ``torch.no_grad()`` in eval mode (its mode is restored); shared parameters are counted once.
    """
    if example is None:
        if input_shape is None:
            raise ValueError("give input_shape or example")
        example = torch.zeros(1, *[int(d) for d in input_shape])
    if example.shape[0] != 1:
        raise ValueError(f"MACs are counted for batch 1, got batch {example.shape[0]}")
    stats: dict[str, LayerCount] = {}
    graphs = [(name, mod) for name, mod in model.named_modules() if is_aten_graph(mod)]

    def inside_graph(name: str) -> bool:
        return any(g == "" or name == g or name.startswith(g + ".") for g, _ in graphs)

    hooks = [mod.register_forward_hook(_graph_hook(stats, name)) for name, mod in graphs]
    for name, mod in model.named_modules():  # each module once; a module called twice fires twice
        if not inside_graph(name) and (not any(True for _ in mod.children())
                                       or isinstance(mod, _CONV + _TCONV + (nn.Linear,))):
            hooks.append(mod.register_forward_hook(_layer_hook(stats, name or type(mod).__name__)))
    was_training = model.training
    model.eval()  # one example in eval mode: batch norm of a single sample is only defined on running stats
    try:
        with torch.no_grad():
            model(example)
    finally:
        model.train(was_training)
        for h in hooks:
            h.remove()
    params, int8, uncounted = _sizes(model, graphs, inside_graph)
    layers = list(stats.values())
    return Count(sum(lc.macs for lc in layers), params, int8, layers, uncounted)


def macs(model: nn.Module, input_shape: Sequence[int]) -> int:
    """Total MACs of one batch-1 forward pass (see :func:`count`)."""
    return count(model, input_shape).macs


def params(model: nn.Module) -> int:
    """Number of distinct parameter values (shared tensors once)."""
    return sum(p.numel() for p in model.parameters())
