"""Export benchmark (run on demand; prints JSON): views/s of `factory export bop` and
`factory export yolo` (boxes, and --segments) on a run, by default a small run of the tabletop
example made here in-process (N scenes x 4 views at 640x480, settled and rendered, no queue).

    python tests/bench/bench_export.py [--scenes 6] [--run RUN]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from run_in_process import write_rendered_run  # noqa: E402

from factory.experiments.export_bop import export_bop  # noqa: E402
from factory.experiments.export_yolo import export_yolo  # noqa: E402


def make_run(folder: Path, scenes: int) -> float:
    """A tabletop run of `scenes` scenes written in-process; returns the seconds it took."""
    from factory.backends.render.renderer import Renderer
    from factory.scene.load import load_config

    t0 = time.perf_counter()
    cfg = load_config(ROOT / "examples" / "tabletop.toml", overrides={"num_scenes": scenes})
    with Renderer(cfg.render.backend) as renderer:
        write_rendered_run(folder, cfg, renderer)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=6, help="scenes of the run made here")
    ap.add_argument("--run", help="export this run instead of making one")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out: dict[str, object] = {}
        if args.run:
            run = Path(args.run)
        else:
            run = Path(tmp) / "run"
            out["make_run_s"] = round(make_run(run, args.scenes), 2)
        for name, export in (("bop", lambda o: export_bop(run, o)), ("yolo", lambda o: export_yolo(run, o)),
                             ("yolo_segments", lambda o: export_yolo(run, o, segments=True))):
            res = export(Path(tmp) / name)
            out[name] = {"views": res["views"], "objects": res["objects"], "seconds": round(res["seconds"], 3),
                         "views_per_s": round(res["views_per_s"], 1)}
            if "models_seconds" in res:  # (once per export: reading and writing the models)
                views_s = res["seconds"] - res["models_seconds"]
                out[name].update(models_seconds=round(res["models_seconds"], 3), views_per_s_after_models=round(res["views"] / views_s, 1))
        print(json.dumps({"run": str(args.run or f"tabletop x {args.scenes} scenes (made here)"), **out}))


if __name__ == "__main__":
    main()
