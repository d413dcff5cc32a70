"""The recipe interface: what every experiment domain provides to the training core."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasknet_edge.data.splits import Splits
from tasknet_edge.store.artifacts import sha256_file

if TYPE_CHECKING:
    from torch import nn


class Recipe:
    """A domain: data, task model, cut points, default codec, metric.  Subclasses set the attributes.

    Built-in recipes subclass this in the package; a user's recipe is a TOML file or a Python file (see
    :mod:`tasknet_edge.recipes.user`) or an installed plugin, and works in every command the same way."""

    name: str = ""
    summary: str = ""
    source: str = "built-in"  # "built-in", "plugin <distribution>", "file <path>"
    weights_file: Path | None = None  # a network trained already: measured, never pre-trained
    program_file: Path | None = None  # a saved program (its own weights): then weights_file is this file
    # Weights this project's own ``tasknet pretrain`` made on the default data, shipped beside the recipe with
    # their record (``<name>.json``: command, hashes, accuracies, versions), so the demo needs no pre-training.
    shipped_weights: Path | None = None
    any_module_path: bool = False  # a cut may be any module path of the model, not only a listed one
    task: str = "classification"  # or "regression"
    # Inputs of the server's suffix that the server has itself (a planner's current and goal): they bypass
    # the codec and never reach the robot's model.
    side_inputs: tuple[str, ...] = ()
    num_classes: int = 0
    input_shape: tuple[int, ...] = ()  # (C, H, W) of one input
    codec_kwargs: dict[str, Any] = {}  # passed to tasknet_edge.codec.codec.Codec
    pretrain_kwargs: dict[str, Any] = {}  # epochs, lr, batch_size, ... for task_models.pretrain
    expected_accuracy: float | None = None  # what pre-training reaches on the default data (a note, not a gate)
    train_defaults: dict[str, Any] = {}  # TrainOptions fields this domain trains best with (epochs, ...)

    @property
    def ref(self) -> str:
        """What finds this recipe again (worker processes, run manifests): its name, or its file's path."""
        return getattr(self, "_ref", None) or self.name

    @property
    def display_name(self) -> str:
        return getattr(self, "_display_name", None) or self.name

    def architecture_id(self) -> str:
        """Identifies the task architecture (part of a stored task model's key)."""
        return f"{type(self).__module__}.{type(self).__qualname__}"

    def weights_sha256(self) -> str | None:
        if self.weights_file is None:
            return None
        return sha256_file(self.weights_file)

    def describe(self, resolve: bool = True) -> dict[str, Any]:
        """The configuration, for ``tasknet recipes show``; ``resolve``: cuts found by building the network
        (a user's recipe names code, which runs only when asked)."""
        return {"name": self.name, "display_name": self.display_name, "source": self.source, "ref": self.ref,
                "summary": self.summary, "task": self.task, "side_inputs": list(self.side_inputs),
                "num_classes": self.num_classes,
                "input_shape": list(self.input_shape), "cuts": self.cuts() if resolve else self.declared_cuts(),
                "weights": str(self.weights_file)
                if self.weights_file else None, "pretrain": dict(self.pretrain_kwargs),
                "train_defaults": dict(self.train_defaults), "codec": dict(self.codec_kwargs),
                "default_zs": list(getattr(self, "default_zs", ()) or ()), "default_lam": getattr(self, "default_lam", None)}

    def load_data(self, data_dir: str | Path | None = None) -> Splits:
        raise NotImplementedError

    def build_task_model(self, image_size: int | None = None) -> nn.Module:
        """The untrained task architecture (weights come from ``tasknet pretrain``)."""
        raise NotImplementedError

    def init_pretraining(self, model: nn.Module) -> dict[str, Any]:
        """Prepare the untrained ``model`` for ``tasknet pretrain`` (load shipped weights, freeze layers that
        fine-tuning keeps) and say what was done, for the task model's record.  Default: random weights."""
        return {"init": "random"}

    def declared_cuts(self) -> list[str] | str:
        """The cuts as the recipe states them, without building anything."""
        return self.cuts()

    def cuts(self, model: nn.Module | None = None) -> list[str]:
        """Named cut points (robot prefix / server suffix boundaries); empty when the recipe is not split."""
        return []
