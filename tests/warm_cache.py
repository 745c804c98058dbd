"""Prepare the models the suite uses into the shared cache (PHYSIM_CACHE) before the test
processes start: each model's pybullet asset, its decimated render and label meshes. Without
it, on a fresh clone, every test process and every worker process it starts that meets a model
first prepares it at the same time as the others (the LM-O scans take seconds each).

`python tests/warm_cache.py K N`: the models with index k mod N == K (a share for one process);
the last share also compiles the registration search's numba kernel into its cache."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BUILTINS = ("duck", "mug", "lego", "jenga", "soccerball", "teddy", "random_000", "random_001")


def specs() -> list:
    from factory.scene.builtins import builtin_object
    from factory.scene.load import load_config

    out, seen = [], set()
    for path in sorted((ROOT / "examples").glob("*.toml")):
        cfg = load_config(path)
        for o in (*cfg.objects, *cfg.distractors.specs):
            out.append((o, cfg.render.render_mesh_tolerance_mm, cfg.render.label_mesh_tolerance_mm))
    for name in BUILTINS:
        out.append((builtin_object(name), 0.5, 0.3))
    unique = []
    for s in out:
        if s[0] not in seen:
            seen.add(s[0])
            unique.append(s)
    return unique


def warm(share: int, shares: int) -> None:
    from factory.scene.meshes import label_raster_mesh, prepare_asset, render_visual_obj

    for k, (spec, render_tol, label_tol) in enumerate(specs()):
        if k % shares == share:
            asset = prepare_asset(spec)
            render_visual_obj(asset, render_tol)
            label_raster_mesh(asset, label_tol)
    if share == shares - 1:
        compile_kernels()


def compile_kernels() -> None:
    """The registration search's compiled key, climb, fits, ICP, k-d tree and caster (numba), compiled once into its cache beside the
    module, so that the test processes and their register workers load it instead of each
    compiling it (4 s)."""
    import numpy as np

    from factory.backends.register.estimate import _agreement, _climb_kernel

    view = (np.zeros((3, 1)), np.zeros((3, 1)), np.eye(4)[None], np.eye(3)[None], np.zeros((1, 2, 2), np.float32), np.zeros(1, bool),
            np.zeros((1, 4)))
    _agreement(*view, np.eye(4), 0.01, 0.01, np.eye(4), np.zeros(0))
    _climb_kernel(*view, 0.01, 0.01, np.eye(4), np.zeros(0), np.eye(4), 0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros((1, 2)), 1)
    from factory.backends.register.methods import _kabsch_many, _kabsch_matched, _moved

    _moved(np.eye(4), np.zeros((3, 3)))
    _kabsch_matched(np.eye(3), np.eye(3), np.arange(3))
    _kabsch_many(np.eye(3)[None], np.eye(3)[None])
    from factory.backends.register.methods import Model, Registration
    from factory.backends.register.projection import Caster, project

    pts = np.random.default_rng(0).normal(size=(40, 3)) * 0.05
    reg = Registration(Model("warm", pts, pts / np.linalg.norm(pts, axis=1, keepdims=True), np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.2), 0.005)
    reg.settle(pts, np.eye(4))  # the k-d tree's build and query, and settle
    reg.icp(pts, np.eye(4))  # ICP over the tree
    box = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], float) * 0.05
    caster = Caster(Model("tri", box, np.zeros((3, 3)), box, np.array([[0, 1, 2]], np.int64), 0.1))
    T = np.eye(4)
    T[2, 3] = 0.5
    project(caster, np.array([[50.0, 0, 8], [0, 50.0, 8], [0, 0, 1]]), np.eye(4), T, np.ones((16, 16), np.float32), 0.01)  # the caster


if __name__ == "__main__":
    warm(int(sys.argv[1]), int(sys.argv[2]))
