"""Terrain: the paper's HiRISE experiment (Section IV-B) on SYNTHETIC Mars-like terrain.

No HiRISE images ship here, so by default the data come from :mod:`tasknet_edge.data.terrain`, a
physics-inspired generator of the 8 HiRISE v3 landmark classes (clearly synthetic, see its
docstring).  A user who has the real set (Zenodo 2538136) passes ``--data-dir`` and gets it
through :mod:`tasknet_edge.data.hirise` instead, resized to the same 64 x 64.

Two task nets, one recipe each (the stored task model is per recipe name):

* ``terrain``: EfficientNet-Lite0 (:mod:`tasknet_edge.models.backbones`), initialised from its ImageNet weights
  (the paper's f started from ImageNet too) and fine-tuned; the Edge TPU's own variant (ReLU6, no
  squeeze-excitation).  Its (x - 127) / 128 normalisation is a module inside the model, so inputs stay
  [0, 1] and the robot prefix carries it.
* ``terrain-b0``: EfficientNet-B0 (``efficientnet_pytorch``) trained from scratch, inputs [0, 1] with no
  normalisation.

Either way ``build_task_model`` returns the ``EfficientNet`` object itself, *not* a wrapper, so
:mod:`tasknet_edge.split` cuts it by the paper's block names (grayscale replicated to 3 channels).
"""

from __future__ import annotations

from pathlib import Path

from tasknet_edge.data import terrain
from tasknet_edge.data.splits import ArraySplit, Splits
from tasknet_edge.data.terrain import CLASSES, synthetic_arrays, to_input
from tasknet_edge.recipes.base import Recipe

# The paper's EfficientNet-B0 block names (Keras block1a ... block7a), one per entry of model._blocks; Lite0
# has the same 16 blocks.
EFFNET_B0_BLOCKS: tuple[str, ...] = ("1a", "2a", "2b", "3a", "3b", "4a", "4b", "4c", "5a", "5b", "5c", "6a", "6b",
                                     "6c", "6d", "7a")

