"""The Blender side of the `cycles` backend: a script run by Blender's Python (`bpy`), one
process per render worker, that draws scene after scene with Cycles as the worker asks.

It imports only the standard library and `bpy`: Blender's Python is another interpreter, with
its own numpy, and never imports this project. Requests and replies are JSON objects, each
framed by its length (4 bytes, big-endian) on stdin and on the file descriptor that was stdout;
Blender's own messages go to stderr. A request describes a whole scene, already decided by the
worker (poses, materials, lights, seeds: every random draw is made there), so what this
process draws depends only on the request: each scene's objects are made anew, in the
request's order, and the meshes imported from OBJ files are kept between scenes by path.

    {"op": "render", "camera": {...}, "settings": {...}, "meshes": [...], "boxes": [...], "views": [...]}
    -> {"ok": true, "seconds": [...]}  or  {"ok": false, "error": "..."}
    {"op": "quit"} -> {"ok": true}, then the process exits
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import sys
import threading
import time
import traceback
from collections import OrderedDict
from typing import Any, BinaryIO

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_KEPT_MESHES = 64  # imported OBJ meshes kept between scenes (least recently used dropped)
SCRATCH_PREFIX = "physim-cycles-"  # the worker's scratch folder for this process (backends/blender.py)
ROUGHNESS, SPECULAR = "physim_roughness", "physim_specular"  # per-object properties the materials read


def read_message(stream: BinaryIO, limit: int = MAX_MESSAGE_BYTES) -> dict[str, Any] | None:
    """One framed message (both sides read with this: the worker imports this module), None at
    the stream's end; a length over `limit` raises ValueError."""
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack(">I", head)
    if n > limit:
        raise ValueError(f"a message of {n} bytes (at most {limit})")
    body = stream.read(n)
    if len(body) < n:
        return None
    return json.loads(body.decode())  # type: ignore[no-any-return]


def write_message(stream: BinaryIO, msg: dict[str, Any]) -> None:
    data = json.dumps(msg).encode()
    stream.write(struct.pack(">I", len(data)) + data)
    stream.flush()


def _matrix(values: list[float]) -> Any:
    from mathutils import Matrix

    return Matrix([values[0:4], values[4:8], values[8:12], values[12:16]])


