"""Results -> MCAP channels: Foxglove schemas where one exists, the project's otherwise."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from factory.store.layout import SECOND
from schemas import physim_pb2 as pbm

Topic = tuple[str, Any]


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // SECOND, nanos=ns % SECOND)


def _transform(parent: str, child: str, T: np.ndarray, ns: int) -> FrameTransform:
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is slow to import, and most commands make no rotation

    ft = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    ft.timestamp.CopyFrom(_stamp(ns))
    ft.translation.x, ft.translation.y, ft.translation.z = T[:3, 3].tolist()
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = q.tolist()
    return ft


def _calibration(labels: pbm.ViewLabels, frame: str, ns: int) -> CameraCalibration:
    K = list(labels.K)
    cal = CameraCalibration(frame_id=frame, width=labels.width, height=labels.height, distortion_model="plumb_bob",
                            D=[0.0] * 5, K=K, R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                            P=[K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0])
    cal.timestamp.CopyFrom(_stamp(ns))
    return cal


def _annotations(labels: pbm.ViewLabels, ns: int) -> ImageAnnotations:
    ann = ImageAnnotations()
    for o in labels.objects:
        if o.px_count_visib == 0:
            continue
        b = o.visible_box
        pa = PointsAnnotation(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        pa.timestamp.CopyFrom(_stamp(ns))
        for x, y in ((b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)):
            pa.points.add(x=x, y=y)
        pa.outline_color.CopyFrom(Color(r=0.1, g=0.9, b=0.2, a=1.0) if not o.low_visibility else Color(r=0.9, g=0.6, b=0.1, a=1.0))
        ann.points.append(pa)
        ta = TextAnnotation(text=f"{o.class_name} {o.visib_fract:.2f}", font_size=14.0)
        ta.timestamp.CopyFrom(_stamp(ns))
        ta.position.x, ta.position.y = b.x1, max(0.0, b.y1 - 4)
        ta.text_color.CopyFrom(Color(r=1, g=1, b=1, a=1))
        ta.background_color.CopyFrom(Color(r=0, g=0, b=0, a=0.6))
        ann.texts.append(ta)
    return ann


def view_topics(view: pbm.ViewImages, ns: int) -> Iterator[Topic]:
    lab = view.labels
    cam = f"cam{view.view_index}"
    rgb = CompressedImage(frame_id=cam, format="png", data=view.rgb_png)
    rgb.timestamp.CopyFrom(_stamp(ns))
    yield f"/{cam}/rgb", rgb
    for name, data, enc in (("depth", view.depth_mm, "16UC1"), ("mask", view.mask, "mono16")):
        img = RawImage(frame_id=cam, width=lab.width, height=lab.height, encoding=enc, step=lab.width * 2, data=data)
        img.timestamp.CopyFrom(_stamp(ns))
        yield f"/{cam}/{name}", img
    yield f"/{cam}/annotations", _annotations(lab, ns)
    yield f"/{cam}/calibration", _calibration(lab, cam, ns)
    yield f"/{cam}/labels", lab


def scene_topics(scene: pbm.SceneState, views: list[pbm.ViewImages], hulls: dict[str, np.ndarray] | None, ns: int) -> Iterator[Topic]:
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is slow to import, and most commands make no rotation

    tfs = FrameTransforms()
    tfs.transforms.append(_transform("world", "surface", np.asarray(scene.T_world_surface).reshape(4, 4), ns))
    for v in views:
        tfs.transforms.append(_transform("world", f"cam{v.view_index}", np.asarray(v.labels.T_world_cam).reshape(4, 4), ns))
    upd = SceneUpdate()
    for o in scene.objects:
        T = np.asarray(o.T_world_obj).reshape(4, 4)
        tfs.transforms.append(_transform("world", f"obj{o.instance_id}", T, ns))
        ent = upd.entities.add(frame_id="world", id=f"obj{o.instance_id}")
        ent.timestamp.CopyFrom(_stamp(ns))
        ent.metadata.add(key="class", value=o.class_name)
        if hulls and o.asset in hulls:
            tri = ent.triangles.add()
            tri.pose.position.x, tri.pose.position.y, tri.pose.position.z = T[:3, 3].tolist()
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            tri.pose.orientation.x, tri.pose.orientation.y, tri.pose.orientation.z, tri.pose.orientation.w = q.tolist()
            tri.color.CopyFrom(Color(r=0.3, g=0.6, b=0.9, a=0.8))
            for p in hulls[o.asset].reshape(-1, 3):
                tri.points.add(x=float(p[0]), y=float(p[1]), z=float(p[2]))
    yield "/tf", tfs
    yield "/scene", upd
