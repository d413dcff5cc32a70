"""A task network saved as a program -- TorchScript (``torch.jit.save``) or ``torch.export`` (``.pt2``) -- so a
user who has only the deployed file, not the Python source, can still put tasknet-edge around it.

A program carries its weights, so it is a network trained already: it is measured, never pre-trained.
A ``torch.export`` program keeps the module path of every op (``nn_module_stack``), so it can be cut by
module path like the user's own ``nn.Module`` (:func:`tasknet_edge.split.cut.split_model`); a TorchScript
program cannot be cut and runs whole on the server (the codec then codes the input, as for MNIST).
TorchScript is deprecated since torch 2.11 (it still loads and trains here); prefer ``torch.export``.

Loading is explicit: only a file a recipe names is loaded, with ``torch.jit.load`` / ``torch.export.load``.
A ``torch.export`` archive is checked first (:mod:`tasknet_edge.models.program_archive`), since ``torch.export.load``
would unpickle, ``eval`` or ``exec`` parts of a crafted one.  Every problem is one :class:`UserError` naming
the file.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from tasknet_edge.errors import UserError, one_line

if TYPE_CHECKING:  # torch is imported by the functions that need it: reading a recipe file stays fast
    from torch import fx, nn

ProgramKind = Literal["torchscript", "export"]
SAVE_HINT = ("save one with torch.jit.save(torch.jit.script(model.eval()), 'net.pt') or torch.export.save("
             "torch.export.export(model.eval(), (x,), dynamic_shapes=({0: torch.export.Dim('batch')},)), 'net.pt2')")


def program_kind(path: Path, where: str) -> ProgramKind:
    """What a program file is, from its zip members (before torch reads it)."""
    if not path.is_file():
        raise UserError(f"{where}: [model] program file {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError) as e:
        raise UserError(one_line(f"{where}: [model] program {str(path)!r} is not a saved program (not a zip "
                                 f"archive: {e}); {SAVE_HINT}")) from None
    if any(n.endswith("/models/model.json") or n.endswith("/archive_format") for n in names):
        return "export"
    if any("/code/" in n for n in names) and any(n.endswith("/constants.pkl") for n in names):
        return "torchscript"
    raise UserError(f"{where}: [model] program {str(path)!r} is neither a TorchScript nor a torch.export archive "
                    f"(a state dict belongs in [model] weights, beside build); {SAVE_HINT}")


def load_program(path: Path, where: str) -> tuple[nn.Module, ProgramKind]:
    """The program as an eval-mode ``nn.Module`` taking one batch of inputs and returning one tensor."""
    import torch

    kind = program_kind(path, where)
    try:
        if kind == "torchscript":
            return torch.jit.load(str(path), map_location="cpu").eval(), kind
        from tasknet_edge.models.program_archive import check_export_archive

        check_export_archive(path, f"{where}: [model] program {str(path)!r}")
        ep = torch.export.load(str(path))
    except UserError:
        raise
    except Exception as e:  # a damaged archive fails in many ways
        raise UserError(one_line(f"{where}: [model] program {str(path)!r} ({kind}) does not load: "
                                 f"{type(e).__name__}: {e}", 300)) from None
    return exported_module(ep, f"{where}: [model] program {str(path)!r}"), kind


def exported_module(ep, what: str) -> fx.GraphModule:
    """An ExportedProgram as a plain fx.GraphModule: its aten graph with the parameters under their original
    module paths and every node's ``nn_module_stack`` kept (what a cut by module path reads), without the
    input guards, and returning the one output tensor."""
    from torch import fx

    gm = ep.module()
    for n in gm.graph.nodes:
        if n.op == "call_function" and _training_flag(n):
            raise UserError(f"{what} was exported in training mode ({n.target} uses batch statistics or "
                            f"dropout); export model.eval()")
    graph = fx.Graph()
    env: dict[fx.Node, fx.Node] = {}
    out = None
    for n in gm.graph.nodes:
        if n.op == "call_module" and str(n.target).startswith("_guards"):
            continue
        if n.op == "output":
            out = n.args[0]
            continue
        env[n] = graph.node_copy(n, lambda a: env[a])
    flat = out if isinstance(out, (tuple, list)) else (out,)
    if len(flat) != 1 or not isinstance(flat[0], fx.Node):
        raise UserError(f"{what} returns {len(flat)} outputs; a task network returns one tensor (its logits)")
    placeholders = [n for n in graph.nodes if n.op == "placeholder"]
    if len(placeholders) != 1:
        raise UserError(f"{what} takes {len(placeholders)} inputs; a task network takes one batch of inputs")
    graph.output(env[flat[0]])
    graph.eliminate_dead_code()
    module = fx.GraphModule(gm, graph, "ExportedTaskNet")
    return module.eval()


def _training_flag(n: fx.Node) -> bool:
    name = str(n.target)
    if "batch_norm" in name and "no_training" not in name:
        return len(n.args) > 5 and n.args[5] is True
    if "dropout" in name:
        return len(n.args) > 2 and n.args[2] is True
    return False


def _forward(model: nn.Module, b: int, input_shape: tuple[int, ...], what: str, hint: str):
    """The model's output on a batch of ``b`` zero inputs: one (batch, classes) tensor, or one line."""
    import torch

    try:
        with torch.no_grad():
            y = model(torch.zeros(b, *input_shape))
    except SystemExit as e:
        raise UserError(f"{what} called sys.exit({one_line(repr(e.code), 40)}) when run") from None
    except Exception as e:
        raise UserError(one_line(f"{what} does not run on a batch of {b} inputs of shape {input_shape}: "
                                 f"{type(e).__name__}: {e}{hint}", 300)) from None
    if not isinstance(y, torch.Tensor) or y.ndim != 2 or y.shape[0] != b:
        got = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
        raise UserError(f"{what} returns {got} for a batch of {b}; a classifier returns one tensor "
                        f"(batch, classes)")
    if not torch.isfinite(y).all():
        raise UserError(f"{what} returns NaN or infinite values for zero inputs; the network is broken")
    return y