class SceneDrawer:
    """Blender's state for one process: settings, camera, lights, the kept meshes; a request's
    objects are made, rendered view by view and removed again."""

    def __init__(self) -> None:
        import bpy

        self.bpy = bpy
        for collection in (bpy.data.objects, bpy.data.meshes, bpy.data.lights, bpy.data.cameras, bpy.data.materials):
            for block in list(collection):  # the startup file's cube, light and camera
                collection.remove(block)
        self.scene = bpy.context.scene
        self._meshes: OrderedDict[str, Any] = OrderedDict()  # OBJ path -> mesh datablock
        self._objects: list[Any] = []  # this request's objects
        self._materials: dict[tuple[float, ...], Any] = {}  # surface colour -> material
        s = self.scene
        s.render.engine = "CYCLES"
        s.cycles.device = "CPU"
        s.cycles.use_adaptive_sampling = False
        s.cycles.use_animated_seed = False
        s.cycles.caustics_reflective = False
        s.cycles.caustics_refractive = False
        s.cycles.denoiser = "OPENIMAGEDENOISE"
        # one pass of the network over colour, albedo and normals (ACCURATE prefilters the two
        # guides with passes of their own, which cost a few times the path tracing of a small image)
        s.cycles.denoising_prefilter = "FAST"
        s.cycles.denoising_quality = "BALANCED"
        s.render.threads_mode = "FIXED"
        s.render.use_persistent_data = False  # every render syncs the scene from scratch: no history
        s.render.dither_intensity = 0.0
        s.render.use_compositing = False
        s.render.use_sequencer = False
        s.render.image_settings.file_format = "PNG"
        s.render.image_settings.color_mode = "RGBA"
        s.render.image_settings.color_depth = "8"
        s.render.image_settings.compression = 15
        s.view_settings.view_transform = "Standard"
        s.view_settings.look = "None"
        s.view_settings.exposure = 0.0
        s.view_settings.gamma = 1.0
        cam_data = bpy.data.cameras.new("camera")
        self.camera = bpy.data.objects.new("camera", cam_data)
        s.collection.objects.link(self.camera)
        s.camera = self.camera
        self.key = bpy.data.objects.new("key", bpy.data.lights.new("key", "AREA"))
        self.fill = bpy.data.objects.new("fill", bpy.data.lights.new("fill", "POINT"))
        for light in (self.key, self.fill):
            s.collection.objects.link(light)
        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        s.world = world
        self.background = world.node_tree.nodes["Background"]

    # ------------------------------------------------------------------ meshes and materials
    def _mesh(self, path: str) -> Any:
        """The mesh of an OBJ file (model frame as written: no axis conversion), imported once;
        its materials read roughness and specular from the object that shows it."""
        bpy = self.bpy
        if path in self._meshes:
            self._meshes.move_to_end(path)
            return self._meshes[path]
        before = set(bpy.data.objects)
        bpy.ops.wm.obj_import(filepath=path, forward_axis="Y", up_axis="Z", use_split_objects=False, use_split_groups=False,
                              validate_meshes=True)
        made = [o for o in bpy.data.objects if o not in before]
        if len(made) != 1 or made[0].type != "MESH":
            raise ValueError(f"{path}: imported {len(made)} objects, expected one mesh")
        mesh = made[0].data
        mesh.use_fake_user = True
        bpy.data.objects.remove(made[0])
        for mat in mesh.materials:
            if mat is not None:
                self._per_object_inputs(mat)
        self._meshes[path] = mesh
        while len(self._meshes) > MAX_KEPT_MESHES:
            _, old = self._meshes.popitem(last=False)
            old.use_fake_user = False
            bpy.data.meshes.remove(old)
            bpy.data.orphans_purge(do_recursive=True)  # its materials and images
        return mesh

    def _principled(self, mat: Any) -> Any:
        mat.use_nodes = True
        bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is None:
            raise ValueError(f"material {mat.name!r} has no Principled BSDF")
        return bsdf

    def _per_object_inputs(self, mat: Any) -> None:
        """Roughness and specular from the showing object's properties (one material for all
        the instances of a model, each with its own values)."""
        bsdf = self._principled(mat)
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        bsdf.inputs["Metallic"].default_value = 0.0
        for socket, name in (("Roughness", ROUGHNESS), ("Specular IOR Level", SPECULAR)):
            attr = nodes.new("ShaderNodeAttribute")
            attr.attribute_type = "OBJECT"
            attr.attribute_name = name
            for link in list(bsdf.inputs[socket].links):
                links.remove(link)
            links.new(attr.outputs["Fac"], bsdf.inputs[socket])

    def _box_material(self, rgba: list[float]) -> Any:
        key = tuple(round(c, 6) for c in rgba)
        if key not in self._materials:
            mat = self.bpy.data.materials.new(f"surface-{len(self._materials)}")
            bsdf = self._principled(mat)
            bsdf.inputs["Base Color"].default_value = (*(_linear(c) for c in rgba[:3]), 1.0)
            self._per_object_inputs(mat)
            self._materials[key] = mat
        return self._materials[key]

    def _box_mesh(self, half_extents: list[float]) -> Any:
        hx, hy, hz = half_extents
        corners = [(sx * hx, sy * hy, sz * hz) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)]
        faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
        mesh = self.bpy.data.meshes.new("box")
        mesh.from_pydata(corners, [], faces)
        mesh.update()
        return mesh

    # ------------------------------------------------------------------ one request
    def _place(self, name: str, mesh: Any, T_world: list[float], roughness: float, specular: float) -> None:
        obj = self.bpy.data.objects.new(name, mesh)
        obj.matrix_world = _matrix(T_world)
        obj[ROUGHNESS] = float(roughness)
        obj[SPECULAR] = float(specular)
        self.scene.collection.objects.link(obj)
        self._objects.append(obj)

    def _clear(self) -> None:
        bpy = self.bpy
        for obj in self._objects:
            data = obj.data
            bpy.data.objects.remove(obj)
            if data is not None and data.name.startswith("box") and data.users == 0:
                bpy.data.meshes.remove(data)
        self._objects = []

    def _camera(self, cam: dict[str, Any], settings: dict[str, Any]) -> None:
        """An OpenCV pinhole (fx, fy, cx, cy; pixel centres at integers) as a Blender camera:
        the focal length over a horizontal sensor, non-square pixels for fx != fy, the
        principal point as a lens shift."""
        s, c = self.scene, self.camera.data
        w, h = int(cam["width"]), int(cam["height"])
        fx, fy = float(cam["fx"]), float(cam["fy"])
        s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = w, h, 100
        ycor = fx / fy  # pixel_aspect_y / pixel_aspect_x; Blender wants both >= 1
        s.render.pixel_aspect_x, s.render.pixel_aspect_y = (1.0, ycor) if ycor >= 1 else (1.0 / ycor, 1.0)
        c.type = "PERSP"
        c.sensor_fit = "HORIZONTAL"
        c.sensor_width = 36.0
        c.lens = fx * c.sensor_width / w
        c.shift_x = (w / 2.0 - (float(cam["cx"]) + 0.5)) / w
        c.shift_y = (float(cam["cy"]) + 0.5 - h / 2.0) * ycor / w
        c.clip_start, c.clip_end = float(cam["near"]), float(cam["far"])
        s.cycles.samples = int(settings["samples"])
        s.cycles.use_denoising = bool(settings["denoise"])
        s.render.threads = int(settings["threads"])
        s.render.film_transparent = bool(settings["transparent"])
        s.cycles.max_bounces = int(settings["max_bounces"])
        s.cycles.filter_width = float(settings.get("filter_width_px", 1.5))

    def _lights(self, view: dict[str, Any]) -> None:
        key, fill = view["key"], view["fill"]
        self.key.location = key["position"]
        self.key.rotation_euler = _aim(key["position"], key["target"])
        self.key.data.size = float(key["size_m"])
        self.key.data.energy = float(key["power_w"])
        self.key.data.color = key["color"]
        self.fill.location = fill["position"]
        self.fill.data.energy = float(fill["power_w"])
        self.fill.data.color = fill["color"]
        self.fill.data.shadow_soft_size = float(fill.get("radius_m", 0.05))
        self.background.inputs["Color"].default_value = (*view["world"], 1.0)
        self.background.inputs["Strength"].default_value = 1.0

    def render(self, req: dict[str, Any]) -> dict[str, Any]:
        self._clear()
        try:
            for i, m in enumerate(req.get("meshes", [])):
                self._place(f"mesh-{i:04d}", self._mesh(m["obj"]), m["T_world"], m["roughness"], m["specular"])
            for i, b in enumerate(req.get("boxes", [])):
                mesh = self._box_mesh(b["half_extents"])
                mesh.materials.append(self._box_material(b["color"]))
                self._place(f"box-{i:04d}", mesh, b["T_world"], b["roughness"], b["specular"])
            self._camera(req["camera"], req["settings"])
            flip = _matrix([1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1])  # OpenCV camera axes -> Blender's
            seconds = []
            for view in req["views"]:
                t0 = time.perf_counter()
                self.camera.matrix_world = _matrix(view["T_world_cam"]) @ flip
                self._lights(view)
                self.scene.cycles.seed = int(view["seed"])
                self.scene.render.filepath = view["out"]
                self.bpy.ops.render.render(write_still=True)
                if not os.path.isfile(view["out"]):
                    raise RuntimeError(f"Cycles wrote no image to {view['out']}")
                seconds.append(time.perf_counter() - t0)
            return {"ok": True, "seconds": seconds}
        finally:
            self._clear()


