"""The ImageNet-pretrained EfficientNet-Lite FPN backbones: real shipped weights, the input
normalisation they need, frozen batch norm and stages, feature strides; safe checkpoints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from factory.backends.detector.backbones import INPUT_MEAN, INPUT_STD, TAPS, LiteBody, weights_path
from factory.backends.detector.checkpoint import load_model
from factory.backends.detector.model import build_detector, check_arch, param_groups
from factory.errors import ConfigError

torch.set_num_threads(min(2, torch.get_num_threads()))  # one under xdist (conftest)
BOOKSHOP = 454  # ImageNet class of the real APC shelf frame


def _apc_frame(shared_data) -> np.ndarray:
    return cv2.imread(str(shared_data / "apc" / "shelf-scene-0000" / "frame-000000.color.png"))[:, :, ::-1].copy()


@pytest.mark.parametrize("variant, size", [("lite0", 224), ("lite2", 260)])
def test_shipped_weights_recognise_a_real_frame_with_the_tf_normalisation(shared_data, variant, size):
    from efficientnet_lite_pytorch import EfficientNet

    net = EfficientNet.from_pretrained(f"efficientnet-{variant}", weights_path=str(weights_path(variant))).eval()
    x = cv2.resize(_apc_frame(shared_data), (size, size)).astype(np.float32) / 255.0
    t = torch.from_numpy(x).permute(2, 0, 1)[None]
    tf_norm = (t - torch.tensor(INPUT_MEAN).view(1, 3, 1, 1)) / torch.tensor(INPUT_STD).view(1, 3, 1, 1)
    np.testing.assert_allclose(tf_norm.numpy(), ((t * 255 - 127) / 128).numpy(), atol=1e-5)
    with torch.no_grad():
        p = net(tf_norm).softmax(-1)[0]
    # among the two likeliest of 1000 classes, at 50-300 times chance (Lite0: 0.31, Lite2: 0.08 after "guillotine")
    assert BOOKSHOP in p.topk(2).indices.tolist() and float(p[BOOKSHOP]) > 0.05
    # the detector's body carries exactly these weights, tapped at the ends of stages 3, 5 and 7
    body = LiteBody(pretrained=True, variant=variant).eval()
    if variant == "lite0":
        assert body.taps == TAPS
    widths = [int(b._block_args.output_filters) for b in net._blocks]
    assert all(widths[t] != widths[t + 1] for t in body.taps[:-1]) and body.taps[-1] == len(widths) - 1
    with torch.no_grad():
        feats = body(tf_norm)
        x_ref = net._swish(net._bn0(net._conv_stem(tf_norm)))
        for block in net._blocks[: body.taps[-1] + 1]:
            x_ref = block(x_ref)
    np.testing.assert_allclose(feats["2"].numpy(), x_ref.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("arch, first_trainable", [("efficientnet_lite0_fpn", 5), ("efficientnet_lite2_fpn", 7)])
def test_detector_backbone_strides_frozen_norm_and_stages(arch, first_trainable):
    model = build_detector(arch, 9, pretrained="imagenet", min_size=240, max_size=320)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    body = model.backbone.body
    assert body.first_trainable == first_trainable  # the first block of stage 4, as in Lite0
    assert not any(p.requires_grad for p in body.stem.parameters())
    assert not any(p.requires_grad for b in body.blocks[:first_trainable] for p in b.parameters())
    assert all(p.requires_grad for b in body.blocks[first_trainable:] for p in b.parameters())
    with torch.no_grad():
        feats = model.backbone(torch.zeros(1, 3, 256, 320))
    assert {k: tuple(v.shape[-2:]) for k, v in feats.items()} == {"0": (32, 40), "1": (16, 20), "2": (8, 10), "pool": (4, 5)}
    assert model.transform.image_mean == list(INPUT_MEAN) and model.transform.image_std == list(INPUT_STD)
    groups = param_groups(model, 4e-4, 1e-4)
    assert [g["lr"] for g in groups] == [1e-4, 4e-4]
    scratch = build_detector(arch, 9, pretrained="none", min_size=240, max_size=320)
    a = model.backbone.body.blocks[8].state_dict()
    b = scratch.backbone.body.blocks[8].state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)  # --pretrained none really starts from scratch


def test_unavailable_weights_and_archs_are_refused():
    with pytest.raises(ConfigError, match="no imagenet weights ship for mobilenet_v3_large_fpn"):
        check_arch("mobilenet_v3_large_fpn", "imagenet")
    with pytest.raises(ConfigError, match="arch"):
        check_arch("vgg16", "none")
    check_arch("mobilenet_v3_large_fpn", "none")


class Payload:
    def __reduce__(self):  # would run code when unpickled
        return (print, ("unpickled!",))


def test_checkpoints_never_unpickle_objects(tmp_path):
    evil = tmp_path / "evil.pt"
    torch.save({"model": {}, "args": {"arch": "efficientnet_lite0_fpn"}, "classes": ["a"], "x": Payload()}, evil)
    with pytest.raises(ConfigError, match="weights-only"):
        load_model(evil)
    model = build_detector("efficientnet_lite0_fpn", 2, pretrained="none", min_size=240, max_size=320)
    good = tmp_path / "good.pt"
    torch.save({"model": model.state_dict(), "classes": ["a"],
                "args": {"arch": "efficientnet_lite0_fpn", "min_size": 240, "max_size": 320}}, good)
    loaded, classes, _ = load_model(good)
    assert classes == ["a"] and torch.equal(loaded.roi_heads.box_predictor.cls_score.weight, model.roi_heads.box_predictor.cls_score.weight)
