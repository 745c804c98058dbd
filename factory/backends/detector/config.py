"""The training settings of a detector: a plain dataclass, so that validating a command line or a
train job's arguments needs no torch."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_ARCH = "efficientnet_lite0_fpn"


@dataclass(frozen=True)
class TrainConfig:
    arch: str = DEFAULT_ARCH
    pretrained: str = "imagenet"  # imagenet (weights shipped in a wheel) | none (from scratch)
    steps: int = 200
    batch: int = 4
    lr: float = 4e-4  # FPN, RPN and box heads
    backbone_lr: float = 1e-4  # the pretrained body (ignored from scratch: everything learns at lr)
    trainable_from_block: int = 5  # stem and blocks before this one stay frozen (pretrained only)
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    clip_norm: float = 10.0
    min_size: int = 480
    max_size: int = 640
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10
    augment: bool = True
    white_balance: float = 0.0  # probability of a per-channel gain in augmentation (see Augment)
    min_visib_fract: float = 0.1
    backbone_weights: str | None = None
    loader_workers: int = -1  # DataLoader worker processes; -1: 0 on CPU, 4 on CUDA
    amp: bool = True  # mixed precision where it runs (CUDA)
