"""torchvision Faster R-CNN detectors, built without downloading any weights."""

from __future__ import annotations

from pathlib import Path

import torch
from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_fpn, fasterrcnn_resnet50_fpn

ARCHS = ("mobilenet_v3_large_fpn", "resnet50_fpn")


def build_detector(arch: str, num_classes: int, *, min_size: int = 480, max_size: int = 640,
                   backbone_weights: str | None = None, cpu_sane: bool = True) -> torch.nn.Module:
    """`num_classes` counts the background. CPU-sane settings sample fewer boxes per image."""
    kwargs = {"weights": None, "weights_backbone": None, "num_classes": num_classes, "min_size": min_size, "max_size": max_size}
    if cpu_sane:
        kwargs.update(box_batch_size_per_image=128, rpn_post_nms_top_n_train=600, rpn_pre_nms_top_n_train=1200)
    if arch == "mobilenet_v3_large_fpn":
        model = fasterrcnn_mobilenet_v3_large_fpn(**kwargs)
    elif arch == "resnet50_fpn":
        model = fasterrcnn_resnet50_fpn(**kwargs)
    else:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if backbone_weights:
        state = torch.load(Path(backbone_weights), map_location="cpu", weights_only=True)
        body = model.backbone.body
        missing, unexpected = body.load_state_dict(state, strict=False)
        if len(missing) == len(body.state_dict()):
            raise ValueError(f"{backbone_weights}: no parameter matches the {arch} backbone")
    return model


def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
