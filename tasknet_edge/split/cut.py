"""Cutting a task network into a robot prefix and a server suffix (the paper's split mode, Sec. IV-B).

Three ways to name a cut, tried in this order:

* **EfficientNet** (``efficientnet_pytorch``): the paper's block names ``1a, 2a, 2b, ..., 6d, 7a``
  (also accepted as Keras-style ``block5c`` / ``block5c_add``).  A cut after block *b* means the robot
  runs the stem and every block up to and including *b*; the server runs the rest and the head.
* **nn.Sequential**: the name of a top-level child; the robot runs children up to and including it.
* **Any other model**: a module path such as ``layer3.1``.  The model is traced with ``torch.fx`` (that
  module kept as one call) and the graph is cut at its output, which must be the *only* value that
  crosses from the robot's half to the server's: a skip connection around the cut is refused.
  A ``torch.export`` program (:mod:`tasknet_edge.models.programs`) is cut the same way, its graph read as saved
  and the module found from each op's ``nn_module_stack``; a TorchScript program cannot be cut.

The halves share their modules (and so their weights) with the original model, so loading weights into
the model before or after splitting are the same thing; they come back frozen (eval mode, no gradients),
as Algorithm 1 clamps the task net.  :meth:`Split.unfreeze` undoes that for the end-to-end baseline.
"""

from __future__ import annotations

import math
import re
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from tasknet_edge.errors import UserError
from tasknet_edge.models.programs import has_module_stacks, module_stack_cut

# ---------------------------------------------------------------------------------------------- names


def _is_efficientnet(model: nn.Module) -> bool:
    """Duck-typed check, so that importing efficientnet_pytorch is never needed to split other models."""
    return all(hasattr(model, a) for a in ("_conv_stem", "_bn0", "_blocks", "_blocks_args", "_global_params",
                                           "_conv_head", "_bn1", "_swish"))


def efficientnet_block_names(model: nn.Module) -> list[str]:
    """The paper's block names (``1a``, ``2a``, ``2b``, ...), one per entry of ``model._blocks``.

    Stage *s* repeats its block ``round_repeats(num_repeat)`` times (B0: 1, 2, 2, 3, 3, 4, 1), lettered
    a, b, c, ... -- the same names Keras gives (``block5c_add``), so B1..B7 get their own names too.
    """
    from efficientnet_pytorch.utils import round_repeats

    names: list[str] = []
    for stage, args in enumerate(model._blocks_args, start=1):
        n = round_repeats(args.num_repeat, model._global_params)
        names += [f"{stage}{chr(ord('a') + j)}" for j in range(n)]
    if len(names) != len(model._blocks):
        raise UserError(f"cannot name the blocks of this EfficientNet ({len(model._blocks)} blocks, "
                        f"{len(names)} names from its block arguments); give a module path such as '_blocks.10'")
    return names


def canonical_cut(cut: str) -> str:
    """Accept Keras-style EfficientNet names: ``block5c`` and ``block5c_add`` both mean ``5c``."""
    m = re.fullmatch(r"block(\d+[a-z])(_add)?", cut.strip())
    return m.group(1) if m else cut.strip()


def is_splittable(model: nn.Module) -> bool:
    """True when :func:`list_cuts` can enumerate named cut points (EfficientNet or nn.Sequential)."""
    return _is_efficientnet(model) or (isinstance(model, nn.Sequential) and len(model) >= 2)


def list_cuts(model: nn.Module) -> list[str]:
    """The named cut points of ``model``, robot-to-server order.

    For a Sequential the last child is not a cut (the server would have nothing to run).  A model whose
    blocks cannot be enumerated raises a UserError that asks for a module path instead.
    """
    if _is_efficientnet(model):
        return efficientnet_block_names(model)
    if isinstance(model, nn.Sequential):
        names = [n for n, _ in model.named_children()]
        if len(names) < 2:
            raise UserError(f"this nn.Sequential has {len(names)} child(ren); a cut needs at least two")
        return names[:-1]
    top = ", ".join(n for n, _ in model.named_children()) or "none"
    raise UserError(f"cannot enumerate the blocks of {type(model).__name__} (it is neither an EfficientNet nor an "
                    f"nn.Sequential); give a module path such as 'layer3.1' (its top-level modules: {top})")


