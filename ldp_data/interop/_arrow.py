"""numpy ⇄ arrow for per-step streams: fixed-size lists for vectors (nested for more axes),
PNG-in-struct for images (the Hugging Face ``Image`` layout ``{bytes, path}``)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pyarrow as pa
from PIL import Image

PNG_LEVEL = 1  # zlib level: lossless at any level; 1 is several times faster than 6 on small frames
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        import os

        _POOL = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)))
    return _POOL


def _png(frame: np.ndarray) -> bytes:
    img = Image.fromarray(frame[..., 0] if frame.shape[-1] == 1 else frame)
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=PNG_LEVEL)
    return buf.getvalue()


def encode_png(frames: np.ndarray) -> list[bytes]:
    """``(T, H, W, C)`` uint8 → one lossless PNG per frame (zlib releases the GIL: threads help)."""
    if len(frames) < 16:
        return [_png(f) for f in frames]
    return list(_pool().map(_png, frames))


def decode_image(data: bytes, shape: Sequence[int] | None = None) -> np.ndarray:
    """PNG/JPEG bytes → ``(H, W, C)`` uint8 (``C`` from ``shape`` when given, else from the file)."""
    with Image.open(io.BytesIO(data)) as img:
        if shape is not None and len(shape) == 3:
            want = {1: "L", 3: "RGB", 4: "RGBA"}.get(int(shape[2]))
            if want and img.mode != want:
                img = img.convert(want)
        arr = np.asarray(img)
    if arr.ndim == 2:
        arr = arr[..., None]
    return arr


def decode_images(blobs: Sequence[bytes], shape: Sequence[int] | None = None) -> np.ndarray:
    if len(blobs) < 16:
        frames = [decode_image(b, shape) for b in blobs]
    else:
        frames = list(_pool().map(lambda b: decode_image(b, shape), blobs))
    return np.stack(frames) if frames else np.zeros((0, *(shape or (0, 0, 3))), np.uint8)


def image_array(frames: np.ndarray) -> pa.StructArray:
    blobs = encode_png(frames)
    return pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), pa.nulls(len(blobs), pa.string())],
                                      fields=list(IMAGE_TYPE))


def image_bytes(col: pa.ChunkedArray | pa.Array, root: Any = None) -> list[bytes]:
    """The encoded frames of an image column; a row with only a ``path`` is read from ``root``."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if pa.types.is_binary(col.type) or pa.types.is_large_binary(col.type):
        return col.to_pylist()
    b = col.field("bytes").to_pylist()
    p = col.field("path").to_pylist() if col.type.get_field_index("path") >= 0 else [None] * len(b)
    out = []
    for data, path in zip(b, p, strict=True):
        if data is None:
            if path is None or root is None:
                raise ValueError("image row has neither bytes nor a readable path")
            from pathlib import Path

            data = (Path(root) / path).read_bytes() if not Path(path).is_absolute() else Path(path).read_bytes()
        out.append(data)
    return out


def arrow_type(dtype: str, shape: Sequence[int]) -> pa.DataType:
    t = pa.from_numpy_dtype(np.dtype(dtype))
    for n in reversed(list(shape)):
        t = pa.list_(t, int(n))
    return t


def vector_array(arr: np.ndarray) -> pa.Array:
    """``(T, *shape)`` → nested fixed-size lists (a ``(T,)`` array stays flat)."""
    flat: pa.Array = pa.array(np.ascontiguousarray(arr).reshape(-1))
    for n in reversed(arr.shape[1:]):
        flat = pa.FixedSizeListArray.from_arrays(flat, int(n))
    return flat


def to_numpy(col: pa.ChunkedArray | pa.Array, dtype: str | None = None) -> np.ndarray:
    """Inverse of :func:`vector_array`; also accepts variable-size lists of equal length."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    if col.null_count:
        raise ValueError(f"{col.null_count} null rows")
    shape: list[int] = [len(col)]
    arr: pa.Array = col
    while pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        if pa.types.is_fixed_size_list(arr.type):
            n = arr.type.list_size
            arr = arr.flatten()
        else:
            lens = np.asarray(arr.value_lengths())
            if len(lens) and (lens != lens[0]).any():
                raise ValueError("rows of different lengths")
            n = int(lens[0]) if len(lens) else 0
            arr = arr.flatten()
        shape.append(n)
        if arr.null_count:
            raise ValueError(f"{arr.null_count} null elements")
    out = arr.to_numpy(zero_copy_only=False)
    out = out.reshape(shape)
    return out.astype(dtype, copy=False) if dtype else out
