"""Reading a run from Python: `open_run(folder)` and its views as numpy arrays, the way
bop_toolkit_lib.inout reads a BOP scene. Works on a run being written (what is stored so far).
See docs/python_api.md."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from factory.store.dataset import read_index, read_scenes
from factory.store.layout import shards
from factory.store.messages import box_from_proto, decode_rgb, decode_u16, label_pose
from factory.store.reader import read_config_dict, read_metadata
from schemas import physim_pb2 as pbm


@dataclass(frozen=True)
class ObjectLabel:
    """One object's label in one view. Boxes are COCO-style pixel corners (x1, y1, x2, y2)."""

    instance_id: int  # its value in the view's mask
    class_name: str
    class_id: int  # 1-based, in the run's class_names order
    amodal_box: tuple[float, float, float, float]  # the whole projected model, clipped to the image
    visible_box: tuple[float, float, float, float]  # bounds of its visible pixels
    visib_fract: float  # visible share of its silhouette inside the image
    px_count_visib: int
    T_cam_obj: np.ndarray | None  # 4x4, metres, OpenCV camera; None where the label has no 6D pose
    low_visibility: bool


@dataclass(frozen=True)
class View:
    """One camera's images and labels of one scene."""

    scene: int
    view: int
    proto: pbm.ViewImages  # everything stored, as the wire message

    @property
    def labels(self) -> pbm.ViewLabels:
        return self.proto.labels

    @cached_property
    def image(self) -> np.ndarray:
        """RGB, (H, W, 3) uint8."""
        return decode_rgb(self.proto.rgb_png)

    @cached_property
    def depth_mm(self) -> np.ndarray:
        """Metric depth in millimetres, (H, W) uint16; 0 = no depth."""
        return decode_u16(self.proto.depth_mm, self.labels.width, self.labels.height)

    @property
    def depth_m(self) -> np.ndarray:
        """Depth in metres, (H, W) float32; 0 = no depth."""
        return self.depth_mm.astype(np.float32) / 1000.0

    @cached_property
    def mask(self) -> np.ndarray:
        """Instance ids, (H, W) uint16; 0 = background (see `objects[i].instance_id`)."""
        return decode_u16(self.proto.mask, self.labels.width, self.labels.height)

    @property
    def masks(self) -> dict[int, np.ndarray]:
        """Each labelled object's visible pixels, (H, W) bool, by instance id."""
        return {o.instance_id: self.mask == o.instance_id for o in self.objects}

    @property
    def K(self) -> np.ndarray:
        """Camera intrinsics, 3x3."""
        return np.asarray(self.labels.K, float).reshape(3, 3)

    @property
    def T_world_cam(self) -> np.ndarray:
        """Camera-to-world pose, 4x4, metres, OpenCV camera axes."""
        return np.asarray(self.labels.T_world_cam, float).reshape(4, 4)

    @cached_property
    def objects(self) -> tuple[ObjectLabel, ...]:
        return tuple(ObjectLabel(o.instance_id, o.class_name, o.class_id, box_from_proto(o.amodal_box), box_from_proto(o.visible_box), o.visib_fract,
                                 o.px_count_visib, label_pose(o), o.low_visibility) for o in self.labels.objects)


class Run:
    """A run folder: its scenes, classes, configuration and views."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._index = read_index(folder)

    @property
    def scenes(self) -> list[int]:
        """The scenes with stored views, in order."""
        return [int(s) for s in self._index["scenes"]]

    @property
    def class_names(self) -> list[str]:
        """Class names in id order (class id = index + 1)."""
        return list(self._index["class_names"])

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """The MCAP metadata records (physim.config, physim.run, physim.versions)."""
        return read_metadata(self.folder)

    @cached_property
    def config(self) -> dict[str, Any]:
        """The resolved configuration the run was made with, as a dict (SceneConfig's JSON; {} for an import)."""
        return read_config_dict(self.folder) or {}

    def scene(self, scene: int) -> list[View]:
        """One scene's views, by view index (read through the index: only that scene's chunks)."""
        return next(self._views([scene]))

    def _views(self, scenes: list[int]) -> Iterator[list[View]]:
        for _, views in read_scenes(self.folder, scenes):
            yield [View(s, v, proto) for (s, v), proto in sorted(views.items())]

    def __iter__(self) -> Iterator[View]:
        """Every view, scene by scene; one scene is in memory at a time."""
        for views in self._views(self.scenes):
            yield from views

    def __len__(self) -> int:
        """The number of stored views."""
        return sum(len(v) for v in self._index["scenes"].values())

    def __repr__(self) -> str:
        return f"Run({str(self.folder)!r}: {len(self.scenes)} scenes, {len(self)} views, classes {self.class_names})"


def open_run(folder: str | Path) -> Run:
    """A run for reading; `folder` is the run's folder (with shard-*.mcap files)."""
    p = Path(folder)
    if not shards(p):
        raise FileNotFoundError(f"{p}: no MCAP shards here (a run folder holds shard-*.mcap)")
    return Run(p)