def check_task_output(model: nn.Module, input_shape: tuple[int, ...], what: str) -> None:
    """A built network runs on the declared input shape and returns one (batch, classes) tensor (in eval
    mode, which is restored)."""
    was = model.training
    model.eval()
    try:
        _forward(model, 2, input_shape, what, " (check [data] input_shape against the network)")
    finally:
        model.train(was)


def check_batch_free(model: nn.Module, input_shape: tuple[int, ...], what: str) -> None:
    """A program traced for one batch size fails (or mixes samples) at another: try two sizes."""
    import torch

    hint = "; export it with a dynamic batch dimension (dynamic_shapes) for the declared input_shape"
    outs = [_forward(model, b, input_shape, what, hint) for b in (1, 3)]
    if not torch.allclose(outs[0][0], outs[1][0], atol=1e-4, rtol=1e-4):
        raise UserError(f"{what} gives a different answer for the same input in a batch of 3 than alone; it "
                        f"mixes samples (batch statistics?) -- export the model in eval mode")


def module_stack_cut(graph: fx.Graph, path: str) -> fx.Node:
    """The node whose value leaves module ``path`` in a flattened (torch.export) graph: the one node of that
    module used outside it."""
    def inside(n: fx.Node) -> bool:
        stack = n.meta.get("nn_module_stack") or {}
        return any(str(v[0]) == path or str(v[0]).startswith(path + ".") for v in stack.values())

    members = [n for n in graph.nodes if n.op in ("call_function", "call_method") and inside(n)]
    if not members:
        raise UserError(f"cannot cut at {path!r}: no op of the program runs in that module")
    member_set = set(members)
    leaving = [n for n in members if any(u not in member_set for u in n.users)]
    if len(leaving) != 1:
        raise UserError(f"cannot cut at {path!r}: {len(leaving)} values leave that module (it runs more than "
                        f"once, or returns several tensors); give a module that returns one tensor once")
    return leaving[0]


def has_module_stacks(model: nn.Module) -> bool:
    from torch import fx

    return isinstance(model, fx.GraphModule) and any("nn_module_stack" in n.meta for n in model.graph.nodes)
