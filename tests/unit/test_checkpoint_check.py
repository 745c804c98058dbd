"""The checkpoint check at acceptance is torch's own weights-only loader: pickles that hide a call
from an opcode scanner (names fetched from the memo, a `torch.` prefix that is not a tensor
rebuilder) are refused, and the checkpoints the trainer writes are accepted. The crafted
pickles name harmless callables (os.getcwd, torch.hub.load with no arguments) and are never
unpickled here."""

from __future__ import annotations

import io
import re
import zipfile

import pytest

from factory.errors import DecodeError
from factory.pipelines.generate import check_checkpoint
from factory.queue.jobs import JobRow

torch = pytest.importorskip("torch")

ROW = JobRow("train-000007", "train", 0, 0, b"", "leased", 1, None, None)


def _text(s: str) -> bytes:
    raw = s.encode()
    return b"X" + len(raw).to_bytes(4, "little") + raw  # BINUNICODE, as torch's protocol-2 pickles write strings


def _memo_bypass(module: str, name: str) -> bytes:
    """`module.name()` with both names memoized (BINPUT) and fetched back (BINGET) just before
    STACK_GLOBAL, after two decoy strings ("torch", "Tensor"): the last two strings an opcode
    scanner saw are not the ones the global is made of. The strings go into a list, so every
    opcode but STACK_GLOBAL is one torch's loader reads."""
    return (b"\x80\x02]("  # PROTO 2, EMPTY_LIST, MARK
            + _text(module) + b"q\x00" + _text(name) + b"q\x01"  # BINPUT 0 and 1
            + _text("torch") + _text("Tensor") + b"e"  # decoys, APPENDS
            + b"h\x00h\x01\x93"  # BINGET 0, BINGET 1, STACK_GLOBAL
            + b")R\x86.")  # EMPTY_TUPLE, REDUCE, TUPLE2, STOP


def _global(module: str, name: str) -> bytes:
    """`module.name()` named by GLOBAL, the way torch.save's protocol-2 pickles name the tensor
    rebuilders (`torch._utils _rebuild_tensor_v2`)."""
    return b"\x80\x02c" + f"{module}\n{name}\n".encode() + b")R."


def _real_checkpoint() -> bytes:
    """What the train handler sends: a state dict, its args and classes, saved with torch."""
    buf = io.BytesIO()
    torch.save({"model": {"backbone.w": torch.randn(4, 3), "head.b": torch.zeros(2, dtype=torch.float64)},
                "args": {"arch": "fasterrcnn_mobilenet_v3_large_fpn", "min_size": 320, "max_size": 512},
                "classes": ["duck", "can"], "step": 5, "loss": 0.25}, buf)
    return buf.getvalue()


def _with_data_pkl(archive: bytes, pickle_bytes: bytes) -> bytes:
    """A torch.save archive with its `*/data.pkl` member replaced, every other member kept."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(archive)) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        names = src.namelist()
        assert sum(n.endswith("/data.pkl") for n in names) == 1
        for info in src.infolist():
            dst.writestr(info.filename, pickle_bytes if info.filename.endswith("/data.pkl") else src.read(info.filename))
    return out.getvalue()


def test_the_trainers_checkpoint_is_accepted() -> None:
    check_checkpoint(ROW, _real_checkpoint())


def test_the_rewritten_archive_is_still_a_torch_archive() -> None:
    """The test's own tool: an archive rewritten with the real pickle loads like the original."""
    real = _real_checkpoint()
    with zipfile.ZipFile(io.BytesIO(real)) as z:
        pkl = z.read(next(n for n in z.namelist() if n.endswith("/data.pkl")))
    loaded = torch.load(io.BytesIO(_with_data_pkl(real, pkl)), weights_only=True, map_location="cpu")
    assert loaded["classes"] == ["duck", "can"] and loaded["model"]["backbone.w"].shape == (4, 3)
    check_checkpoint(ROW, _with_data_pkl(real, pkl))


@pytest.mark.parametrize("pickle_bytes", [_memo_bypass("os", "getcwd"), _memo_bypass("builtins", "print"),
                                          _memo_bypass("os", "system")], ids=["os.getcwd", "builtins.print", "os.system"])
def test_a_global_fetched_from_the_memo_is_refused(pickle_bytes: bytes) -> None:
    """torch's loader has no STACK_GLOBAL at all: refused whatever the memo holds."""
    with pytest.raises(DecodeError, match=r"train-000007: checkpoint refused .*Unsupported operand 147"):
        check_checkpoint(ROW, _with_data_pkl(_real_checkpoint(), pickle_bytes))


@pytest.mark.parametrize(("module", "name", "named"), [("torch.hub", "load", "torch.hub.load"), ("os", "getcwd", "os.getcwd"),
                                                     ("builtins", "print", "print")], ids=["torch.hub.load", "os.getcwd", "print"])
def test_a_global_that_is_not_a_tensor_rebuilder_is_refused(module: str, name: str, named: str) -> None:
    """`torch.` as a prefix is no licence: torch.hub.load is refused like os.getcwd."""
    with pytest.raises(DecodeError, match=rf"train-000007: checkpoint refused .*GLOBAL {re.escape(named)}\b"):
        check_checkpoint(ROW, _with_data_pkl(_real_checkpoint(), _global(module, name)))


def test_torch_hub_load_from_the_memo_is_refused() -> None:
    with pytest.raises(DecodeError, match=r"train-000007: checkpoint refused"):
        check_checkpoint(ROW, _with_data_pkl(_real_checkpoint(), _memo_bypass("torch.hub", "load")))


def test_a_weights_only_pickle_that_is_not_a_checkpoint_is_refused() -> None:
    """Plain data torch would load, but not the dict a detector is built from: stored, it could
    never be loaded as a model."""
    buf = io.BytesIO()
    torch.save([torch.zeros(2)], buf)
    with pytest.raises(DecodeError, match=r"train-000007.*model, args and classes"):
        check_checkpoint(ROW, buf.getvalue())
