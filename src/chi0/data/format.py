"""LeRobot dataset format constants and the feature <-> Arrow mapping.

LeRobot keeps a dataset's schema in `meta/info.json` (`features`: name -> dtype, shape, names) and
stores per-frame values in parquet through Hugging Face `datasets`, which records its own feature
types in the parquet schema metadata under the key `huggingface`. Writing the same Arrow types and
the same metadata is what lets LeRobot open what chi0 writes, so all of that lives here, in one place.
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
import pyarrow as pa

CODEBASE_VERSION = "v3.0"
READABLE_VERSIONS = ("v3.0", "v2.1", "v2.0")
WRITABLE_VERSIONS = ("v3.0", "v2.1")


def check_writable(version: str) -> str:
    """`version` when chi0 can write it (v3.0, v2.1), else a one-line error naming both."""
    if version not in WRITABLE_VERSIONS:
        raise ValueError(f"dataset format {version!r}: chi0 writes {' or '.join(WRITABLE_VERSIONS)}")
    return version


def output_version(requested: str | None, source_version: str) -> str:
    """The version a job that transforms a dataset writes: `requested` (--format) when given, else the
    source's own, so v2.1 data (openpi's LeRobot) comes back v2.1; a v2.0 source becomes v2.1, the
    nearest layout chi0 writes."""
    if requested is not None:
        return check_writable(requested)
    return "v2.1" if source_version == "v2.0" else check_writable(source_version)

DEFAULT_CHUNKS_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_MB = 100
DEFAULT_VIDEO_FILE_SIZE_MB = 200

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

# The per-frame bookkeeping columns LeRobot adds to every dataset, in LeRobot's order.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# The statistics LeRobot 0.4 stores per episode and in meta/stats.json, in its column order.
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

VISUAL_DTYPES = ("image", "video")
NUMERIC_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16",
                  "uint32", "uint64", "bool")


def is_visual(spec: dict[str, Any]) -> bool:
    return spec.get("dtype") in VISUAL_DTYPES


def is_video(spec: dict[str, Any]) -> bool:
    return spec.get("dtype") == "video"


def is_scalar(spec: dict[str, Any]) -> bool:
    """LeRobot declares per-frame scalars with shape [1] and stores them as plain (non-list) columns."""
    return list(spec.get("shape", [])) == [1]


def normalize_features(features: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Validate user feature specs and return them in LeRobot's info.json shape (lists, names key)."""
    out: dict[str, dict[str, Any]] = {}
    for name, spec in features.items():
        if not isinstance(spec, dict) or "dtype" not in spec or "shape" not in spec:
            raise ValueError(f"feature {name!r}: expected a dict with 'dtype' and 'shape', got {spec!r}")
        if name in DEFAULT_FEATURES or name == "task":
            continue  # added by the writer itself
        dtype = str(spec["dtype"])
        shape = [int(s) for s in spec["shape"]]
        if dtype in VISUAL_DTYPES:
            if len(shape) != 3 or shape[2] not in (1, 3):
                raise ValueError(f"feature {name!r}: {dtype} shape must be [H, W, 3], got {shape}")
            names = spec.get("names") or ["height", "width", "channels"]
        elif dtype in NUMERIC_DTYPES or dtype == "string":
            if not shape or any(s <= 0 for s in shape):
                raise ValueError(f"feature {name!r}: shape must be a non-empty list of positive ints, got {shape}")
            names = spec.get("names")
        else:
            raise ValueError(f"feature {name!r}: unknown dtype {dtype!r} (expected one of "
                             f"{NUMERIC_DTYPES + VISUAL_DTYPES + ('string',)})")
        entry: dict[str, Any] = {"dtype": dtype, "shape": shape, "names": names}
        if "info" in spec and spec["info"] is not None:
            entry["info"] = spec["info"]
        out[name] = entry
    return out


def _arrow_scalar(dtype: str) -> pa.DataType:
    if dtype == "string":
        return pa.string()
    return pa.from_numpy_dtype(np.dtype(dtype))


def arrow_type(spec: dict[str, Any]) -> pa.DataType:
    """The Arrow type `datasets` gives a LeRobot feature in the data parquet."""
    dtype = spec["dtype"]
    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    if dtype == "video":
        raise ValueError("video features are not stored in the data parquet")
    shape = list(spec["shape"])
    typ = _arrow_scalar(dtype)
    if shape == [1]:
        return typ
    for size in reversed(shape):
        typ = pa.list_(typ, size)
    return typ


