"""Partial auto labels: an object seen whose pose was rejected is neither an object nor
background to the detector retrained on the view."""

from __future__ import annotations

import numpy as np

from factory.backends.detector.data import to_samples
from factory.backends.register.estimate import ObjectResult, View, view_labels
from factory.backends.register.projection import Projection
from factory.geometry.registration import RegisterParams
from factory.store.messages import encode_png
from schemas import physim_pb2 as pbm


class Source:
    name = "auto"

    def __init__(self, views: list[pbm.ViewImages]) -> None:
        self._views = views

    def class_names(self) -> list[str]:
        return ["a", "b"]

    def views(self) -> list[pbm.ViewImages]:
        return self._views


def _projection(h: int, w: int, box: tuple[int, int, int, int]) -> Projection:
    depth = np.zeros((h, w), np.float32)
    x1, y1, x2, y2 = box
    depth[y1:y2, x1:x2] = 0.5
    vis = depth > 0
    b = (float(x1), float(y1), float(x2), float(y2))
    return Projection(depth, vis, b, b, int(vis.sum()), int(vis.sum()))


def test_a_rejected_pose_leaves_its_boxes_ignored_and_painted_over_outside_the_labelled_objects():
    h, w = 60, 80
    view = View(0, np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]), np.eye(4), np.full((h, w), 0.5, np.float32), w, h)
    accepted = ObjectResult("a", 1, True, "accepted", T_world_obj=np.eye(4), projections={0: _projection(h, w, (10, 10, 30, 30))},
                            boxes={0: [(9.0, 9.0, 31.0, 31.0)]})
    rejected = ObjectResult("b", 2, False, "depth violation 0.40 > 0.25", boxes={0: [(20.0, 20.0, 60.0, 50.0)], 3: [(1.0, 1.0, 5.0, 5.0)]})
    lab, mask = view_labels(7, view, [accepted, rejected], RegisterParams())
    assert [o.class_name for o in lab.objects] == ["a"]
    assert [(b.x1, b.y1, b.x2, b.y2) for b in lab.ignore] == [(20.0, 20.0, 60.0, 50.0)]  # this view's box, not view 3's
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200  # a red image ...
    rgb[35:45, 35:55] = (0, 0, 250)  # ... with the rejected object in blue
    img = pbm.ViewImages(view_index=0, rgb_png=encode_png(rgb), mask=mask.astype("<u2").tobytes(), labels=lab)
    (s,) = to_samples(Source([img]), ["a", "b"])
    assert s.labels.tolist() == [1] and s.boxes.tolist() == [[10.0, 10.0, 30.0, 30.0]]
    mean = rgb.reshape(-1, 3).mean(axis=0).astype(np.uint8)
    assert (s.image[35:45, 35:55] == mean).all()  # the rejected object is gone
    assert (s.image[20:30, 20:30] == rgb[20:30, 20:30]).all()  # the labelled object's pixels stay, inside the ignored box too
    assert (s.image[:, 65:] == rgb[:, 65:]).all() and (s.image[52:] == rgb[52:]).all()  # the rest stays
    # a view without ignored boxes is the image as stored
    lab2, mask2 = view_labels(7, view, [accepted], RegisterParams())
    assert not len(lab2.ignore)
    (s2,) = to_samples(Source([pbm.ViewImages(view_index=0, rgb_png=encode_png(rgb), mask=mask2.astype("<u2").tobytes(), labels=lab2)]), ["a", "b"])
    assert (s2.image == rgb).all()
