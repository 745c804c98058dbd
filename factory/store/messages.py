"""Conversions between in-process scene values and the wire/store protobuf messages."""

from __future__ import annotations

import cv2
import numpy as np

from factory.geometry.labels import ObjectViewLabel
from factory.geometry.sampling import Light
from factory.geometry.transforms import make_transform
from factory.scene.state import PlacedObject, SettledScene, ViewRender
from schemas import physim_pb2 as pbm


def scene_to_proto(scene: SettledScene, seed: int = 0) -> pbm.SceneState:
    msg = pbm.SceneState(scene_index=scene.scene_index, settle_steps=scene.settle_steps, settled=scene.settled, seed=seed)
    msg.T_world_surface.extend(scene.T_world_surface.reshape(-1).tolist())
    for o in scene.objects:
        msg.objects.add(instance_id=o.instance_id, asset=o.asset, class_name=o.class_name, class_id=o.class_id,
                        T_world_obj=o.T_world_obj.reshape(-1).tolist())
    for asset, reason in scene.dropped:
        msg.dropped.add(asset=asset, reason=reason)
    return msg


def objects_from_proto(msg: pbm.SceneState) -> tuple[PlacedObject, ...]:
    return tuple(
        PlacedObject(o.instance_id, o.asset, o.class_name, o.class_id, np.asarray(o.T_world_obj, float).reshape(4, 4))
        for o in msg.objects
    )


def _box(msg: pbm.Box2D, box: tuple[float, float, float, float] | None) -> None:
    if box is not None:
        msg.x1, msg.y1, msg.x2, msg.y2 = box


def box_from_proto(msg: pbm.Box2D) -> tuple[float, float, float, float]:
    """A box message as (x1, y1, x2, y2), pixels."""
    return (msg.x1, msg.y1, msg.x2, msg.y2)


def light_to_proto(light: Light) -> pbm.Lighting:
    return pbm.Lighting(direction=list(light.direction), color=list(light.color), temperature_k=light.temperature_k,
                        intensity=light.intensity, ambient=light.ambient, diffuse=light.diffuse, specular=light.specular)


def label_to_proto(label: ObjectViewLabel) -> pbm.ObjectLabel:
    msg = pbm.ObjectLabel(
        instance_id=label.instance_id, class_name=label.class_name, class_id=label.class_id,
        visib_fract=label.visib_fract, px_count_visib=label.px_count_visib, px_count_all=label.px_count_all,
        R_cam_obj=label.R_cam_obj.reshape(-1).tolist(), t_cam_obj_mm=label.t_cam_obj_mm.tolist(),
        low_visibility=label.low_visibility, in_view=label.in_view,
        px_count_full=label.px_count_full, truncation=label.truncation, visib_fract_full=label.visib_fract_full,
    )
    _box(msg.amodal_box, label.amodal_box)
    _box(msg.visible_box, label.visible_box)
    _box(msg.amodal_box_unclipped, label.amodal_box_unclipped)
    return msg


# zlib's run-length strategy after the Sub filter: 3.4x (tabletop) and 2.6x (lmo) faster than
# zlib level 3 with every filter tried, and smaller (50 vs 53 KiB, 220 vs 229 KiB a 640x480 view).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def encode_png(image: np.ndarray) -> bytes:
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # RGB -> BGR for OpenCV (faster than a reversed copy)
    else:
        img = np.ascontiguousarray(image[..., ::-1] if image.ndim == 3 else image)
    ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def view_to_proto(view: ViewRender, *, scene_index: int, K: np.ndarray, source: str = "synthetic") -> pbm.ViewImages:
    h, w = view.depth_mm.shape
    labels = pbm.ViewLabels(scene_index=scene_index, view_index=view.view_index, width=w, height=h,
                            K=K.reshape(-1).tolist(), T_world_cam=view.T_world_cam.reshape(-1).tolist(),
                            renderer=view.renderer, source=source)
    labels.lighting.CopyFrom(light_to_proto(view.light))
    labels.objects.extend(label_to_proto(lab) for lab in view.labels)
    return pbm.ViewImages(view_index=view.view_index, rgb_png=encode_png(view.rgb),
                          depth_mm=view.depth_mm.astype("<u2").tobytes(), mask=view.mask.astype("<u2").tobytes(),
                          labels=labels)


def decode_rgb(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a PNG/JPEG image")
    return img[..., ::-1].copy()


def decode_u16(data: bytes, width: int, height: int) -> np.ndarray:
    return np.frombuffer(data, "<u2").reshape(height, width).copy()


def label_pose(o: pbm.ObjectLabel) -> np.ndarray | None:
    """T_cam_obj (metres) of a stored object label; None where the label carries no 6D pose."""
    if len(o.R_cam_obj) != 9 or len(o.t_cam_obj_mm) != 3:
        return None
    return make_transform(np.asarray(o.R_cam_obj, float).reshape(3, 3), np.asarray(o.t_cam_obj_mm, float) / 1000.0)
