"""The piecewise safetensors reader/writer the merge streams through."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic.safetensors_io import SafetensorsFile, StreamingWriter, TensorSpec, data_order


def test_writer_round_trip_in_pieces(tmp_path):
    tensors = {"a": torch.randn(5, 3), "b": torch.arange(7, dtype=torch.int64), "c": torch.randn(4).to(torch.bfloat16),
               "d": torch.tensor(2.5), "e": torch.zeros(0, 2, dtype=torch.float64), "f": torch.tensor([True, False, True])}
    specs = data_order([TensorSpec(k, {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.bfloat16: "BF16",
                                       torch.bool: "BOOL"}[t.dtype], tuple(t.shape)) for k, t in tensors.items()])
    w = StreamingWriter(tmp_path / "x.safetensors", specs, {"format": "pt"})
    for spec in w.specs:
        flat = tensors[spec.name].reshape(-1)
        for i in range(0, max(flat.numel(), 1), 2):  # two elements at a time (an empty tensor: one empty piece)
            w.write(flat[i:i + 2])
    w.close()
    back = load_file(str(tmp_path / "x.safetensors"))
    assert back.keys() == tensors.keys()
    assert all(torch.equal(back[k], tensors[k]) for k in tensors)
    f = SafetensorsFile(tmp_path / "x.safetensors")
    assert f.metadata == {"format": "pt"}
    assert torch.equal(f.view_flat("a", 3, 9), tensors["a"].reshape(-1)[3:9])
    assert torch.equal(f.read("c"), tensors["c"])
    f.release("a")
    assert torch.equal(f.read_flat("a"), tensors["a"].reshape(-1))  # released pages read back fine
    f.close()


def test_writer_refuses_wrong_data(tmp_path):
    w = StreamingWriter(tmp_path / "y.safetensors", [TensorSpec("a", "F32", (2,))])
    with pytest.raises(ValueError, match="'a' is F32"):
        w.write(torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="more than its 8 bytes"):
        w.write(torch.zeros(3))
    w.write(torch.zeros(1))
    with pytest.raises(ValueError, match="not fully written"):
        w.close()


def test_reader_names_the_bad_file(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(ValueError, match="bad.safetensors: not a valid safetensors file"):
        SafetensorsFile(bad)
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        SafetensorsFile(tmp_path / "missing.safetensors")
    save_file({"x": torch.ones(2)}, str(tmp_path / "ok.safetensors"))
    assert SafetensorsFile(tmp_path / "ok.safetensors").tensors["x"].shape == (2,)
