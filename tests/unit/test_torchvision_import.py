"""The detector package loads torchvision without torch._dynamo (factory.backends.detector's
stand-in), inference works without it, and training still gets the real torch._dynamo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
import torch
from factory.backends.detector.model import build_detector
report = {"dynamo_after_import": "torch._dynamo" in sys.modules}
torch.manual_seed(0)
model = build_detector("efficientnet_lite0_fpn", 3, min_size=96, max_size=128).eval()
with torch.no_grad():
    out = model([torch.rand(3, 96, 128)])
report["inference_keys"] = sorted(out[0])
report["dynamo_after_inference"] = "torch._dynamo" in sys.modules
ra = sys.modules["torchvision.ops.roi_align"]
report["stand_in_answers"] = bool(ra.is_compile_supported("cpu"))
opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.01)
model.train()
loss = sum(model([torch.rand(3, 96, 128)], [{"boxes": torch.tensor([[10.0, 10.0, 60.0, 60.0]]), "labels": torch.tensor([1])}]).values())
loss.backward()
opt.step()
import torch._dynamo.utils as real
report["real_dynamo_after_training"] = "torch._dynamo" in sys.modules and hasattr(real, "counters")
print(json.dumps(report))
"""


def test_torchvision_loads_without_the_compiler_and_training_gets_it() -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report == {"dynamo_after_import": False, "inference_keys": ["boxes", "labels", "scores"],
                      "dynamo_after_inference": False, "stand_in_answers": True, "real_dynamo_after_training": True}, report
