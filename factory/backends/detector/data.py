"""Detection samples from runs (local folders or the coordinator's store API), augmentation."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from factory.store.checkpoints import CheckpointCache, StoredCheckpoint
from factory.store.dataset import read_views
from factory.store.messages import decode_rgb
from factory.store.reader import read_metadata
from schemas import physim_pb2 as pbm


class RunSource(Protocol):
    name: str

    def class_names(self) -> list[str]: ...

    def views(self) -> list[pbm.ViewImages]: ...


@dataclass
class LocalRun:
    folder: Path
    _checkpoints: CheckpointCache = field(default_factory=CheckpointCache, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.folder.name

    def class_names(self) -> list[str]:
        meta = read_metadata(self.folder).get("physim.run", {})
        if "class_names" in meta:
            return list(json.loads(meta["class_names"]))
        names: list[str] = []
        for v in self.views():  # fall back to the labels themselves
            for o in sorted(v.labels.objects, key=lambda o: o.class_id):
                if o.class_name not in names:
                    names.append(o.class_name)
        return names

    def views(self) -> list[pbm.ViewImages]:
        return [v for _, v in sorted(read_views(self.folder).items())]

    def view(self, scene: int, view: int) -> pbm.ViewImages:
        from factory.store.dataset import read_view

        v = read_view(self.folder, scene, view)
        if v is None:
            raise RuntimeError(f"{self.folder}: no scene {scene} view {view}")
        return v

    def scene_views(self, scene: int) -> dict[int, pbm.ViewImages]:
        return {v: img for (_, v), img in read_views(self.folder, scene).items()}

    def _newest_checkpoint(self) -> StoredCheckpoint:
        found = self._checkpoints.newest(self.folder)
        if found is None:
            raise RuntimeError(f"{self.folder}: no checkpoint")
        return found

    def checkpoint(self) -> bytes:
        return self._newest_checkpoint().data

    def checkpoint_digest(self) -> dict[str, Any]:
        """The newest checkpoint's name, sha256 and size, as `RemoteRun.checkpoint_digest`."""
        return self._newest_checkpoint().digest()


@dataclass(frozen=True)
class ViewSubset:
    """A run source restricted to some view indices (each scene's cameras `view_indices`) and,
    optionally, to some classes: a split of one capture's views into training and held-out
    views (the held-out views never reach a trainer given the rest), and a capture's labels of
    the modelled classes only (objects of other classes are not labelled, as in auto labels)."""

    source: RunSource
    view_indices: frozenset[int]
    classes: tuple[str, ...] | None = None

    @property
    def name(self) -> str:
        return self.source.name

    def class_names(self) -> list[str]:
        names = self.source.class_names()
        return names if self.classes is None else [c for c in names if c in self.classes]

    def views(self) -> list[pbm.ViewImages]:
        return [v for v in self.source.views() if v.view_index in self.view_indices]

    def keys(self) -> list[str]:
        """The views kept, as `view_keys` names them."""
        return view_keys(self.views())


def view_key(scene_index: int, view_index: int) -> str:
    """A view's name in reports, "scene/view" (the keys of an evaluation's `per_image`)."""
    return f"{scene_index}/{view_index}"


def view_keys(views: list[pbm.ViewImages]) -> list[str]:
    return [view_key(v.labels.scene_index, v.view_index) for v in views]


def scene_ranges(scenes: list[int], gap: int = 16) -> list[tuple[int, int]]:
    """Sorted scene indices as (first, last) ranges, joined over gaps of up to `gap` scenes
    (a gap costs the reply at most those scenes; a range of its own costs a request)."""
    out: list[tuple[int, int]] = []
    for s in scenes:
        if out and s - out[-1][1] <= gap:
            out[-1] = (out[-1][0], s)
        else:
            out.append((s, s))
    return out


