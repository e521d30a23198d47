"""The trainer's configuration: every option of `train` declared once (core/options.py), read by the trainer, the
checkpoint loader, run.json and `train`'s command line.

TrainConfig is the network's options (ModelConfig), the loss's (LossConfig) and the run's own, flat, so run.json
and a checkpoint hold one object. No torch here: `simvodis-data train --help` builds its options from this module
at once, and model/checkpoint.py and model/train.py share it without importing each other.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar, Optional

from ..core.options import (NETWORK, RUN, TRAINING, all_at_least, at_least, between, device_name, names, numbers,
                            one_of, option, positive)

ENCODERS = ("torchvision", "maskrcnn-benchmark")
INPUT_NORMS = ("imagenet", "simvodis", "bgr255")


def _weights(value: str) -> str | None:
    return None if value.strip() else "must be coco, checkpoint or a state-dict file"


@dataclass
class DepthOutputs:
    """What the depth branch outputs and the loss reads back: the part ModelConfig and LossConfig share."""

    scales: int = option(1, "Loss scales: 1 (the paper) or 4 (ablation: disparity heads at 1/2, 1/4, 1/8 too).",
                         role=NETWORK, check=one_of(1, 4))
    min_depth: float = option(0.1, "Nearest depth the network can predict (metres, up to scale).", role=NETWORK,
                              check=at_least(1e-3))
    max_depth: float = option(100.0, "Farthest depth the network can predict (metres, up to scale).", role=NETWORK,
                              check=at_least(1e-2))

    def conflicts(self, name: Callable[[str], str]) -> list[str]:
        """Options wrong only together, each option named by `name` (core/options.py `problems`)."""
        if self.min_depth >= self.max_depth:
            return [f"{name('min_depth')} {self.min_depth:g} must be below {name('max_depth')} {self.max_depth:g}"]
        return []


@dataclass
class ModelConfig(DepthOutputs):
    """The network: one option each (core/options.py), read by `train`'s command line, run.json and checkpoints.
    NETWORK options change what the network computes from given weights; finetune_encoder only what trains."""

    backbone: str = option("resnet50", "resnet50 (the paper's Mask R-CNN R50-FPN) or resnet18 (only for fast tests: "
                                       "random weights, no COCO weights exist for it).",
                           role=NETWORK, check=one_of("resnet50", "resnet18"))
    pretrained: bool = option(True, "Random Mask R-CNN weights (tests, smoke runs).",
                              role=NETWORK)
    maskrcnn_weights: str = option("coco", "coco (torchvision's cache) or a state-dict file path (also one of "
                                           "`import-weights maskrcnn-benchmark`).", role=NETWORK, check=_weights)
    encoder: str = option("torchvision", "Mask R-CNN semantics: torchvision or maskrcnn-benchmark (default: what "
                                         "--maskrcnn-weights holds).",
                          role=NETWORK, check=one_of(*ENCODERS), follows="maskrcnn_weights")
    input_norm: str = option("imagenet", "Encoder input: imagenet (torchvision's weights), simvodis (the official "
                                         "trainer's; default for maskrcnn-benchmark's) or bgr255 (maskrcnn-benchmark's "
                                         "own).", role=NETWORK, check=one_of(*INPUT_NORMS), follows="encoder")
    finetune_encoder: bool = option(False, "Train the Mask R-CNN backbone too (SimVODIS freezes it).", role=TRAINING)
    encoder_norm: str = option("frozen", "frozen (Mask R-CNN's FrozenBatchNorm) or batch (trainable BatchNorm: for a "
                                         "backbone trained from random weights, with --no-pretrained "
                                         "--finetune-encoder).", role=NETWORK, check=one_of("frozen", "batch"))
    pose_kernels: tuple[int, int, int, int] = option(
        (7, 5, 5, 3), "Pose branch kernel sizes, by default those of SimVODIS's released code (the paper's "
                      "architecture table lists 7,5,3,7).", role=NETWORK, check=all_at_least(1), parse=numbers(int, 4))
    pose_level: str = option("p2", "FPN level of the pose branch: p2 (the paper) or p3 (4x fewer MACs).",
                             role=NETWORK, check=one_of("p2", "p3"))
    upsample: ClassVar[float] = 2.0  # encoder input scale (640x192 -> 1280x384): the architecture's, not an option


@dataclass
class LossConfig(DepthOutputs):
    """The loss's options (core/options.py): all TRAINING, they change how the network learns, never what a
    trained one computes. The switches are named for the ablation they turn on, as the command line's flags."""

    no_automask: bool = option(False, "Ablation: no auto-masking.", role=TRAINING)
    no_min_reprojection: bool = option(False, "Ablation: average the two sources' errors, not their minimum.",
                                       role=TRAINING)
    no_ssim: bool = option(False, "Ablation: L1 only.", role=TRAINING)
    ssim_weight: float = option(0.85, "Weight of (1 - SSIM) / 2 in the photometric error (L1 has the rest).",
                                role=TRAINING, check=between(0.0, 1.0))
    smoothness_weight: float = option(1e-3, "Weight of the edge-aware disparity smoothness.", role=TRAINING,
                                      check=at_least(0.0))


