"""Model Arithmetic on openpi JAX checkpoints: step folders whose params/ orbax itself wrote (issue 28 §1)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

jax = pytest.importorskip("jax", reason="the optional extra chi0[jax] is not installed")
ocp = pytest.importorskip("orbax.checkpoint", reason="the optional extra chi0[jax] is not installed")
import jax.numpy as jnp  # noqa: E402
import ml_dtypes  # noqa: E402

from chi0.arithmetic import MergeConfig, merge_checkpoints, run_merge  # noqa: E402
from chi0.arithmetic.jax_loss import build_orbax_problem, hook_keypath  # noqa: E402
from chi0.arithmetic.orbax_io import (  # noqa: E402
    merge_orbax_checkpoints,
    merge_orbax_naive,
    open_orbax,
    open_orbax_candidates,
)
from chi0.cli.main import main  # noqa: E402

HOOK = Path(__file__).with_name("hook_jax.py")
S, A = 4, 3
W_TRUE = (np.arange(A * S, dtype=np.float32).reshape(A, S) / 10 - 0.5).T  # [S, A]: action = state @ W_TRUE
BF16 = np.dtype(ml_dtypes.bfloat16)
SIZES = (0.05, 0.4, 1.0)  # how far each candidate's action_in_proj is from the truth: candidate 0 is best


def openpi_tree(seed: int, size: float) -> dict:
    """A small tree shaped like openpi's π0 params: bf16 PaliGemma layers, fp32 projections."""
    rng = np.random.default_rng(seed)
    bf = lambda *shape, scale=1.0: (scale * rng.standard_normal(shape)).astype(BF16)  # noqa: E731
    f32 = lambda *shape, scale=1.0: (scale * rng.standard_normal(shape)).astype(np.float32)  # noqa: E731
    return {"params": {
        "PaliGemma": {
            "img": {"embedding": {"kernel": bf(3, 3, 3, 8)}},
            "llm": {"embedder": {"input_embedding": bf(37, 8)},
                    "layers": {"attn": {"q_einsum": {"w": bf(2, 4, 8, 5)}},
                               "mlp": {"linear": bf(S, S, scale=0.02)},
                               "pre_attention_norm": {"scale": f32(2, 8)}}}},
        "action_in_proj": {"kernel": (W_TRUE + size * rng.standard_normal((S, A))).astype(np.float32),
                           "bias": f32(A, scale=0.1 * size)},
        "action_out_proj": {"kernel": f32(8, A), "bias": f32(A)},
        "time_mlp_in": {"kernel": f32(16, 8)},
    }}


def norm_stats(seed: int) -> dict:
    rng = np.random.default_rng(100 + seed)
    mean = 0.1 * seed * rng.standard_normal(S)
    std = 1.0 + 0.1 * seed * rng.random(S)
    return {"norm_stats": {
        "state": {"mean": mean.tolist(), "std": std.tolist(), "q01": (mean - 2.3 * std).tolist(),
                  "q99": (mean + 2.3 * std).tolist()},
        "actions": {"mean": [0.1 * seed] * A, "std": [1.0 + seed] * A, "q01": [-2.0 - seed] * A,
                    "q99": [2.0 + seed] * A}}}


def write_step(root: Path, tree: dict, stats: dict | None, *, train_state: bool = True,
               chunk_bytes: int | None = None) -> Path:
    """An openpi step folder as openpi's save_state writes it: params/ and train_state/ by orbax, assets/ JSON.
    `chunk_bytes`: store arrays in chunks of about that size (as a sharded training run's shards are)."""
    root.mkdir(parents=True)
    params = jax.tree.map(jnp.asarray, tree)
    save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=chunk_bytes), params)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(root / "params", args=ocp.args.PyTreeSave(params, save_args=save_args))
        if train_state:
            ckptr.save(root / "train_state", {"step": jnp.asarray(7), "opt_state": {"mu": jnp.ones((S, A))}})
    if stats is not None:
        (root / "assets" / "aloha").mkdir(parents=True)
        (root / "assets" / "aloha" / "norm_stats.json").write_text(json.dumps(stats, indent=2))
    return root