class RemoteRun:
    """A run served by a coordinator over zenoh (store/read/**): no shared filesystem."""

    def __init__(self, session: Any, run: str, scenes: set[int] | None = None) -> None:
        self.session, self.name = session, run
        self.scenes = scenes  # only these scenes (None: all)

    def _get(self, *parts: str) -> bytes:
        from factory.queue import keys
        from factory.queue.session import payload_bytes

        for reply in self.session.get(keys.store_read(self.name, *parts), timeout=60.0):
            if reply.ok is not None:
                return payload_bytes(reply.ok)
            raise RuntimeError(f"store/read/{'/'.join(parts)}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise RuntimeError(f"no coordinator serves run {self.name}")

    def _index(self) -> dict[str, Any]:
        if getattr(self, "_cached_index", None) is None:
            self._cached_index = json.loads(self._get("index"))
        return self._cached_index

    def index(self) -> dict[str, list[int]]:
        scenes = dict(self._index()["scenes"])
        return scenes if self.scenes is None else {k: v for k, v in scenes.items() if int(k) in self.scenes}

    def class_names(self) -> list[str]:
        return list(self._index().get("class_names", []))

    def views(self) -> list[pbm.ViewImages]:
        """Every view, many scenes a request (store/read/scenes/<first>/<last>: the coordinator
        reads each scene's chunks through its index and says where the next reply starts)."""
        wanted = {int(k): set(v) for k, v in self.index().items()}
        got: dict[tuple[int, int], pbm.ViewImages] = {}
        for first, last in scene_ranges(sorted(wanted)):
            at = first
            while at <= last:
                reply = pbm.StoredViews.FromString(self._get("scenes", str(at), str(last)))
                for v in reply.views:
                    got[(v.labels.scene_index, v.view_index)] = v
                if reply.next_scene <= at:
                    raise RuntimeError(f"store/read/scenes/{at}/{last}: the reply does not go on (next scene {reply.next_scene})")
                at = reply.next_scene
        return [got[(s, v)] for s in sorted(wanted) for v in sorted(wanted[s]) if (s, v) in got]

    def view(self, scene: int, view: int) -> pbm.ViewImages:
        return pbm.ViewImages.FromString(self._get("sample", str(scene), str(view)))

    def scene_views(self, scene: int) -> dict[int, pbm.ViewImages]:
        """Every view of one scene in one request."""
        return {v.view_index: v for v in pbm.RenderOutput.FromString(self._get("scene", str(scene))).views}

    def checkpoint(self) -> bytes:
        """The run's newest detector checkpoint, as stored (loaded weights-only by the caller)."""
        return self._get("checkpoint")

    def checkpoint_digest(self) -> dict[str, Any]:
        """{name, sha256, bytes} of the run's newest checkpoint, without its bytes: a reader that
        holds that checkpoint already need not stream it again."""
        got = json.loads(self._get("checkpoint", "digest"))
        if not isinstance(got, dict) or not isinstance(got.get("sha256"), str):
            raise RuntimeError(f"store/read/checkpoint/digest of run {self.name}: not a digest: {got!r}")
        return got


@dataclass(frozen=True)
class Sample:
    image: np.ndarray  # HxWx3 uint8 RGB
    boxes: np.ndarray  # Nx4 float32 x1 y1 x2 y2
    labels: np.ndarray  # N int64, 1-based indices into the training class list
    key: tuple[str, int, int]


def to_samples(source: RunSource, classes: list[str], *, min_visib_fract: float = 0.1, min_px: int = 50) -> list[Sample]:
    out = []
    for v in source.views():
        boxes, labels = [], []
        for o in v.labels.objects:
            known = o.px_count_all > 0  # imported segmentations (APC) have no amodal extent, so no visible fraction
            if o.class_name not in classes or o.px_count_visib < min_px or (known and o.visib_fract < min_visib_fract):
                continue
            b = o.visible_box
            if b.x2 - b.x1 < 2 or b.y2 - b.y1 < 2:
                continue
            boxes.append((b.x1, b.y1, b.x2, b.y2))
            labels.append(classes.index(o.class_name) + 1)
        if not boxes and v.labels.source == "auto":
            continue  # nothing was registered there: not evidence of an empty image
        image = decode_rgb(v.rgb_png)
        if len(v.labels.ignore):
            image = paint_ignored(image, v)
        out.append(Sample(image, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64),
                          (source.name, v.labels.scene_index, v.view_index)))
    return out


def paint_ignored(image: np.ndarray, v: pbm.ViewImages) -> np.ndarray:
    """The view's ignored boxes (objects seen whose pose was rejected) painted over with the
    image's mean colour, except where a labelled object shows (its instance mask): the detector
    learns the rejected object neither as an object nor as background, and keeps the labels."""
    h, w = image.shape[:2]
    labelled = np.frombuffer(v.mask, "<u2").reshape(h, w) > 0 if len(v.mask) == 2 * h * w else np.zeros((h, w), bool)
    region = np.zeros((h, w), bool)
    for b in v.labels.ignore:
        x1, y1 = max(0, int(np.floor(b.x1))), max(0, int(np.floor(b.y1)))
        x2, y2 = min(w, int(np.ceil(b.x2))), min(h, int(np.ceil(b.y2)))
        region[y1:y2, x1:x2] = True
    region &= ~labelled
    out = image.copy()
    out[region] = image.reshape(-1, 3).mean(axis=0).astype(np.uint8)
    return out


@dataclass(frozen=True)
class Augment:
    hflip: float = 0.5
    color: float = 0.3
    blur: float = 0.2
    noise: float = 0.2
    scale: tuple[float, float] = (0.8, 1.2)
    # probability of a white-balance shift: a gain per channel (real frames have colour casts
    # that rendered light does not give); 0 draws nothing, so older trainings stay identical
    white_balance: float = 0.0
    white_balance_gain: tuple[float, float] = (0.8, 1.2)


def augment(sample: Sample, rng: np.random.Generator, a: Augment) -> tuple[np.ndarray, np.ndarray]:
    img = sample.image.astype(np.float32)
    boxes = sample.boxes.copy()
    h, w = img.shape[:2]
    if rng.random() < a.hflip:
        img = img[:, ::-1]
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    if rng.random() < a.color:
        img = img * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)
        gray = img.mean(axis=2, keepdims=True)
        img = (img - gray) * rng.uniform(0.7, 1.3) + gray
    if a.white_balance > 0 and rng.random() < a.white_balance:
        img = img * rng.uniform(*a.white_balance_gain, size=3)
    if rng.random() < a.blur:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), 0)
    if rng.random() < a.noise:
        img = img + rng.normal(0, rng.uniform(2, 8), img.shape)
    s = rng.uniform(*a.scale)
    if abs(s - 1) > 1e-3:
        img = cv2.resize(img, (max(8, int(w * s)), max(8, int(h * s))), interpolation=cv2.INTER_LINEAR)
        boxes *= s
    return np.clip(img, 0, 255).astype(np.uint8), boxes


def to_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