def _linear(c: float) -> float:
    """An sRGB colour component (what the configuration's colours are) as Blender's linear one."""
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def _aim(position: list[float], target: list[float]) -> Any:
    """The rotation that points a light's -z from `position` at `target`."""
    from mathutils import Vector

    d = Vector(target) - Vector(position)
    if d.length < 1e-9:
        d = Vector((0.0, 0.0, -1.0))
    return d.to_track_quat("-Z", "Y").to_euler()


def _watch_parent(parent: int) -> None:
    """Exit when the worker that started this process is gone (its pipe may stay open in a fork),
    removing the scratch folder the worker made for it (this process's working folder), which a
    worker killed with -9 could not remove."""
    while True:
        if os.getppid() != parent:
            folder = os.getcwd()
            if os.path.basename(folder).startswith(SCRATCH_PREFIX):
                shutil.rmtree(folder, ignore_errors=True)
            os._exit(3)
        time.sleep(1.0)


def main() -> int:
    replies = os.fdopen(os.dup(1), "wb")  # the reply channel; Blender's own output goes to stderr
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    requests = sys.stdin.buffer
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    try:
        drawer = SceneDrawer()
    except Exception:  # noqa: BLE001 - told to the worker, which raises it
        write_message(replies, {"ok": False, "error": traceback.format_exc()})
        return 1
    import bpy

    write_message(replies, {"ok": True, "blender": bpy.app.version_string})
    while True:
        req = read_message(requests)
        if req is None or req.get("op") == "quit":
            if req is not None:
                write_message(replies, {"ok": True})
            return 0
        try:
            if req.get("op") != "render":
                raise ValueError(f"unknown op {req.get('op')!r}")
            reply = drawer.render(req)
        except Exception:  # noqa: BLE001 - the worker fails or retries the job with this text
            reply = {"ok": False, "error": traceback.format_exc(limit=6)}
        write_message(replies, reply)


if __name__ == "__main__":
    sys.exit(main())
