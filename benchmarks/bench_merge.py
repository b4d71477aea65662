"""Benchmark: streaming merge vs reading the inputs once vs a naive load-everything merge.

Generates `--candidates` synthetic checkpoints of `--size-gb` each (several shards, mixed
dtypes: float32, bfloat16, float16, int64, bool) in a temporary folder, then runs, each in
its own child process so peak RSS is measured per method (`VmHWM`):

- `read`: read every input file once, sequentially (the I/O floor);
- `stream`: `chi0.arithmetic.merge_checkpoints` (average, float64 accumulation as by default;
  durable output, fsynced); warm also with `accumulate="float32"`;
- `naive`: `chi0.arithmetic.merge.merge_naive` (every candidate fully in memory).

Two regimes, because they differ by 3-6x on any machine:
- `cold`: the inputs are evicted from the page cache before each run (`posix_fadvise
  DONTNEED`), so reading means reading the disk — the case of real multi-GB checkpoints, which
  do not stay cached (4 candidates of a 3B model are 24 GB). Each cold figure is the best of
  `--repeats` runs, read and stream interleaved.
- `warm`: the inputs are in the page cache, so "reading" is a memory copy (several GB/s) and
  the merge is CPU-bound: it shows the arithmetic's cost, not the I/O.

Prints ONE JSON line: throughputs as input bytes per second, `throughput_vs_read` (cold
stream / cold read; target ≥ 0.8) and `throughput_vs_read_warm`, `rss_ratio` (stream peak RSS /
naive peak RSS; target ≤ 0.3), and whether the streaming and naive outputs are identical.
The folder is deleted after.

`--format orbax` measures the same for openpi JAX step folders (`params/` written by orbax: stacked
bf16 layers and fp32 projections, `assets/<id>/norm_stats.json`): `read` restores every candidate
once with orbax, one at a time (decoding included: what reading a compressed checkpoint costs;
`read_raw`, the bytes on disk, is reported too), `stream` is `chi0.arithmetic.orbax_io.
merge_orbax_checkpoints`, `naive` restores every candidate fully, mixes and saves with orbax.
`--format both` prints both sections in one line.

    .venv/bin/python benchmarks/bench_merge.py              # 4 × 1 GB
    .venv/bin/python benchmarks/bench_merge.py --size-gb 0.2
    .venv/bin/python benchmarks/bench_merge.py --format orbax --size-gb 0.5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD_FLAG = "--child"


def generate(root: Path, n: int, size_gb: float, shards: int, seed: int = 0) -> int:
    """Write n checkpoints; return the input bytes of one."""
    import torch
    from safetensors.torch import save_file

    total = int(size_gb * (1 << 30))
    # layout: ~88% float32 matrices, ~8% bfloat16, ~4% float16, plus small int64 / bool buffers
    layout: list[tuple[str, torch.dtype, tuple[int, ...]]] = []
    cols = 1024
    budget = {torch.float32: 0.88 * total, torch.bfloat16: 0.08 * total, torch.float16: 0.04 * total}
    for dtype, nbytes in budget.items():
        item = torch.empty((), dtype=dtype).element_size()
        rows_total = int(nbytes // (item * cols))
        per = max(1, rows_total // (4 * shards))
        i = 0
        while rows_total > 0:
            rows = min(per, rows_total)
            layout.append((f"layer{i}.{str(dtype).split('.')[-1]}.weight", dtype, (rows, cols)))
            rows_total -= rows
            i += 1
    layout += [("step", torch.int64, (4,)), ("mask", torch.bool, (1024,)), ("scale", torch.float32, ())]
    per_shard = [layout[i::shards] for i in range(shards)]
    size = 0
    for c in range(n):
        folder = root / f"cand{c}"
        folder.mkdir(parents=True)
        weight_map = {}
        g = torch.Generator().manual_seed(seed + c)
        for s, specs in enumerate(per_shard):
            name = f"model-{s + 1:05d}-of-{shards:05d}.safetensors"
            tensors = {}
            for key, dtype, shape in specs:
                if dtype == torch.int64:
                    tensors[key] = torch.arange(4)
                elif dtype == torch.bool:
                    tensors[key] = torch.arange(1024) % 3 == 0
                else:
                    tensors[key] = torch.randn(shape, generator=g).to(dtype)
                weight_map[key] = name
            save_file(tensors, str(folder / name))
            del tensors
        (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
        size = sum(p.stat().st_size for p in folder.glob("*.safetensors"))
    return size


def peak_rss_mb() -> float:
    """Peak RSS of this process: VmHWM (reset by exec, unlike ru_maxrss, which a child inherits from
    the parent that forked it), falling back to ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(mode: str, root: Path, n: int) -> dict:
    """Run one method in this (child) process; report seconds and peak RSS."""
    if mode.startswith("orbax"):
        return child_orbax(mode, root, n)
    import torch

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    cands = [root / f"cand{c}" for c in range(n)]
    from chi0.arithmetic.merge import merge_checkpoints, merge_naive  # imports are not merge time

    t0 = time.perf_counter()
    if mode == "read":
        buf = bytearray(16 << 20)
        view = memoryview(buf)
        for c in cands:
            for p in sorted(c.glob("*.safetensors")):
                with open(p, "rb", buffering=0) as fh:
                    while fh.readinto(view):
                        pass
    elif mode.startswith("stream"):
        out = root / f"out_{mode}"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        merge_checkpoints(cands, [1.0] * n, out, accumulate="float32" if mode == "stream_f32" else "float64")
    elif mode == "naive":
        merge_naive(cands, [1.0] * n, root / "out_naive")
    elif mode == "compare":
        from chi0.arithmetic.safetensors_io import SafetensorsFile

        equal = True
        for p in sorted((root / "out_stream").glob("*.safetensors")):
            a, b = SafetensorsFile(p), SafetensorsFile(root / "out_naive" / p.name)
            if a.tensors.keys() != b.tensors.keys():
                equal = False
                break
            for k in a.tensors:
                if a.tensors[k].dtype != b.tensors[k].dtype or not torch.equal(a.read_bytes(k), b.read_bytes(k)):
                    equal = False
            a.close()
            b.close()
        return {"equal": equal}
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "peak_rss_mb": peak_rss_mb()}


