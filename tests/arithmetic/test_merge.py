"""Streaming merge: exactness, formats, sharding, bad input, atomicity."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from chi0.arithmetic.checkpoint import open_checkpoint
from chi0.arithmetic.merge import merge_checkpoints, merge_naive, normalize_weights, ties_mix


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    ck = open_checkpoint(path)
    out: dict[str, torch.Tensor] = {}
    for name in ck.weight_files:
        out.update(load_file(str(ck.root / name)))
    return out


def test_one_hot_reproduces_candidate_bit_exactly(chi0_candidates, tmp_path):
    for k in range(3):
        weights = [float(i == k) for i in range(3)]
        out = merge_checkpoints(chi0_candidates, weights, tmp_path / f"onehot{k}", chunk_elements=16).out
        merged, cand = load_weights(out), load_weights(chi0_candidates[k])
        assert merged.keys() == cand.keys()
        for key, t in cand.items():
            assert merged[key].dtype == t.dtype
            assert merged[key].view(-1).view(torch.uint8).tolist() == t.view(-1).view(torch.uint8).tolist(), key
        stats_m = load_file(str(out / "stats.safetensors"))
        stats_c = load_file(str(chi0_candidates[k] / "stats.safetensors"))
        assert all(torch.equal(stats_m[s], stats_c[s]) for s in stats_c)


def test_output_keeps_first_candidate_layout_and_copies_files(chi0_candidates, tmp_path):
    res = merge_checkpoints(chi0_candidates[::-1], [1, 2, 3], tmp_path / "m")  # first is the 2-shard one
    assert (tmp_path / "m" / "model.safetensors.index.json").is_file()
    index = json.loads((tmp_path / "m" / "model.safetensors.index.json").read_text())
    src = json.loads((chi0_candidates[2] / "model.safetensors.index.json").read_text())
    assert index["weight_map"] == src["weight_map"]
    assert index["metadata"]["total_size"] == sum(t.numel() * t.element_size()
                                                  for t in load_weights(chi0_candidates[0]).values())
    assert (tmp_path / "m" / "notes.txt").read_text() == "copied from the first candidate\n"
    assert json.loads((tmp_path / "m" / "config.json").read_text())["chi0_checkpoint"] == 1
    assert open_checkpoint(tmp_path / "m").format == "chi0"
    assert res.copied_tensors == 2 and res.mixed_tensors == 7 + 8  # weights' floats + 8 stats


def test_merge_writes_its_own_provenance_not_a_candidates_training_files(chi0_candidates, tmp_path):
    for name in ("train_result.json", "loss_curve.png", "train_log.jsonl"):
        (chi0_candidates[0] / name).write_text("candidate 0's training run\n")
    res = merge_checkpoints(chi0_candidates, [1, 1, 2], tmp_path / "m")
    out = tmp_path / "m"
    assert not any((out / n).exists() for n in ("train_result.json", "loss_curve.png", "train_log.jsonl"))
    prov = json.loads((out / "merge_result.json").read_text())
    assert prov["candidates"] == [str(c) for c in chi0_candidates]
    assert prov["alpha"] == pytest.approx([0.25, 0.25, 0.5]) and prov["method"] == "linear"
    assert "merge_result.json" in res.files and "notes.txt" in res.copied_files


def test_streaming_equals_naive_exactly(chi0_candidates, tmp_path):
    weights = [0.2, 0.5, 0.3]
    stream = merge_checkpoints(chi0_candidates, weights, tmp_path / "s", chunk_elements=25).out
    naive = merge_naive(chi0_candidates, weights, tmp_path / "n")
    a, b = load_weights(stream), load_weights(naive)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    sa, sb = load_file(str(stream / "stats.safetensors")), load_file(str(naive / "stats.safetensors"))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # and both are the float64 mix, rounded once, not e.g. a float32 or bfloat16 accumulation
    cands = [load_weights(c) for c in chi0_candidates]
    ref = sum(w * c["dec.weight"].double() for w, c in zip(weights, cands))
    assert torch.equal(a["dec.weight"], ref.to(torch.bfloat16))
    assert torch.equal(a["steps"], cands[0]["steps"]) and torch.equal(a["mask"], cands[0]["mask"])


def test_resharding_by_size(chi0_candidates, tmp_path):
    out = merge_checkpoints(chi0_candidates, [1, 1, 1], tmp_path / "r", max_shard_bytes=3000).out
    shards = sorted(p.name for p in out.glob("model-*.safetensors"))
    assert len(shards) >= 3
    index = json.loads((out / "model.safetensors.index.json").read_text())
    assert sorted(set(index["weight_map"].values())) == shards
    single = merge_checkpoints(chi0_candidates, [1, 1, 1], tmp_path / "one").out
    a, b = load_weights(out), load_weights(single)
    assert all(torch.equal(a[k], b[k]) for k in b)


def test_average_of_lerobot_fixtures_is_the_tensor_mean(lerobot_fixtures, tmp_path):
    a_dir, b_dir = lerobot_fixtures / "act_tiny", lerobot_fixtures / "act_tiny_b"
    out = merge_checkpoints([a_dir, b_dir], [1, 1], tmp_path / "avg").out
    assert open_checkpoint(out).format == "lerobot"
    a, b = load_file(str(a_dir / "model.safetensors")), load_file(str(b_dir / "model.safetensors"))
    m = load_file(str(out / "model.safetensors"))
    assert m.keys() == a.keys() and len(m) == 42
    for k in a:
        assert torch.equal(m[k], ((a[k].double() + b[k].double()) / 2).to(a[k].dtype)), k
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the fixtures do differ
    for name in ("policy_preprocessor_step_3_normalizer_processor.safetensors",
                 "policy_postprocessor_step_0_unnormalizer_processor.safetensors"):
        sa, sm = load_file(str(a_dir / name)), load_file(str(out / name))
        assert sa.keys() == sm.keys() and all(torch.equal(sa[k], sm[k]) for k in sa)  # same stats in both
    for name in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (out / name).read_bytes() == (a_dir / name).read_bytes()


def test_bare_safetensors_files(tmp_path, tensors_fn):
    paths = []
    for i in range(2):
        p = tmp_path / f"sd{i}.safetensors"
        save_file(tensors_fn(i), str(p))
        paths.append(p)
    out = merge_checkpoints(paths, [3, 1], tmp_path / "merged.safetensors").out
    assert out.is_file()
    m, a, b = load_file(str(out)), load_file(str(paths[0])), load_file(str(paths[1]))
    expect = (0.75 * a["enc.weight"].double() + 0.25 * b["enc.weight"].double()).float()
    assert torch.equal(m["enc.weight"], expect)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("weights", [[1, -1, 1], [math.nan, 1, 1], [0, 0, 0], [1, 1], [math.inf, 1, 1]])
def test_bad_weights_are_refused(chi0_candidates, tmp_path, weights):
    with pytest.raises(ValueError, match="weights"):
        merge_checkpoints(chi0_candidates, weights, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_normalize_weights():
    assert normalize_weights([1, 3], 2).tolist() == [0.25, 0.75]


def _variant(tmp_path, write_chi0_fn, tensors_fn, name, change):
    t = tensors_fn(7)
    change(t)
    return write_chi0_fn(tmp_path / name, t)


def test_different_keys_shapes_dtypes_name_tensor_and_files(chi0_candidates, tmp_path, write_chi0_fn, tensors_fn):
    good = chi0_candidates[0]
    cases = {
        "missing": (lambda t: t.pop("dec.scale"), "tensor 'dec.scale' is in {good}/model.safetensors but not in {bad}"),
        "extra": (lambda t: t.update({"zzz": torch.ones(2)}), "tensor 'zzz' is in {bad}/model.safetensors but not in {good}"),
        "shape": (lambda t: t.update({"enc.bias": torch.ones(24)}),
                  "tensor 'enc.bias' has shape [23] in {good}/model.safetensors but [24] in {bad}/model.safetensors"),
        "dtype": (lambda t: t.update({"enc.bias": torch.ones(23, dtype=torch.float16)}),
                  "tensor 'enc.bias' has dtype F32 in {good}/model.safetensors but F16 in {bad}/model.safetensors"),
    }
    for name, (change, expected) in cases.items():
        bad = _variant(tmp_path, write_chi0_fn, tensors_fn, name, change)
        with pytest.raises(ValueError) as info:
            merge_checkpoints([good, bad], [1, 1], tmp_path / f"out_{name}")
        assert expected.format(good=good, bad=bad) in str(info.value)
        assert not (tmp_path / f"out_{name}").exists()


def test_integer_mismatch_fails_mid_merge_and_leaves_nothing(chi0_candidates, tmp_path, write_chi0_fn, tensors_fn):
    other = write_chi0_fn(tmp_path / "other_int", tensors_fn(5, int_seed=99))
    parent = tmp_path / "outs"
    parent.mkdir()
    # 'steps' and 'mask' both differ; threads or not, the error names the first in file order
    for workers in (1, 4, 4, 4):
        with pytest.raises(ValueError, match=r"'steps'.*differs") as info:
            merge_checkpoints([chi0_candidates[0], other], [1, 1], parent / "merged", workers=workers,
                              chunk_elements=1)
        assert str(chi0_candidates[0]) in str(info.value) and str(other) in str(info.value)
        assert list(parent.iterdir()) == []  # no partial checkpoint, no temp folder


def test_existing_output_is_kept_on_failure(chi0_candidates, tmp_path, write_chi0_fn, tensors_fn):
    out = merge_checkpoints(chi0_candidates, [1, 1, 1], tmp_path / "m").out
    before = load_weights(out)
    other = write_chi0_fn(tmp_path / "other_int", tensors_fn(5, int_seed=99))
    with pytest.raises(ValueError):
        merge_checkpoints([chi0_candidates[0], other], [1, 1], out, overwrite=True)
    after = load_weights(out)
    assert all(torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(FileExistsError):
        merge_checkpoints(chi0_candidates, [1, 1, 1], out)


def test_task_arithmetic_and_ties(chi0_candidates, tmp_path):
    base = chi0_candidates[0]
    lin = load_weights(merge_checkpoints(chi0_candidates[1:], [1, 1], tmp_path / "lin").out)
    ta = load_weights(merge_checkpoints(chi0_candidates[1:], [1, 1], tmp_path / "ta", method="task_arithmetic",
                                        base=base, scale=1.0).out)
    for k in lin:  # λ = 1 with normalised α is the plain weighted average (up to float64 rounding)
        torch.testing.assert_close(ta[k].double(), lin[k].double(), rtol=1e-2, atol=1e-2)
    b, c1, c2 = (load_weights(p) for p in chi0_candidates)
    ta2 = load_weights(merge_checkpoints(chi0_candidates[1:], [1, 1], tmp_path / "ta2", method="task_arithmetic",
                                         base=base, scale=2.0).out)
    expect = b["enc.weight"].double() + 2 * (0.5 * c1["enc.weight"].double() + 0.5 * c2["enc.weight"].double()
                                              - b["enc.weight"].double())
    torch.testing.assert_close(ta2["enc.weight"].double(), expect, rtol=0, atol=1e-6)
    ties = load_weights(merge_checkpoints(chi0_candidates[1:], [1, 1], tmp_path / "ties", method="ties",
                                          base=base, density=0.5).out)
    assert ties.keys() == lin.keys() and torch.equal(ties["steps"], b["steps"])
    with pytest.raises(ValueError, match="base"):
        merge_checkpoints(chi0_candidates[1:], [1, 1], tmp_path / "nobase", method="ties")


def test_ties_on_a_hand_computed_case():
    base = torch.zeros(3)
    t1, t2 = torch.tensor([1.0, -2.0, 3.0]), torch.tensor([2.0, 1.0, -0.5])
    # density 1: elected signs (+, -, +); element 0 both agree -> mean 1.5; 1 and 2 only t1 agrees
    assert ties_mix(base, [t1, t2], [0.5, 0.5], 1.0, 1.0, torch.float32).tolist() == [1.5, -2.0, 3.0]
    # density 2/3: t1 keeps [0, -2, 3], t2 keeps [2, 1, 0] -> (2, -2, 3)
    assert ties_mix(base, [t1, t2], [0.5, 0.5], 1.0, 2 / 3, torch.float32).tolist() == [2.0, -2.0, 3.0]


def test_parallel_workers_write_the_same_bytes(chi0_candidates, tmp_path):
    # several files, and pieces of 4 elements so one tensor is split over several thread jobs
    kw = {"max_shard_bytes": 2000, "chunk_elements": 4}
    one = merge_checkpoints(chi0_candidates, [0.1, 0.6, 0.3], tmp_path / "w1", workers=1, **kw).out
    many = merge_checkpoints(chi0_candidates, [0.1, 0.6, 0.3], tmp_path / "w4", workers=4, **kw)
    assert many.workers == 4
    files = sorted(p.name for p in one.glob("*.safetensors"))
    assert len(files) > 3 and files == sorted(p.name for p in many.out.glob("*.safetensors"))
    assert all((one / f).read_bytes() == (many.out / f).read_bytes() for f in files)
    whole = merge_checkpoints(chi0_candidates, [0.1, 0.6, 0.3], tmp_path / "big", workers=1,
                              max_shard_bytes=2000, chunk_elements=10**6).out
    assert all((one / f).read_bytes() == (whole / f).read_bytes() for f in files)  # piece size changes nothing


def test_float32_accumulation_is_used_when_asked(chi0_candidates, tmp_path):
    w = [0.3, 0.7]
    r32 = merge_checkpoints(chi0_candidates[:2], w, tmp_path / "f32", accumulate="float32", chunk_elements=7)
    assert r32.accumulate == "float32"
    m32 = load_weights(r32.out)
    m64 = load_weights(merge_checkpoints(chi0_candidates[:2], w, tmp_path / "f64").out)
    a, b = (load_weights(c)["enc.weight"] for c in chi0_candidates[:2])
    a0, a1 = torch.tensor(0.3, dtype=torch.float32), torch.tensor(0.7, dtype=torch.float32)
    assert torch.equal(m32["enc.weight"], a * a0 + b * a1)  # float32 products, float32 sum
    assert torch.equal(m64["enc.weight"], (0.3 * a.double() + 0.7 * b.double()).float())
    assert not torch.equal(m32["enc.weight"], m64["enc.weight"])  # the two accumulations do differ
    assert torch.equal(load_weights(merge_naive(chi0_candidates[:2], w, tmp_path / "n32", accumulate="float32"))
                       ["enc.weight"], m32["enc.weight"])
    with pytest.raises(ValueError, match="accumulate: expected one of"):
        merge_checkpoints(chi0_candidates[:2], w, tmp_path / "bad", accumulate="float16")
    assert not (tmp_path / "bad").exists()