def restore(path: Path) -> dict:
    with ocp.PyTreeCheckpointer() as ckptr:
        return ckptr.restore(path)


@pytest.fixture
def trees() -> list[dict]:
    return [openpi_tree(i, size) for i, size in enumerate(SIZES)]


@pytest.fixture
def steps(tmp_path, trees) -> list[Path]:
    return [write_step(tmp_path / f"step_{i}", t, norm_stats(i)) for i, t in enumerate(trees)]


@pytest.fixture
def val(tmp_path) -> Path:
    """A LeRobot validation dataset where action = state @ W_TRUE."""
    from chi0.data import create_dataset

    rng = np.random.default_rng(0)
    vec = lambda n: {"dtype": "float32", "shape": [n], "names": None}  # noqa: E731
    w = create_dataset(tmp_path / "val", fps=10, features={"observation.state": vec(S), "action": vec(A)})
    for _ in range(3):
        for _t in range(20):
            s = rng.normal(size=S).astype(np.float32)
            w.add_frame({"observation.state": s, "action": (s @ W_TRUE).astype(np.float32), "task": "t"})
        w.save_episode()
    w.finalize()
    return tmp_path / "val"


def reference(trees: list[dict], alpha) -> dict:
    """Σ αᵢθᵢ leaf by leaf in float64, cast back to each leaf's dtype (written independently of chi0)."""
    a = np.asarray(alpha, dtype=np.float64) / np.sum(alpha)
    return jax.tree.map(lambda *xs: sum(ai * np.asarray(x, np.float64) for ai, x in zip(a, xs)).astype(xs[0].dtype),
                        *trees)


