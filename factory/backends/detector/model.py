"""torchvision Faster R-CNN detectors, built without downloading any weights.

`efficientnet_lite0_fpn` (the default), `efficientnet_lite1_fpn` and `efficientnet_lite2_fpn`
start from ImageNet weights that ship inside PyPI wheels; the torchvision archs have no shipped weights here and train from scratch unless
`backbone_weights` names a state dict of their backbone body.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torchvision.models.detection import FasterRCNN, fasterrcnn_mobilenet_v3_large_fpn, fasterrcnn_resnet50_fpn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.ops import MultiScaleRoIAlign

from factory.errors import ConfigError

LITE_ARCHS = {"efficientnet_lite0_fpn": "lite0", "efficientnet_lite1_fpn": "lite1", "efficientnet_lite2_fpn": "lite2"}
ARCHS = (*LITE_ARCHS, "mobilenet_v3_large_fpn", "resnet50_fpn")

PRETRAINED = ("imagenet", "none")
SHIPPED_WEIGHTS = dict.fromkeys(LITE_ARCHS, "imagenet")  # arch -> what a wheel ships for it


def check_arch(arch: str, pretrained: str) -> None:
    """Refuse an arch or a pretrained choice that cannot be built here, before any work."""
    if arch not in ARCHS:
        raise ConfigError("<args>", "arch", f"must be one of {', '.join(ARCHS)}; got {arch!r}")
    if pretrained not in PRETRAINED:
        raise ConfigError("<args>", "pretrained", f"must be one of {', '.join(PRETRAINED)}; got {pretrained!r}")
    if pretrained != "none" and SHIPPED_WEIGHTS.get(arch) != pretrained:
        raise ConfigError("<args>", "pretrained", f"no {pretrained} weights ship for {arch} (nothing is downloaded); "
                          f"use --pretrained none, --backbone-weights FILE, or --arch {' / '.join(LITE_ARCHS)}")


def build_detector(arch: str, num_classes: int, *, min_size: int = 480, max_size: int = 640,
                   backbone_weights: str | None = None, cpu_sane: bool = True, pretrained: str = "none",
                   trainable_from_block: int = 5) -> torch.nn.Module:
    """`num_classes` counts the background. CPU-sane settings sample fewer boxes per image."""
    check_arch(arch, pretrained)
    kwargs = {"num_classes": num_classes, "min_size": min_size, "max_size": max_size}
    if cpu_sane:
        kwargs.update(box_batch_size_per_image=128, rpn_post_nms_top_n_train=600, rpn_pre_nms_top_n_train=1200)
    if arch in LITE_ARCHS:
        from factory.backends.detector.backbones import FEATURE_NAMES, INPUT_MEAN, INPUT_STD, LiteFPN

        backbone = LiteFPN(pretrained=pretrained == "imagenet", trainable_from_block=trainable_from_block, variant=LITE_ARCHS[arch])
        anchors = AnchorGenerator(sizes=((24, 32), (48, 64), (96, 128), (192, 256)), aspect_ratios=((0.5, 1.0, 2.0),) * 4)
        pooler = MultiScaleRoIAlign(featmap_names=list(FEATURE_NAMES), output_size=7, sampling_ratio=2)
        model: torch.nn.Module = FasterRCNN(backbone, rpn_anchor_generator=anchors, box_roi_pool=pooler,
                                            image_mean=list(INPUT_MEAN), image_std=list(INPUT_STD), **kwargs)
    elif arch == "mobilenet_v3_large_fpn":
        model = fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, **kwargs)
    else:
        model = fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None, **kwargs)
    if backbone_weights:
        state = torch.load(Path(backbone_weights), map_location="cpu", weights_only=True)
        body = model.backbone.body
        missing, unexpected = body.load_state_dict(state, strict=False)
        if len(missing) == len(body.state_dict()):
            raise ConfigError(str(backbone_weights), "--backbone-weights", f"no parameter matches the {arch} backbone")
    return model


def param_groups(model: torch.nn.Module, lr: float, backbone_lr: float) -> list[dict]:
    """The backbone body learns at `backbone_lr`, the FPN, RPN and box heads at `lr`."""
    body = {id(p) for p in model.backbone.body.parameters()}
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = [{"params": [p for _, p in trainable if id(p) in body], "lr": backbone_lr},
              {"params": [p for _, p in trainable if id(p) not in body], "lr": lr}]
    return [g for g in groups if g["params"]]


def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
