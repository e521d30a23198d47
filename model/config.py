"""The trainer's configuration: one dataclass, read by the trainer, the checkpoint loader and `train`'s options.

Its own module so that model/checkpoint.py (which reads a run's configuration back) and model/train.py (which
loads checkpoints) need not import each other.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .losses import LossConfig
from .network import ModelConfig


@dataclass
class TrainConfig:
    run_dir: str
    epochs: int = 25
    batch_size: int = 4                 # per process; the caller's loader must use it
    lr: float = 2e-5
    lr_step: int = 15                   # StepLR step size (epochs)
    lr_gamma: float = 0.1
    max_steps: Optional[int] = None     # stop (and checkpoint) after this many optimiser steps
    checkpoint_every: Optional[int] = None  # also save last.pt every this many steps
    seed: int = 0
    device: str = "auto"                # auto (cuda if available) | cpu | cuda | cuda:N
    amp: bool = True                    # bf16 autocast, CUDA only
    log_every: int = 10
    resume: bool = True                 # continue from the newest loadable checkpoint if present
    keep_epoch_checkpoints: bool = True
    val_batches: int = 8                # validation batches per epoch (at most)
    val_images: int = 4                 # depth maps in each epoch's PNG
    progress: bool = True
    # network
    backbone: str = "resnet50"
    pretrained: bool = True
    maskrcnn_weights: str = "coco"
    encoder: str = "torchvision"
    input_norm: str = "imagenet"
    finetune_encoder: bool = False
    encoder_norm: str = "frozen"        # "batch": BatchNorm2d in a backbone trained from random weights
    init: Optional[str] = None          # start from this checkpoint's weights (train --init; its network fields)
    pose_kernels: tuple[int, int, int, int] = (7, 5, 5, 3)
    pose_level: str = "p2"
    scales: int = 1
    min_depth: float = 0.1
    max_depth: float = 100.0
    # loss switches (ablations)
    no_automask: bool = False
    no_min_reprojection: bool = False
    no_ssim: bool = False
    smoothness_weight: float = 1e-3
    # training only (an imported network computes the same): the trainable BatchNorms' running statistics. Before
    # each checkpoint and validation they are recomputed over this many training batches at the current weights
    # (0: not; the trainer's caller supplies the batches); between, they follow the weights with this momentum. The
    # official decoder's 0.01 left a short run evaluating on statistics ~100 steps older than its weights
    # (benchmarks/RESULTS.md, Learning, round 4).
    norm_batches: int = 8
    bn_momentum: float = 0.1

    def model_config(self) -> ModelConfig:
        return ModelConfig(backbone=self.backbone, pretrained=self.pretrained,
                           maskrcnn_weights=self.maskrcnn_weights, encoder=self.encoder,
                           input_norm=self.input_norm, finetune_encoder=self.finetune_encoder,
                           encoder_norm=self.encoder_norm, pose_kernels=tuple(self.pose_kernels), pose_level=self.pose_level,
                           scales=self.scales, min_depth=self.min_depth, max_depth=self.max_depth)

    def loss_config(self) -> LossConfig:
        return LossConfig(scales=self.scales, automask=not self.no_automask,
                          min_reprojection=not self.no_min_reprojection, ssim=not self.no_ssim,
                          smoothness_weight=self.smoothness_weight,
                          min_depth=self.min_depth, max_depth=self.max_depth)
