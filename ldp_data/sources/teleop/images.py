"""Image payload decoding: ``sensor_msgs/Image`` (encoding + row step) and ``CompressedImage``.

Both return uint8 ``(H, W, 3)`` RGB arrays; :func:`resize` brings them to the store size. Errors
raise :class:`BadImage` with a one-line reason, which the ingest turns into a per-message
skip-or-fail decision.
"""

from __future__ import annotations

import io
import re
from typing import Any

import numpy as np

_CHANNELS = {
    "rgb8": (3, np.uint8, "rgb"), "bgr8": (3, np.uint8, "bgr"), "rgba8": (4, np.uint8, "rgb"),
    "bgra8": (4, np.uint8, "bgr"), "mono8": (1, np.uint8, "mono"), "8uc1": (1, np.uint8, "mono"),
    "8uc3": (3, np.uint8, "bgr"), "8uc4": (4, np.uint8, "bgr"), "mono16": (1, np.uint16, "mono"),
    "16uc1": (1, np.uint16, "mono"), "rgb16": (3, np.uint16, "rgb"), "bgr16": (3, np.uint16, "bgr"),
    "rgba16": (4, np.uint16, "rgb"), "bgra16": (4, np.uint16, "bgr"),
}

RESAMPLE = {"area": "BOX", "bilinear": "BILINEAR", "nearest": "NEAREST"}


class BadImage(ValueError):
    """An image message that cannot be decoded (the message, not the file, is bad)."""


def _get(msg: Any, name: str, default: Any = None) -> Any:
    if isinstance(msg, dict):
        return msg.get(name, default)
    return getattr(msg, name, default)


def _as_bytes(data: Any) -> memoryview:
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, dtype=np.uint8)).cast("B")
    if isinstance(data, list):
        return memoryview(bytes(data))
    return memoryview(data)


def is_compressed(msg: Any) -> bool:
    return _get(msg, "format") is not None and _get(msg, "encoding") is None


def decode_raw(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` (or ``foxglove.RawImage``) as RGB uint8, honouring ``step``."""
    h, w = int(_get(msg, "height", 0)), int(_get(msg, "width", 0))
    enc = str(_get(msg, "encoding", "")).lower()
    if enc not in _CHANNELS:
        raise BadImage(f"unsupported image encoding {enc!r}")
    ch, dtype, order = _CHANNELS[enc]
    item = np.dtype(dtype).itemsize
    step = int(_get(msg, "step", 0)) or w * ch * item
    data = _as_bytes(_get(msg, "data", b""))
    if h <= 0 or w <= 0:
        raise BadImage(f"image is {h}x{w}")
    if step < w * ch * item:
        raise BadImage(f"row step {step} is shorter than width*channels*bytes = {w * ch * item}")
    if len(data) < step * h:
        raise BadImage(f"image data is {len(data)} bytes, expected step*height = {step}*{h} = {step * h}")
    rows = np.frombuffer(data, dtype=np.uint8, count=step * h).reshape(h, step)[:, : w * ch * item]
    big = bool(_get(msg, "is_bigendian", 0))
    px = rows.copy().view(np.dtype(dtype).newbyteorder(">" if big else "<")) if item > 1 else rows
    px = px.reshape(h, w, ch)
    if item > 1:
        px = (px.astype(np.uint32) >> 8).astype(np.uint8)
    if order == "bgr":
        px = px[..., [2, 1, 0]] if ch == 3 else px[..., [2, 1, 0, 3]]
    if ch == 1:
        px = np.repeat(px, 3, axis=2)
    elif ch == 4:
        px = px[..., :3]
    return np.ascontiguousarray(px, dtype=np.uint8)


def decode_compressed(msg: Any, size: tuple[int, int] | None = None, resample: str = "area") -> np.ndarray:
    """A ``CompressedImage`` (JPEG / PNG / anything Pillow opens) as RGB uint8, optionally resized."""
    from PIL import Image

    fmt = str(_get(msg, "format", "")).lower()
    if "compresseddepth" in fmt:
        raise BadImage(f"compressed depth images are not supported (format {fmt!r})")
    data = _as_bytes(_get(msg, "data", b""))
    if len(data) == 0:
        raise BadImage("compressed image has no data")
    try:
        img = Image.open(io.BytesIO(data))
        if size is not None and img.format == "JPEG":
            img.draft("RGB", (size[1], size[0]))  # DCT-domain downscale: a large speed-up
        img = img.convert("RGB")
    except Exception as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        first = re.sub(r"<[^<>]* at 0x[0-9a-fA-F]+>", "the data", first)  # no object address: reports stay reproducible
        raise BadImage(f"cannot decode {fmt or 'compressed'} image of {len(data)} bytes: {first}") from None
    if size is not None and (img.height, img.width) != tuple(size):
        img = img.resize((size[1], size[0]), getattr(Image.Resampling, RESAMPLE[resample]))
    return np.asarray(img, dtype=np.uint8)


def resize(img: np.ndarray, size: tuple[int, int] | None, resample: str = "area") -> np.ndarray:
    if size is None or img.shape[:2] == tuple(size):
        return img
    from PIL import Image

    out = Image.fromarray(img).resize((size[1], size[0]), getattr(Image.Resampling, RESAMPLE[resample]))
    return np.asarray(out, dtype=np.uint8)


def decode_image(msg: Any, size: tuple[int, int] | None, resample: str = "area") -> np.ndarray:
    if is_compressed(msg):
        return decode_compressed(msg, size, resample)
    return resize(decode_raw(msg), size, resample)