# ---------------------------------------------------------------------------------------------- split


@dataclass
class Split:
    """A model cut in two: ``suffix(prefix(x)) == model(x)``.  ``feature_shape`` is (C, H, W) at the cut."""

    prefix: nn.Module
    suffix: nn.Module
    cut: str
    feature_shape: tuple[int, ...]
    input_shape: tuple[int, ...]
    kind: str  # "efficientnet", "sequential" or "fx"

    def unfreeze(self) -> Split:
        """Train mode and gradients back on both halves (the end-to-end baseline trains the task net too)."""
        for m in (self.prefix, self.suffix):
            m.train()
            m.requires_grad_(True)
        return self


class EfficientNetPrefix(nn.Module):
    """Stem + blocks ``[0, k]`` of an efficientnet_pytorch model, with the model's drop-connect schedule.

    A model's input normalisation module (``_normalize``, EfficientNet-Lite's) comes first, so the robot
    side takes the same inputs as the whole model; its activation (``_swish``: Swish for B0, ReLU6 for
    Lite) is the model's own."""

    def __init__(self, model: nn.Module, k: int):
        super().__init__()
        n = len(model._blocks)
        rate = model._global_params.drop_connect_rate or 0.0
        norm = getattr(model, "_normalize", None)
        self._normalize = norm if isinstance(norm, nn.Module) else nn.Identity()
        self._conv_stem, self._bn0, self._swish = model._conv_stem, model._bn0, model._swish
        self._blocks = nn.ModuleList(model._blocks[: k + 1])
        self.rates = [rate * i / n for i in range(k + 1)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self._swish(self._bn0(self._conv_stem(self._normalize(x))))
        for block, r in zip(self._blocks, self.rates, strict=True):
            x = block(x, drop_connect_rate=r or None)
        return x


class EfficientNetSuffix(nn.Module):
    """Blocks ``(k, end)``, head convolution, pooling and classifier, exactly as ``EfficientNet.forward``."""

    def __init__(self, model: nn.Module, k: int):
        super().__init__()
        n = len(model._blocks)
        rate = model._global_params.drop_connect_rate or 0.0
        self._blocks = nn.ModuleList(model._blocks[k + 1:])
        self.rates = [rate * i / n for i in range(k + 1, n)]
        self._conv_head, self._bn1, self._swish = model._conv_head, model._bn1, model._swish
        self._avg_pooling = model._avg_pooling
        self.include_top = bool(model._global_params.include_top)
        if self.include_top:
            self._dropout, self._fc = model._dropout, model._fc

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block, r in zip(self._blocks, self.rates, strict=True):
            x = block(x, drop_connect_rate=r or None)
        x = self._avg_pooling(self._swish(self._bn1(self._conv_head(x))))
        if self.include_top:
            x = self._fc(self._dropout(x.flatten(start_dim=1)))
        return x


def _freeze(m: nn.Module) -> nn.Module:
    m.eval()
    m.requires_grad_(False)
    return m


def _has_module(model: nn.Module, path: str) -> bool:
    try:
        model.get_submodule(path)
        return True
    except AttributeError:
        return False


def _last_child(model: nn.Module) -> str | None:
    names = [n for n, _ in model.named_children()]
    return names[-1] if names else None


def split_model(model: nn.Module, cut: str, input_shape: Sequence[int]) -> Split:
    """Cut ``model`` after ``cut`` (a named cut from :func:`list_cuts`, or a module path).

    ``input_shape`` is one input without the batch dimension, e.g. (3, 224, 224); a dummy batch of one
    finds the feature shape.  An unknown cut raises a UserError listing the valid ones.
    """
    input_shape = tuple(int(d) for d in input_shape)
    if not input_shape or any(d <= 0 for d in input_shape):
        raise UserError(f"input shape {input_shape} is not valid; give positive sizes such as (3, 224, 224)")
    cut = canonical_cut(str(cut))
    named = list_cuts(model) if is_splittable(model) else None
    if named is not None and cut in named:
        if _is_efficientnet(model):
            k = named.index(cut)
            prefix, suffix, kind = EfficientNetPrefix(model, k), EfficientNetSuffix(model, k), "efficientnet"
        else:
            children = list(model.named_children())
            k = [n for n, _ in children].index(cut)
            prefix = nn.Sequential(OrderedDict(children[: k + 1]))
            suffix = nn.Sequential(OrderedDict(children[k + 1:]))
            kind = "sequential"
    elif isinstance(model, torch.jit.ScriptModule):
        raise UserError(f"a TorchScript program cannot be cut (at {cut!r}): it runs whole on the server; to cut it "
                        f"by module path, save the model with torch.export instead")
    elif cut and (has_module_stacks(model) or _has_module(model, cut)) and not (
            isinstance(model, nn.Sequential) and cut == _last_child(model)):
        prefix, suffix = _fx_split(model, cut)
        kind = "fx"
    else:
        if named is not None:
            raise UserError(f"unknown cut {cut!r} for {type(model).__name__}; valid: {', '.join(named)} "
                            f"(or a module path of the model)")
        top = ", ".join(n for n, _ in model.named_children()) or "none"
        raise UserError(f"{type(model).__name__} has no module {cut!r}; give a module path such as 'layer3.1' "
                        f"(top-level modules: {top})")
    _freeze(prefix)
    _freeze(suffix)
    with torch.no_grad():
        feats = prefix(torch.zeros(1, *input_shape))
    if not isinstance(feats, torch.Tensor):
        raise UserError(f"the output at cut {cut!r} is a {type(feats).__name__}, not one tensor; choose a cut "
                        f"where a single feature map crosses")
    return Split(prefix, suffix, cut, tuple(int(d) for d in feats.shape[1:]), input_shape, kind)


class _CutTracer(torch.fx.Tracer):
    """The default tracer, except that the module at the cut stays one ``call_module`` node."""

    def __init__(self, leaf: str):
        super().__init__()
        self.leaf = leaf

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        return qualname == self.leaf or super().is_leaf_module(m, qualname)


def _fx_split(model: nn.Module, path: str) -> tuple[nn.Module, nn.Module]:
    """Cut the fx graph of ``model`` at the output of module ``path`` (see the module docstring)."""
    from torch import fx

    graph = _fx_graph(model, path)
    cut = _cut_node(model, graph, path)
    prefix_nodes = _ancestors(cut)
    output = next(n for n in graph.nodes if n.op == "output")
    if output.args[0] is cut:
        raise UserError(f"cannot cut at {path!r}: its output is the model's output, so the server would have "
                        f"nothing to run; cut at an earlier module")
    suffix_nodes = [n for n in graph.nodes if n not in prefix_nodes and n.op not in ("placeholder", "output")]
    _check_single_tensor_boundary(path, cut, prefix_nodes, [*suffix_nodes, output], output)

    g1 = fx.Graph()
    env1: dict[fx.Node, fx.Node] = {}
    for n in graph.nodes:
        if n in prefix_nodes:
            env1[n] = g1.node_copy(n, lambda a: env1[a])
    g1.output(env1[cut])

    g2 = fx.Graph()
    env2: dict[fx.Node, fx.Node] = {cut: g2.placeholder("features")}
    suffix_set = set(suffix_nodes)
    for n in graph.nodes:
        shared_attr = n.op == "get_attr" and n in prefix_nodes and any(u in suffix_set for u in n.users)
        if n in suffix_set or shared_attr:
            env2[n] = g2.node_copy(n, lambda a: env2[a])
    g2.output(fx.map_arg(output.args[0], lambda a: env2[a]))
    g1.lint()
    g2.lint()
    return fx.GraphModule(model, g1, "Prefix"), fx.GraphModule(model, g2, "Suffix")


def _fx_graph(model: nn.Module, path: str) -> torch.fx.Graph:
    """The graph to cut: a torch.export program's own (flat aten ops, module paths in node metadata), else
    ``model`` traced by torch.fx with ``path`` kept as one call."""
    if has_module_stacks(model):
        graph = model.graph
    else:
        try:
            graph = _CutTracer(path).trace(model)
        except Exception as e:  # TraceError, TypeError from data-dependent control flow, ...
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise UserError(f"cannot trace {type(model).__name__} with torch.fx to cut it at {path!r} "
                            f"({type(e).__name__}: {first}); data-dependent Python control flow cannot be split "
                            f"by module path -- wrap the model's blocks in an nn.Sequential instead, or save "
                            f"it with torch.export") from None
    placeholders = [n for n in graph.nodes if n.op == "placeholder"]
    if len(placeholders) != 1:
        raise UserError(f"{type(model).__name__}.forward takes {len(placeholders)} inputs; a split needs exactly one")
    return graph


def _cut_node(model: nn.Module, graph: torch.fx.Graph, path: str) -> torch.fx.Node:
    """The node whose output is module ``path``'s: it must run exactly once."""
    if has_module_stacks(model):
        return module_stack_cut(graph, path)
    calls = [n for n in graph.nodes if n.op == "call_module" and n.target == path]
    if len(calls) != 1:
        why = "is never called in forward()" if not calls else f"is called {len(calls)} times in forward()"
        raise UserError(f"cannot cut at {path!r}: that module {why}; give a module that runs exactly once")
    return calls[0]


def _ancestors(node: torch.fx.Node) -> set[torch.fx.Node]:
    """``node`` and every node it depends on: the prefix."""
    seen: set[torch.fx.Node] = set()
    stack = [node]
    while stack:
        n = stack.pop()
        if n not in seen:
            seen.add(n)
            stack.extend(n.all_input_nodes)
    return seen


def _check_single_tensor_boundary(path: str, cut: torch.fx.Node, prefix_nodes: set[torch.fx.Node],
                                  after: list[torch.fx.Node], output: torch.fx.Node) -> None:
    """Nothing after the cut may read a prefix value other than the cut itself (or a shared parameter)."""
    for n in after:
        for a in n.all_input_nodes:
            if a is cut or a.op == "get_attr" or (a not in prefix_nodes and a.op != "placeholder"):
                continue
            user = "the model output" if n is output else f"{n.op} {n.target}"
            raise UserError(f"cannot cut at {path!r}: it is not a single-tensor boundary -- {user} after the cut "
                            f"also uses {a.name!r} from before it (e.g. a skip connection); cut at the output of "
                            f"the enclosing block instead")


# ---------------------------------------------------------------------------------------------- codec sizing


def feature_codec_kwargs(feature_shape: Sequence[int], z: int, *, min_side: int = 4, max_channels: int = 128,
                         ) -> dict:
    """``channels`` and ``hidden`` for a :class:`~tasknet_edge.codec.codec.Codec` around a (C, H, W) feature map.

    Stride-2 3x3 convolutions halve the map while it is larger than ``min_side`` x ``min_side`` (at least
    one, so the decoder ends in a transposed convolution and can produce negative features -- its
    Linear-only path ends in a ReLU), then Linear layers go to Z: the authors' HiRISE bottleneck
    (stride-2 convs, Dense(Z)).  Widths start near C (8-aligned, 16..64) and double, capped at
    ``max_channels``, so the robot's extra MACs stay small next to the prefix.
    """
    shape = tuple(int(d) for d in feature_shape)
    if len(shape) != 3 or any(d <= 0 for d in shape):
        raise UserError(f"the codec needs a (C, H, W) feature map at the cut, got shape {shape}; "
                        f"cut where the network still has a spatial feature map")
    c, h, w = shape
    size = c * h * w
    if not 1 <= int(z) <= size:
        raise UserError(f"Z={z} is not valid for a {c}x{h}x{w} feature map: Z must be in 1..{size} "
                        f"(its element count), or there is nothing to compress")
    ch = min(64, max(16, 8 * round(c / 8)))
    channels: list[int] = []
    while True:
        channels.append(ch)
        h, w = math.ceil(h / 2), math.ceil(w / 2)
        ch = min(max_channels, ch * 2)
        if max(h, w) <= min_side:
            break
    return {"channels": tuple(channels), "hidden": max(128, 2 * int(z))}
