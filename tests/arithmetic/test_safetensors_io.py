"""The piecewise safetensors reader/writer the merge streams through."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic.safetensors_io import PositionalWriter, SafetensorsFile, TensorSpec, data_order


def test_writer_round_trip_in_pieces_out_of_order(tmp_path):
    tensors = {"a": torch.randn(5, 3), "b": torch.arange(7, dtype=torch.int64), "c": torch.randn(4).to(torch.bfloat16),
               "d": torch.tensor(2.5), "e": torch.zeros(0, 2, dtype=torch.float64), "f": torch.tensor([True, False, True])}
    specs = data_order([TensorSpec(k, {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.bfloat16: "BF16",
                                       torch.bool: "BOOL"}[t.dtype], tuple(t.shape)) for k, t in tensors.items()])
    w = PositionalWriter(tmp_path / "x.safetensors", specs, {"format": "pt"})
    pieces = [(spec.name, i) for spec in w.specs for i in range(0, tensors[spec.name].numel(), 2)]
    for name, i in reversed(pieces):  # two elements at a time, last piece first
        w.write_at(name, i, tensors[name].reshape(-1)[i:i + 2])
    w.close()
    back = load_file(str(tmp_path / "x.safetensors"))
    assert back.keys() == tensors.keys()
    assert all(torch.equal(back[k], tensors[k]) for k in tensors)
    f = SafetensorsFile(tmp_path / "x.safetensors")
    assert f.metadata == {"format": "pt"}
    buf = torch.empty(64, dtype=torch.uint8)
    assert torch.equal(f.read_into("a", 3, 9, buf), tensors["a"].reshape(-1)[3:9])
    assert torch.equal(f.read_into("c", 1, 3, buf), tensors["c"][1:3])
    assert torch.equal(f.read("c"), tensors["c"])
    assert torch.equal(f.read_flat("a"), tensors["a"].reshape(-1))
    f.close()


def test_writer_refuses_wrong_data(tmp_path):
    w = PositionalWriter(tmp_path / "y.safetensors", [TensorSpec("a", "F32", (2,))])
    with pytest.raises(ValueError, match="'a' is F32"):
        w.write_at("a", 0, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="beyond its 8 bytes"):
        w.write_at("a", 0, torch.zeros(3))
    with pytest.raises(ValueError, match="'z' is not in the header"):
        w.write_at("z", 0, torch.zeros(1))
    w.write_at("a", 1, torch.zeros(1))
    with pytest.raises(ValueError, match="'a' got 4 of its 8 bytes"):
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


def test_mapped_tensors_equal_the_file_and_outlive_close(tmp_path):
    tensors = {"w": torch.randn(4, 3), "h": torch.randn(5).to(torch.bfloat16), "n": torch.arange(3),
               "e": torch.zeros(0, 2)}
    save_file(tensors, str(tmp_path / "m.safetensors"))
    f = SafetensorsFile(tmp_path / "m.safetensors")
    mapped = f.mapped()
    f.close()
    assert mapped.keys() == tensors.keys()
    for k, t in tensors.items():
        assert mapped[k].dtype == t.dtype and torch.equal(mapped[k], t), k