@dataclass
class TrainConfig(ModelConfig, LossConfig):
    run_dir: str = option("", "Run folder: checkpoints, metrics.jsonl, epoch PNGs.", cli=False)  # --out, --resume
    epochs: int = option(25, "Epochs (the paper's 25; 0 saves the initialised network).", role=TRAINING,
                        check=at_least(0))
    batch_size: int = option(4, "Triplets per step and process.", role=TRAINING, check=at_least(1))
    lr: float = option(2e-5, "Adam learning rate (StepLR: times --lr-gamma every --lr-step epochs).",
                       role=TRAINING, check=positive)
    lr_step: int = option(15, "Epochs between learning-rate steps (the paper: 15).", role=TRAINING,
                          check=at_least(1))
    lr_gamma: float = option(0.1, "Factor of each learning-rate step.", role=TRAINING, check=between(0.0, 1.0))
    seed: int = option(0, "Seed of the stream order, augmentation and initialisation.", role=TRAINING,
                       check=at_least(0))
    amp: bool = option(True, "No bf16 autocast (it is used on CUDA only).", role=TRAINING)
    init: Optional[str] = option(None, "Fine-tune: start from this checkpoint's weights and network (a run's, or an "
                                       "imported release: `import-weights`).", role=TRAINING)
    max_steps: Optional[int] = option(None, "Stop (and checkpoint) after this many steps (short runs); 0 saves the "
                                            "initialised network (an untrained baseline with the run's seed).",
                                      role=RUN, check=at_least(0))
    checkpoint_every: Optional[int] = option(None, "Also checkpoint every N steps (default: epoch ends only).",
                                             role=RUN, check=at_least(1))
    log_every: int = option(10, "Log every N steps to metrics.jsonl (the last step of each epoch always).",
                            role=RUN, check=at_least(1))
    device: str = option("auto", "auto (CUDA when present) | cpu | cuda | cuda:N.", role=RUN, check=device_name)
    keep_epoch_checkpoints: bool = option(True, "Keep only checkpoints/last.pt, not one checkpoint per epoch.",
                                          role=RUN, flag="--no-epoch-checkpoints")
    val_batches: int = option(8, "Validation batches per epoch (at most).", role=RUN, check=at_least(0))
    val_images: int = option(4, "Depth maps in each epoch's PNG.", role=RUN, check=at_least(0))
    progress: bool = option(True, "No progress bar.", role=RUN, flag="--quiet")
    # The trainable BatchNorms' running statistics (training only: an imported network computes the same). Before
    # each checkpoint and validation they are recomputed over norm_batches training batches at the current weights;
    # between, they follow the weights with bn_momentum. The official decoder's 0.01 alone left a short run
    # evaluating on statistics ~100 steps older than its weights (benchmarks/RESULTS.md, Learning, round 4).
    norm_batches: int = option(4, "Training batches over which the trainable BatchNorms' running statistics are "
                                  "recomputed at the current weights before each checkpoint and validation (0: "
                                  "not).", role=TRAINING, check=at_least(0))
    bn_momentum: float = option(0.1, "Momentum of the trainable BatchNorms' running statistics between those "
                                     "recomputations (the official decoder's: 0.01).", role=TRAINING,
                                check=between(1e-4, 1.0))
    # set by the command, not an option: a fresh run starts over only where it has no checkpoint yet
    resume: bool = True

    def model_config(self) -> ModelConfig:
        return ModelConfig(**{name: getattr(self, name) for name in names(ModelConfig)})

    def loss_config(self) -> LossConfig:
        return LossConfig(**{name: getattr(self, name) for name in names(LossConfig)})


# The checkpoint's model fields: what rebuilds the network. NETWORK_FIELDS, the part that changes what it computes,
# is what `train --init` takes from its checkpoint and what a run's checkpoints must agree with run.json on.
MODEL_FIELDS = names(ModelConfig)
NETWORK_FIELDS = names(ModelConfig, NETWORK)