class TerrainRecipe(Recipe):
    """Synthetic terrain with an ImageNet-initialised EfficientNet-Lite0, fine-tuned (the default task net)."""

    name = "terrain"
    summary = ("SYNTHETIC Mars-like terrain (physics-inspired generator), HiRISE v3 classes, EfficientNet-Lite0 "
               "from ImageNet weights, fine-tuned; --data-dir for the real HiRISE v3 set")
    task = "classification"
    num_classes = 8
    image_size = 64
    input_shape = (3, 64, 64)
    codec_kwargs = {"channels": (32, 64, 64), "hidden": 256, "out_activation": "sigmoid"}
    # Fine-tuning from ImageNet (keys of tasknet_edge.models.store.fit_classifier, AdamW, one-cycle cosine).
    # The stem and blocks 1a..2b keep ImageNet's filters (no backward through the 32x32 and 16x16 maps, the
    # costliest on a CPU); lr 1e-3, a tenth of a from-scratch run's.
    pretrain_kwargs = {"epochs": 6, "lr": 1e-3, "batch_size": 64, "weight_decay": 0.01, "label_smoothing": 0.1,
                       "augment": "fliprot"}
    frozen_blocks = 3  # stem + 1a, 2a, 2b
    expected_accuracy = 0.90
    classes = CLASSES
    default_zs = (8, 16, 32, 64, 128)  # the paper's terrain sweep
    # Reconstruction at a cut is the squared error summed over a C x H x W feature map (1,792 values at 5c, of
    # order 1 each), so lambda must be small for the task loss to matter (1e-4 measured at 5c, Z = 16).
    default_lam = 1e-4
    # T = 4 soft targets pass on which terrain classes f finds alike; the feature-MSE fit (task-agnostic)
    # converges slowly, so it gets its own epochs; flipped views keep codecs at early cuts from overfitting
    # the 6,400 training images (epochs count passes over the 4x split).  Figures: docs/figures/.
    train_defaults = {"epochs": 5, "baseline_epochs": 20, "temperature": 4.0, "warmup_steps": 0,
                      "augment": "flips"}

    def load_data(self, data_dir: str | Path | None = None) -> Splits:
        """Synthetic splits (disjoint seed ranges), or the real HiRISE v3 set from ``data_dir``."""
        if data_dir:
            from tasknet_edge.data.hirise import load_hirise

            return load_hirise(data_dir, size=self.image_size)
        arrays = synthetic_arrays(self.image_size)
        splits = {s: ArraySplit(to_input(x), y) for s, (x, y) in arrays.items()}
        return Splits(
            train=splits["train"], valid=splits["valid"], test=splits["test"],
            source=f"synthetic Mars-like terrain (tasknet_edge.data.terrain v{terrain.GENERATOR_VERSION}), "
                   f"HiRISE v3 classes",
            sha256=terrain.config_hash(self.image_size),
            name="synthetic terrain",
            info={"synthetic": True, "classes": list(terrain.CLASSES), "generator": terrain.config(self.image_size),
                  "seeds": {s: [terrain.SPLIT_SEEDS[s], terrain.SPLIT_SEEDS[s] + n] for s, n in terrain.SPLIT_SIZES.items()}},
        )

    def build_task_model(self, image_size: int | None = None):
        """EfficientNet-Lite0 with an 8-class head and static 'same' padding for ``image_size``; untrained
        (the ImageNet start comes from :meth:`init_pretraining`, the fine-tuned weights from the store).

        Batch-norm momentum 0.1 (the library's 0.01 suits ImageNet-length runs, not a few hundred steps)."""
        from tasknet_edge.models.backbones import efficientnet_lite0

        return efficientnet_lite0(self.num_classes, int(image_size or self.image_size), batch_norm_momentum=0.9)

    def init_pretraining(self, model) -> dict:
        """ImageNet weights (all but the classifier) and the frozen front of fine-tuning."""
        from tasknet_edge.models.backbones import freeze_front, load_lite0_imagenet

        info = load_lite0_imagenet(model)
        return {"init": info, "frozen_blocks": self.frozen_blocks,
                "frozen_params": freeze_front(model, self.frozen_blocks)}

    def cuts(self, model=None) -> list[str]:
        """The 16 block names 1a ... 7a: cut after that block (Keras ``block<name>_add``)."""
        return list(EFFNET_B0_BLOCKS)


class TerrainB0Recipe(TerrainRecipe):
    """Synthetic terrain with EfficientNet-B0 trained from scratch (no B0 weights ship offline)."""

    name = "terrain-b0"
    summary = ("SYNTHETIC Mars-like terrain, HiRISE v3 classes, EfficientNet-B0 trained from scratch; "
               "--data-dir for the real HiRISE v3 set")
    # 16 epochs: the validation accuracy of 10 stayed too close to the 0.90 target.
    pretrain_kwargs = {"epochs": 16, "lr": 3e-3, "batch_size": 64, "weight_decay": 0.05, "label_smoothing": 0.1,
                       "augment": "fliprot"}

    def build_task_model(self, image_size: int | None = None):
        """EfficientNet-B0 from scratch: 8 classes, static 'same' padding for ``image_size``, plain Swish;
        inputs float [0, 1], no normalisation layer.  Batch-norm momentum 0.1, as for Lite0."""
        from efficientnet_pytorch import EfficientNet

        model = EfficientNet.from_name("efficientnet-b0", num_classes=self.num_classes,
                                       image_size=int(image_size or self.image_size), batch_norm_momentum=0.9)
        model.set_swish(memory_efficient=False)  # the memory-efficient Swish is a custom autograd op: no export
        return model

    def init_pretraining(self, model) -> dict:
        """From scratch: the seed's random initial weights, nothing frozen."""
        return {"init": "random"}


RECIPE = TerrainRecipe()
RECIPE_B0 = TerrainB0Recipe()