# ---------------------------------------------------------------------------------------------------
# openpi JAX checkpoints (orbax): `--format orbax`


def generate_orbax(root: Path, n: int, size_gb: float, seed: int = 0) -> int:
    """Write n openpi step folders (params/ by orbax, assets/<id>/norm_stats.json); return params/ bytes of one.

    The tree is shaped like π0's: stacked bf16 PaliGemma layers (~88 %), a bf16 embedder (~8 %) and fp32
    projections (~4 %), leaves of at most ~64 MB."""
    import jax
    import jax.numpy as jnp
    import ml_dtypes
    import numpy as np

    from chi0.arithmetic.orbax_io import save_params

    total = int(size_gb * (1 << 30))
    cols = 2048
    size = 0
    for c in range(n):
        rng = np.random.default_rng(seed + c)

        def block(nbytes: float, dtype, itemsize: int, rng=rng) -> list:
            rows_total = max(1, int(nbytes // (itemsize * cols)))
            per = max(1, (64 << 20) // (itemsize * cols))
            out = []
            while rows_total > 0:
                rows = min(per, rows_total)
                out.append(jnp.asarray(rng.standard_normal((rows, cols), dtype=np.float32).astype(dtype)))
                rows_total -= rows
            return out

        layers = block(0.88 * total, ml_dtypes.bfloat16, 2)
        tree = {"params": {
            "PaliGemma": {"llm": {
                "layers": {f"mlp_{i}": {"linear": w} for i, w in enumerate(layers)},
                "embedder": {f"input_embedding_{i}": w for i, w in enumerate(block(0.08 * total, ml_dtypes.bfloat16, 2))}}},
            "action_in_proj": {f"kernel_{i}": w for i, w in enumerate(block(0.04 * total, np.float32, 4))},
        }}
        folder = root / f"ocand{c}"
        save_params(folder / "params", tree)
        del tree, layers
        jax.clear_caches()
        (folder / "assets" / "bench").mkdir(parents=True)
        stats = {"state": {"mean": [0.1 * c] * 14, "std": [1.0 + c] * 14, "q01": [-2.0] * 14, "q99": [2.0] * 14}}
        (folder / "assets" / "bench" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
        size = sum(p.stat().st_size for p in (folder / "params").rglob("*") if p.is_file())
    return size


def child_orbax(mode: str, root: Path, n: int) -> dict:
    cands = [root / f"ocand{c}" for c in range(n)]
    import jax  # noqa: F401  (imports are not merge time)
    import orbax.checkpoint  # noqa: F401
    import tensorstore  # noqa: F401

    from chi0.arithmetic.orbax_io import (  # imports are not merge time
        merge_orbax_checkpoints,
        merge_orbax_naive,
        open_orbax,
        restore_params,
    )

    t0, c0 = time.perf_counter(), time.process_time()  # CPU of every thread of this child (tensorstore's too)
    if mode == "orbax_read":  # restore every candidate once with orbax (decoding included), one at a time
        for c in cands:
            arrays = restore_params(open_orbax(c))
            del arrays
    elif mode == "orbax_read_raw":  # the bytes on disk, read once
        buf = bytearray(16 << 20)
        view = memoryview(buf)
        for c in cands:
            for p in sorted(q for q in (c / "params").rglob("*") if q.is_file()):
                with open(p, "rb", buffering=0) as fh:
                    while fh.readinto(view):
                        pass
    elif mode.startswith("orbax_stream"):
        out = root / f"out_{mode}"
        shutil.rmtree(out, ignore_errors=True)
        t0, c0 = time.perf_counter(), time.process_time()
        merge_orbax_checkpoints(cands, [1.0] * n, out)
    elif mode == "orbax_naive":
        merge_orbax_naive(cands, [1.0] * n, root / "out_orbax_naive")
    elif mode == "orbax_compare":
        import numpy as np

        a = restore_params(open_orbax(root / "out_orbax_stream"))
        b = restore_params(open_orbax(root / "out_orbax_naive"))
        equal = a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)
        return {"equal": bool(equal)}
    return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "peak_rss_mb": peak_rss_mb()}


def evict_paths(paths: list[Path]) -> None:
    os.sync()
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def bench_orbax(root: Path, n: int, size_gb: float, repeats: int) -> dict:
    """The orbax figures: streaming merge vs restoring each input once, peak RSS vs a naive merge."""
    t0 = time.perf_counter()
    root.mkdir(parents=True, exist_ok=True)
    size = generate_orbax(root, n, size_gb)
    gen_s = time.perf_counter() - t0
    inputs = [q for c in range(n) for q in (root / f"ocand{c}").rglob("*") if q.is_file()]
    run_child("orbax_read_raw", root, n)  # warm the page cache
    read = run_child("orbax_read", root, n)
    raw = run_child("orbax_read_raw", root, n)
    stream = run_child("orbax_stream", root, n)
    naive = run_child("orbax_naive", root, n)
    same = run_child("orbax_compare", root, n)["equal"]
    shutil.rmtree(root / "out_orbax_naive", ignore_errors=True)
    cold_read, cold_stream = [], []
    for _ in range(repeats):
        evict_paths(inputs)
        cold_read.append(run_child("orbax_read", root, n)["seconds"])
        evict_paths(inputs)
        cold_stream.append(run_child("orbax_stream_cold", root, n)["seconds"])
    bytes_in = size * n
    gbps = lambda s: bytes_in / s / 1e9  # noqa: E731
    result = {
        "bench": "merge_orbax",
        "candidates": n,
        "params_gb_per_candidate": round(size / (1 << 30), 3),
        "generate_s": round(gen_s, 2),
        "warm_read_restore_s": round(read["seconds"], 3),
        "warm_read_raw_s": round(raw["seconds"], 3),
        "warm_stream_s": round(stream["seconds"], 3),
        "warm_naive_s": round(naive["seconds"], 3),
        "throughput_vs_read_warm": round(read["seconds"] / stream["seconds"], 3),
        "throughput_vs_read_raw_warm": round(raw["seconds"] / stream["seconds"], 3),
        "cold_read_restore_s": [round(x, 3) for x in cold_read],
        "cold_stream_s": [round(x, 3) for x in cold_stream],
        "throughput_vs_read": round(min(cold_read) / min(cold_stream), 3) if repeats else None,
        "warm_stream_gb_per_s": round(gbps(stream["seconds"]), 3),
        # the CPU each does, all threads: on `cpus` cores no schedule of the merge's work can beat
        # stream_cpu / cpus seconds, so read_s over that bounds the wall ratio the merge can reach here
        "warm_read_cpu_s": round(read["cpu_s"], 3),
        "warm_stream_cpu_s": round(stream["cpu_s"], 3),
        "cpu_ratio_warm": round(read["cpu_s"] / stream["cpu_s"], 3),
        "throughput_vs_read_warm_bound": round(read["seconds"] / (stream["cpu_s"] / (os.cpu_count() or 1)), 3),
        "read_peak_rss_mb": round(read["peak_rss_mb"], 1),
        "stream_peak_rss_mb": round(stream["peak_rss_mb"], 1),
        "naive_peak_rss_mb": round(naive["peak_rss_mb"], 1),
        "rss_ratio": round(stream["peak_rss_mb"] / naive["peak_rss_mb"], 3),
        "outputs_equal": same,
    }
    ratio = result["throughput_vs_read"] if result["throughput_vs_read"] is not None else result["throughput_vs_read_warm"]
    result["targets_met"] = {"throughput_vs_read>=0.8": ratio >= 0.8, "rss_ratio<=0.3": result["rss_ratio"] <= 0.3}
    return result



def evict_inputs(root: Path, n: int) -> None:
    """Drop the inputs from the page cache (clean pages only: `run_child` syncs first)."""
    os.sync()
    for c in range(n):
        for p in (root / f"cand{c}").glob("*.safetensors"):
            fd = os.open(p, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def run_child(mode: str, root: Path, n: int) -> dict:
    # Flush dirty pages (the generated inputs, the previous method's output) first: otherwise the
    # kernel's write-back throttling of that data would be charged to whichever method runs next.
    os.sync()
    env = {**os.environ, "CHI0_NO_PROGRESS": "1"}
    proc = subprocess.run([sys.executable, __file__, CHILD_FLAG, mode, str(root), str(n)], env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{mode} child failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == CHILD_FLAG:
        print(json.dumps(child(sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]))))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size-gb", type=float, default=1.0, help="size of each candidate (default 1.0)")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2, help="cold runs of read and stream (best counts)")
    ap.add_argument("--dir", default=None, help="parent folder for the temporary files (default: system temp)")
    ap.add_argument("--format", choices=("safetensors", "orbax", "both"), default="safetensors",
                    help="candidates as safetensors (default), openpi JAX orbax step folders, or both")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="chi0-bench-merge-", dir=args.dir))
    try:
        orbax = None
        if args.format in ("orbax", "both"):
            orbax = bench_orbax(root / "orbax", args.candidates, args.size_gb, args.repeats)
            shutil.rmtree(root / "orbax", ignore_errors=True)
            if args.format == "orbax":
                print(json.dumps(orbax))
                return
        t0 = time.perf_counter()
        size = generate(root, args.candidates, args.size_gb, args.shards)
        gen_s = time.perf_counter() - t0
        bytes_in = size * args.candidates
        n = args.candidates
        run_child("read", root, n)  # warm the page cache the same way for every warm method
        read = run_child("read", root, n)
        stream = run_child("stream", root, n)
        stream_f32 = run_child("stream_f32", root, n)
        naive = run_child("naive", root, n)
        read2 = run_child("read", root, n)
        same = run_child("compare", root, n)["equal"]
        cold_read, cold_stream = [], []
        for _ in range(args.repeats):
            evict_inputs(root, n)
            cold_read.append(run_child("read", root, n)["seconds"])
            evict_inputs(root, n)
            cold_stream.append(run_child("stream_cold", root, n)["seconds"])
        read_s = min(read["seconds"], read2["seconds"])
        cread_s, cstream_s = min(cold_read), min(cold_stream)
        gbps = lambda s: bytes_in / s / 1e9  # noqa: E731
        result = {
            "bench": "merge",
            "candidates": n,
            "size_gb_per_candidate": round(size / (1 << 30), 3),
            "shards": args.shards,
            "cpus": os.cpu_count(),
            "generate_s": round(gen_s, 2),
            "cold_read_s": [round(x, 3) for x in cold_read],
            "cold_stream_s": [round(x, 3) for x in cold_stream],
            "cold_read_gb_per_s": round(gbps(cread_s), 3),
            "cold_stream_gb_per_s": round(gbps(cstream_s), 3),
            "throughput_vs_read": round(cread_s / cstream_s, 3),
            "warm_read_s": round(read_s, 3),
            "warm_stream_s": round(stream["seconds"], 3),
            "warm_naive_s": round(naive["seconds"], 3),
            "warm_read_gb_per_s": round(gbps(read_s), 3),
            "warm_stream_gb_per_s": round(gbps(stream["seconds"]), 3),
        # the CPU each does, all threads: on `cpus` cores no schedule of the merge's work can beat
        # stream_cpu / cpus seconds, so read_s over that bounds the wall ratio the merge can reach here
        "warm_read_cpu_s": round(read["cpu_s"], 3),
        "warm_stream_cpu_s": round(stream["cpu_s"], 3),
        "cpu_ratio_warm": round(read["cpu_s"] / stream["cpu_s"], 3),
        "throughput_vs_read_warm_bound": round(read["seconds"] / (stream["cpu_s"] / (os.cpu_count() or 1)), 3),
            "warm_naive_gb_per_s": round(gbps(naive["seconds"]), 3),
            "throughput_vs_read_warm": round(read_s / stream["seconds"], 3),
            "warm_stream_float32_s": round(stream_f32["seconds"], 3),
            "throughput_vs_read_warm_float32": round(read_s / stream_f32["seconds"], 3),
            "throughput_vs_naive_warm": round(naive["seconds"] / stream["seconds"], 3),
            "read_peak_rss_mb": round(read["peak_rss_mb"], 1),
            "stream_peak_rss_mb": round(stream["peak_rss_mb"], 1),
            "naive_peak_rss_mb": round(naive["peak_rss_mb"], 1),
            "rss_ratio": round(stream["peak_rss_mb"] / naive["peak_rss_mb"], 3),
            "outputs_equal": same,
        }
        result["targets_met"] = {"throughput_vs_read>=0.8": result["throughput_vs_read"] >= 0.8,
                                 "rss_ratio<=0.3": result["rss_ratio"] <= 0.3}
        if orbax is not None:
            result = {"safetensors": result, "orbax": orbax}
        print(json.dumps(result))
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