def test_merge_restores_in_orbax_with_float64_values_dtypes_and_mixed_stats(steps, trees, tmp_path):
    out = tmp_path / "merged"
    weights = [0.2, 0.3, 0.5]
    assert main(["merge", "--candidates", *map(str, steps), "--strategy", "manual", "--weights",
                 *map(str, weights), "--out", str(out)]) == 0
    merged = restore(out / "params")
    expected = reference(trees, weights)
    assert jax.tree.structure(merged) == jax.tree.structure(trees[0])
    for path, got in jax.tree_util.tree_leaves_with_path(merged):
        want = dict(jax.tree_util.tree_leaves_with_path(expected))[path]
        assert got.dtype == want.dtype and got.shape == want.shape, path
        np.testing.assert_array_equal(np.asarray(got), want, err_msg=str(path))
    assert merged["params"]["PaliGemma"]["llm"]["embedder"]["input_embedding"].dtype == BF16
    # openpi's own restore (restore_params): jax.Array leaves with an explicit sharding, dtypes kept
    mesh = jax.sharding.Mesh(jax.devices(), ("x",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    with ocp.PyTreeCheckpointer() as ckptr:
        md = ckptr.metadata(out / "params")
        item = {"params": getattr(getattr(md, "item_metadata", md), "tree", md)["params"]}
        as_jax = ckptr.restore(out / "params", ocp.args.PyTreeRestore(item=item, restore_args=jax.tree.map(
            lambda _: ocp.ArrayRestoreArgs(sharding=sharding, restore_type=jax.Array), item)))["params"]
    kernel = as_jax["action_in_proj"]["kernel"]
    assert isinstance(kernel, jax.Array) and kernel.dtype == jnp.float32
    assert as_jax["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"].dtype == jnp.bfloat16
    # norm stats: the α-mixture, computed here from the candidates' own files
    docs = [json.loads((s / "assets/aloha/norm_stats.json").read_text())["norm_stats"] for s in steps]
    mixed = json.loads((out / "assets/aloha/norm_stats.json").read_text())["norm_stats"]
    a = np.asarray(weights) / sum(weights)
    for feat in ("state", "actions"):
        means = np.array([d[feat]["mean"] for d in docs])
        stds = np.array([d[feat]["std"] for d in docs])
        mean = a @ means
        np.testing.assert_allclose(mixed[feat]["mean"], mean, rtol=1e-12)
        np.testing.assert_allclose(mixed[feat]["std"], np.sqrt(a @ (stds ** 2 + means ** 2) - mean ** 2), rtol=1e-12)
        q01 = np.array([d[feat]["q01"] for d in docs])
        assert np.all(np.asarray(mixed[feat]["q01"]) >= q01.min(0) - 1e-9)
        assert np.all(np.asarray(mixed[feat]["q01"]) <= q01.max(0) + 1e-9)
    assert not (out / "train_state").exists()  # optimizer state is not copied
    report = json.loads((out / "merge_report.json").read_text())
    assert report["candidates"][0]["format"] == "openpi"
    assert report["strategies"][0]["merge"]["mixed_files"] == ["assets/aloha/norm_stats.json"]


def test_streaming_equals_naive_and_one_hot_reproduces_a_candidate(steps, trees, tmp_path):
    weights = [1.0, 2.0, 4.0]
    chunked = [write_step(tmp_path / f"chunked_{i}", t, norm_stats(i), chunk_bytes=128) for i, t in enumerate(trees)]
    from chi0.arithmetic.orbax_io import _input_chunks

    ck = open_orbax(chunked[0])
    assert all(_input_chunks(ck)[leaf.key] != leaf.shape for leaf in ck.leaves if leaf.nbytes > 128)
    for cands, name in ((steps, "whole"), (chunked, "chunked")):  # one chunk per array, and many per array
        merge_orbax_checkpoints(cands, weights, tmp_path / f"stream_{name}", chunk_bytes=256, workers=2)
        merge_orbax_naive(cands, weights, tmp_path / f"naive_{name}")
        a, b = restore(tmp_path / f"stream_{name}" / "params"), restore(tmp_path / f"naive_{name}" / "params")
        for x, y, z in zip(jax.tree.leaves(a), jax.tree.leaves(b), jax.tree.leaves(reference(trees, weights))):
            assert x.dtype == y.dtype == z.dtype
            np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(x, z)
    result = merge_checkpoints(steps, [0.0, 1.0, 0.0], tmp_path / "one_hot")  # the generic API recognises them
    assert result.format == "openpi" and result.out == tmp_path / "one_hot"
    for x, y in zip(jax.tree.leaves(restore(tmp_path / "one_hot" / "params")), jax.tree.leaves(trees[1])):
        np.testing.assert_array_equal(x, y)
    assert json.loads((tmp_path / "one_hot/assets/aloha/norm_stats.json").read_text()) == norm_stats(1)


def test_every_strategy_runs_with_a_jax_loss_and_moves_alpha_the_right_way(steps, val, tmp_path):
    out = tmp_path / "all"
    assert main(["merge", "--candidates", *map(str, steps), "--val", str(val), "--loss", f"{HOOK}:openpi_loss",
                 "--chunk-length", "3", "--strategy", "inverse_loss", "greedy", "greedy_soup", "gradient_descent",
                 "adaptive_gradient_descent", "average", "--batch-size", "16", "--num-batches", "2",
                 "--iterations", "12", "--lr", "0.2", "--out", str(out)]) == 0
    report = json.loads((out / "merge_report.json").read_text())
    losses = [c["loss"] for c in report["candidates"]]
    assert losses[0] < losses[1] < losses[2]  # built to differ: candidate 0 is nearest the truth
    by = {e["strategy"]: e for e in report["strategies"]}
    assert by["greedy"]["alpha"] == [1.0, 0.0, 0.0]  # averaging in a worse candidate never helps here
    assert by["inverse_loss"]["alpha"][0] == max(by["inverse_loss"]["alpha"])
    for gd in ("gradient_descent", "adaptive_gradient_descent"):
        alpha = by[gd]["alpha"]
        assert alpha[0] > 1 / 3 + 0.05 and alpha[0] > alpha[1] > alpha[2], (gd, alpha)
        assert by[gd]["merged_loss"] < by["average"]["merged_loss"]
        trace = by[gd]["trace"]
        assert trace[-1]["alpha"][0] > trace[0]["alpha"][0]  # jax.grad pushed α towards the best candidate
    # the reported loss is the loss of the written folder
    merged_dir = out / "gradient_descent"
    problem = build_orbax_problem(open_orbax_candidates([merged_dir]), val=val, loss=f"{HOOK}:openpi_loss",
                                  batch_size=16, num_batches=2, chunk_length=3)
    assert problem.candidate_losses()[0] == pytest.approx(by["gradient_descent"]["merged_loss"], rel=1e-5)


def test_gradient_descent_with_a_float_hook_is_a_clear_error(steps, val, tmp_path):
    cfg = MergeConfig(strategies=["gradient_descent"], loss=f"{HOOK}:float_loss", chunk_length=3, batch_size=8,
                      num_batches=1, gd_iterations=2)
    with pytest.raises(ValueError, match="JAX scalar"):
        run_merge(steps, tmp_path / "m", cfg, val=val)
    cfg = dataclasses.replace(cfg, strategies=["greedy"])
    run_merge(steps, tmp_path / "m", cfg, val=val)  # a float is enough where no gradient is needed


def test_hook_sees_openpi_restore_params_view_without_value_suffix(tmp_path, trees):
    nnx_style = jax.tree.map(lambda x: {"value": x}, trees[0])  # nnx.State adds a "value" level to every leaf
    ck = open_orbax(write_step(tmp_path / "s", nnx_style, None, train_state=False))
    view = hook_keypath(ck)
    paths = {view(leaf.keypath) for leaf in ck.leaves}
    assert ("action_in_proj", "kernel") in paths and all(p[0] != "params" and p[-1] != "value" for p in paths)


def _one_line_error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 1 and "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_bad_inputs_are_one_line_errors_naming_the_file_and_expectation(tmp_path, trees, steps, capsys):
    base = ["merge", "--strategy", "average", "--out", str(tmp_path / "m"), "--candidates"]
    no_params = tmp_path / "no_params"
    (no_params / "assets" / "aloha").mkdir(parents=True)
    (no_params / "assets" / "aloha" / "norm_stats.json").write_text(json.dumps(norm_stats(0)))
    err = _one_line_error(capsys, [*base, str(steps[0]), str(no_params)])
    assert str(no_params) in err and "params/" in err
    err = _one_line_error(capsys, [*base, str(steps[0] / "params"), str(steps[1] / "params")])
    assert str(steps[0] / "params") in err and "step folder" in err

    other = openpi_tree(5, 0.1)
    other["params"]["action_in_proj"]["scale"] = np.ones(A, np.float32)
    odd = write_step(tmp_path / "odd_tree", other, norm_stats(0))
    err = _one_line_error(capsys, [*base, str(steps[0]), str(odd)])
    assert "params/action_in_proj/scale" in err and str(odd / "params") in err

    wrong = openpi_tree(6, 0.1)
    wrong["params"]["action_in_proj"]["kernel"] = wrong["params"]["action_in_proj"]["kernel"].astype(BF16)
    odd_dtype = write_step(tmp_path / "odd_dtype", wrong, norm_stats(0))
    err = _one_line_error(capsys, [*base, str(steps[0]), str(odd_dtype)])
    assert "params/action_in_proj/kernel" in err and "float32" in err and "bfloat16" in err

    no_stats = write_step(tmp_path / "no_stats", openpi_tree(7, 0.1), None)
    err = _one_line_error(capsys, [*base, str(steps[0]), str(no_stats)])
    assert str(no_stats / "assets/aloha/norm_stats.json") in err and "not found" in err
    assert not (tmp_path / "m").exists()


def _big_steps(tmp_path: Path, n: int = 2) -> list[Path]:
    """Candidates large enough (12 MB each) that a merge with small chunks runs for a few seconds."""
    rng = np.random.default_rng(0)
    steps = []
    for i in range(n):
        tree = {"params": {"PaliGemma": {"llm": {"layers": {"mlp": {"linear": rng.standard_normal(
            (2, 1024, 1024)).astype(BF16)}}}}, "action_in_proj": {"kernel": rng.standard_normal((1024, 1024)).astype(
                np.float32)}}}
        steps.append(write_step(tmp_path / f"big_{i}", tree, norm_stats(i), train_state=False, chunk_bytes=64 << 10))
    return steps


def _start_merge(steps: list[Path], out: Path) -> subprocess.Popen:
    env = {**os.environ, "CHI0_NO_PROGRESS": "1"}
    return subprocess.Popen([sys.executable, "-m", "chi0", "merge", "--candidates", *map(str, steps), "--out",
                             str(out), "--orbax-chunk-size", "16KB", "--workers", "1"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for_partial_params(out: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        tmps = list(out.parent.glob(f".tmp-{out.name}.{proc.pid}.*"))  # this process's, not a leftover
        if tmps and any((t / "params").is_dir() and any((t / "params").rglob("d/*")) for t in tmps):
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the merge never started writing params/")


@pytest.mark.slow  # two chi0 processes start (torch + jax imports): ~10 s quiet, more under load
def test_a_killed_merge_leaves_no_partial_params_and_no_temp_folder(tmp_path):
    steps = _big_steps(tmp_path)
    out = tmp_path / "merged"
    # SIGKILL: nothing can run, so the temporary folder stays (named after the dead process), never params/ at out
    proc = _start_merge(steps, out)
    _wait_for_partial_params(out, proc)
    proc.kill()
    proc.communicate(timeout=60)
    assert not out.exists() and list(tmp_path.glob(".tmp-merged.*"))
    # the next run removes that leftover first; a `kill` (SIGTERM) of it then cleans up after itself
    for _ in range(3):  # on a loaded machine the merge may finish between the poll and the signal: then again
        proc = _start_merge(steps, out)
        _wait_for_partial_params(out, proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        if proc.returncode != 0:
            break
        assert (out / "params" / "_METADATA").is_file(), err  # it finished first: a whole merge, nothing partial
        shutil.rmtree(out)
    assert proc.returncode != 0, "the merge finished before SIGTERM in every attempt"
    assert not out.exists()
    assert not list(tmp_path.glob(".tmp-*")), list(tmp_path.glob(".tmp-*"))
    merge_orbax_checkpoints(steps, [1, 1], out)  # and a merge that is left alone completes
    assert (out / "params" / "_METADATA").is_file() and not list(tmp_path.glob(".tmp-*"))


def test_alpha_gradient_is_the_reference_inner_product_and_equals_autodiff():
    from chi0.arithmetic.jax_loss import mixed_leaf

    rng = np.random.default_rng(3)
    parts = [jnp.asarray(rng.standard_normal((5, 7)).astype(dt)) for dt in (np.float32,) * 3]
    target = jnp.asarray(rng.standard_normal((5, 7)), jnp.float32)
    loss = lambda theta: jnp.sum((theta - target) ** 2)  # noqa: E731
    a = jnp.asarray([0.2, 0.5, 0.3])
    ours = jax.grad(lambda x: loss(mixed_leaf(parts)(x)))(a)
    plain = jax.grad(lambda x: loss(sum(x[i] * p for i, p in enumerate(parts))))(a)
    np.testing.assert_allclose(ours, plain, rtol=1e-5)
    g = jax.grad(loss)(sum(a[i] * p for i, p in enumerate(parts)))  # ∂L/∂θ of the merged model
    np.testing.assert_allclose(ours, [float(jnp.vdot(g, p)) for p in parts], rtol=1e-5)  # gₖ = ⟨∂L/∂θ, θₖ⟩