def hf_feature(spec: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` feature description (as stored in the `huggingface` schema metadata)."""
    dtype = spec["dtype"]
    if dtype == "image":
        return {"_type": "Image"}
    shape = list(spec["shape"])
    feat: dict[str, Any] = {"dtype": dtype, "_type": "Value"}
    if shape == [1]:
        return feat
    for size in reversed(shape):
        feat = {"feature": feat, "length": size, "_type": "List"}
    return feat


def huggingface_metadata(features: dict[str, dict[str, Any]]) -> bytes:
    """Schema metadata `datasets` writes, so `datasets`/LeRobot decode columns (e.g. images) correctly."""
    feats = {name: hf_feature(spec) for name, spec in features.items() if not is_video(spec)}
    return json.dumps({"info": {"features": feats}}).encode()


def data_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """Arrow schema of a v3.0 data parquet file for `features` (video features excluded)."""
    fields = [pa.field(name, arrow_type(spec)) for name, spec in features.items() if not is_video(spec)]
    return pa.schema(fields, metadata={b"huggingface": huggingface_metadata(features)})


def to_arrow(spec: dict[str, Any], values: list[Any] | np.ndarray) -> pa.Array:
    """Column of one feature for a run of frames: numpy [T, *shape] (or PNG bytes for images)."""
    typ = arrow_type(spec)
    if spec["dtype"] == "image":
        return pa.array([{"bytes": b, "path": None} for b in values], type=typ)
    if spec["dtype"] == "string":
        return pa.array([str(v) for v in values], type=typ)
    arr = np.asarray(values, dtype=np.dtype(spec["dtype"]))
    shape = list(spec["shape"])
    if shape == [1]:
        return pa.array(arr.reshape(-1), type=typ)
    flat = pa.array(arr.reshape(-1), type=_arrow_scalar(spec["dtype"]))
    out: pa.Array = flat
    for size in reversed(shape):
        out = pa.FixedSizeListArray.from_arrays(out, size)
    return out


def _flatten_values(col: pa.Array | pa.ChunkedArray) -> tuple[np.ndarray, list[int]]:
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    sizes: list[int] = []
    while pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        if pa.types.is_fixed_size_list(col.type):
            sizes.append(col.type.list_size)
            col = col.flatten()
        else:
            offsets = np.asarray(col.offsets)
            lengths = np.diff(offsets)
            if len(lengths) and not np.all(lengths == lengths[0]):
                raise ValueError("variable-length list column cannot become a fixed-shape array")
            sizes.append(int(lengths[0]) if len(lengths) else 0)
            col = col.flatten()
    return col.to_numpy(zero_copy_only=False), sizes


def from_arrow(name: str, spec: dict[str, Any], col: pa.Array | pa.ChunkedArray, where: str) -> np.ndarray:
    """numpy [T, *shape] (or [T] for shape [1]) from a parquet column, checking the declared shape."""
    n = len(col)
    if spec["dtype"] == "string":
        return np.asarray(col.to_pylist(), dtype=object)
    values, sizes = _flatten_values(col)
    shape = list(spec["shape"])
    if shape == [1]:
        if sizes not in ([], [1]):
            raise ValueError(f"{where}: column {name!r} has per-frame shape {sizes}, info.json says {shape}")
        return values.reshape(n).astype(np.dtype(spec["dtype"]), copy=False)
    if sizes != shape:
        raise ValueError(f"{where}: column {name!r} has per-frame shape {sizes}, info.json says {shape}")
    return values.reshape([n, *shape]).astype(np.dtype(spec["dtype"]), copy=False)


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG bytes of a uint8 HWC image (what `datasets.Image` stores)."""
    from PIL import Image

    buf = io.BytesIO()
    arr = image[..., 0] if image.ndim == 3 and image.shape[2] == 1 else image
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_image(data: bytes, where: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as img:
            arr = np.asarray(img.convert("RGB") if img.mode not in ("RGB", "L") else img)
    except Exception as exc:
        raise ValueError(f"{where}: image bytes do not decode ({exc})") from None
    if arr.ndim == 2:
        arr = arr[..., None]
    return arr


def video_info(height: int, width: int, fps: int, codec: str, pix_fmt: str = "yuv420p") -> dict[str, Any]:
    """The `info` block LeRobot writes for a video feature in meta/info.json."""
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": codec,
        "video.pix_fmt": pix_fmt,
        "video.is_depth_map": False,
        "video.fps": int(fps),
        "video.channels": 3,
        "has_audio": False,
    }
