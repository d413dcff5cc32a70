"""What a dry forward pass tells about a task network before anything is trained or stored: the width of
its output, checked against the classes the recipe has."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tasknet_edge.errors import UserError, one_line


@torch.no_grad()
def output_width(model: nn.Module, input_shape: Sequence[int], where: str) -> int:
    """The number of values ``model`` returns for one input of ``input_shape`` (a zero input, eval mode)."""
    was_training = model.training
    model.eval()
    try:
        out = model(torch.zeros(1, *(int(d) for d in input_shape)))
    except Exception as e:  # the user's network and this input shape are the user's to reconcile
        raise UserError(one_line(f"{where}: the network does not take one input of shape {tuple(input_shape)}: "
                                 f"{type(e).__name__}: {e}")) from None
    finally:
        model.train(was_training)
    if not isinstance(out, torch.Tensor):
        raise UserError(f"{where}: the network returns a {type(out).__name__}, not a tensor of class scores "
                        f"(N, classes); return the logits alone")
    if out.ndim != 2 or out.shape[0] != 1:
        raise UserError(f"{where}: the network returns shape {tuple(out.shape)} for one input; a classifier "
                        f"returns (N, classes)")
    return int(out.shape[1])


def check_output_width(model: nn.Module, recipe, where: str) -> int:
    """Refuse a classifier whose output width is not the recipe's number of classes (one line, both numbers)."""
    width = output_width(model, recipe.input_shape, where)
    if recipe.task == "classification" and width != recipe.num_classes:
        source = getattr(recipe, "classes_from", "the recipe")
        raise UserError(f"{where}: the network outputs {width} class scores but the data has {recipe.num_classes} "
                        f"classes ({source}); they must be equal")
    return width
