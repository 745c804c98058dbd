"""The Faster R-CNN detector: backbones, model, training data, the train/predict engine, checkpoints, evaluation."""

import sys
import types


def _import_torchvision() -> None:
    """torchvision, without loading torch._dynamo (the compiler, several seconds of imports that
    eager inference never uses): torchvision.ops.roi_align imports only `is_compile_supported`
    from torch._dynamo.utils, at import time, and calls it only where torchvision's compiled ops
    are missing. While torchvision loads, that name resolves to a stand-in that imports the real
    function on its first call; the stand-in is gone once torchvision is loaded, so torch._dynamo
    itself still imports as usual (training does: torch's optimizers load it on first use)."""
    name = "torch._dynamo.utils"
    if "torchvision" in sys.modules or name in sys.modules:
        return
    import torch  # noqa: F401 - the real torch first

    stand_in = types.ModuleType(name)

    def is_compile_supported(device_type: object) -> object:
        from torch._dynamo.utils import is_compile_supported as real

        return real(device_type)

    stand_in.is_compile_supported = is_compile_supported  # type: ignore[attr-defined]
    sys.modules[name] = stand_in
    try:
        import torchvision  # noqa: F401
        import torchvision.models.detection  # noqa: F401
    finally:
        if sys.modules.get(name) is stand_in:
            del sys.modules[name]


_import_torchvision()
