"""``ldp_data.zstd_dict``: zstd with a dictionary kept in the array's metadata (the default image
layout, ``--image-codec zstd-dict:N``).

One frame per chunk compresses poorly on its own: most of a frame (the table, the robot, the
background) is in every other frame of the same camera, but a one-frame zstd chunk cannot refer
to them. A zstd *dictionary* trained on a sample of the stream's frames gives every chunk that
shared context, so one-frame chunks compress like multi-frame ones (on real 84x84 robosuite
renders: 0.62-0.66x the PNG-per-frame size, against 1.14-1.16x for plain one-frame zstd chunks and
0.73x for 4-frame chunks) while a random frame still costs one small decompression (measured: as
fast as a plain one).

The dictionary is made when the stream is created, from the first episode that has it: the raw
bytes of up to :data:`DICT_FRAMES` evenly spaced frames of it, about :data:`DICT_BYTES` in all (a
*raw-content* dictionary, ``dict_type: raw``: each chunk may refer to whole earlier frames).
Measured on real renders this is as small as a dictionary trained by ``zstandard.train_dictionary``
on frames of the whole file, and far smaller than one trained on a short first episode (a
44-step first episode: 2,240 against 4,959 B per agentview frame). It is stored base64-encoded in
the codec's configuration in the array's ``zarr.json``, so the array is self-contained. (Arrays
written before ``dict_type`` existed hold a trained dictionary, read as zstd reads any dictionary
it is given.)

This is not a zarr core codec: zarr-python reads such an array once this codec is registered,
which an installed ldp-data does through the ``zarr.codecs`` entry point (no import needed;
``import ldp_data.store.zstd_dict`` registers it by hand); other zarr implementations
(tensorstore, zarr in other languages) do not, and read stores made with ``--image-codec zstd:3``.
"""

from __future__ import annotations

import asyncio
import base64
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zstandard
from zarr.abc.codec import BytesBytesCodec
from zarr.core.common import parse_named_configuration
from zarr.registry import register_codec

from ldp_data.store._frames import DICT_TYPES, dict_context, dict_key

if TYPE_CHECKING:
    from zarr.core.array_spec import ArraySpec
    from zarr.core.buffer import Buffer

NAME = "ldp_data.zstd_dict"
DICT_BYTES = 112_640  # about this many bytes of frames (zstd's default dictionary size, 110 KiB) ...
DICT_FRAMES = 8  # ... in at most this many frames, and at least one whole frame
MIN_GAIN = 0.10  # a stream keeps its dictionary only if it makes chunks at least this much smaller
TRIAL_FRAMES = 32  # first-episode frames (not in the dictionary) that decide it
_DICT_TYPES = DICT_TYPES


@dataclass(frozen=True)
class ZstdDictCodec(BytesBytesCodec):
    """zstd at ``level`` with ``dictionary``: raw content (``dict_type="raw"``: what new arrays
    hold) or, with ``"auto"``, whatever zstd makes of the bytes (a trained dictionary)."""

    is_fixed_size = False
    level: int
    dictionary: bytes
    dict_type: str

    def __init__(self, *, level: int = 3, dictionary: bytes | str, dict_type: str = "auto") -> None:
        if isinstance(dictionary, str):
            dictionary = base64.b64decode(dictionary)
        if dict_type not in _DICT_TYPES:
            raise ValueError(f"{NAME}: dict_type must be one of {', '.join(_DICT_TYPES)}, got {dict_type!r}")
        object.__setattr__(self, "level", int(level))
        object.__setattr__(self, "dictionary", bytes(dictionary))
        object.__setattr__(self, "dict_type", dict_type)
        object.__setattr__(self, "_key", dict_key(self.level, dict_type, self.dictionary))  # names its contexts

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ZstdDictCodec:
        _, config = parse_named_configuration(data, NAME)
        return cls(**config)

    def to_dict(self) -> dict[str, Any]:
        config: dict[str, Any] = {"level": self.level, "dictionary": base64.b64encode(self.dictionary).decode("ascii")}
        if self.dict_type != "auto":
            config["dict_type"] = self.dict_type
        return {"name": NAME, "configuration": config}

    def zstd_dict(self) -> zstandard.ZstdCompressionDict:
        return zstandard.ZstdCompressionDict(self.dictionary, dict_type=_DICT_TYPES[self.dict_type])

    def context(self, kind: str) -> Any:
        """This thread's compressor (``"c"``) or decompressor (``"d"``) (zstd contexts are not thread-safe; making
        one digests the dictionary, so each thread keeps its own: :func:`~ldp_data.store._frames.dict_context`)."""
        return dict_context(kind, self._key, self.dictionary)  # type: ignore[attr-defined]

    def compressor(self) -> zstandard.ZstdCompressor:
        return zstandard.ZstdCompressor(level=self.level, dict_data=self.zstd_dict())

    def decompressor(self) -> zstandard.ZstdDecompressor:
        return zstandard.ZstdDecompressor(dict_data=self.zstd_dict())

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer:
        def run() -> Buffer:
            raw = self.context("d").decompress(chunk_bytes.as_numpy_array().tobytes())
            return chunk_spec.prototype.buffer.from_bytes(raw)

        return await asyncio.to_thread(run)

    async def _encode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer | None:
        def run() -> Buffer:
            return chunk_spec.prototype.buffer.from_bytes(self.context("c").compress(chunk_bytes.as_numpy_array().tobytes()))

        return await asyncio.to_thread(run)

    def compute_encoded_size(self, input_byte_length: int, chunk_spec: ArraySpec) -> int:
        raise NotImplementedError


def _picks(frames: np.ndarray) -> np.ndarray:
    """Which frames go into the dictionary: up to :data:`DICT_FRAMES` evenly spaced, about
    :data:`DICT_BYTES` in all, at least one."""
    per = max(frames[0].nbytes, 1)
    k = max(1, min(len(frames), DICT_FRAMES, DICT_BYTES // per))
    return np.unique(np.linspace(0, len(frames) - 1, k).round().astype(int))


def sample_dictionary(frames: np.ndarray | None) -> bytes:
    """A raw-content dictionary for a stream from its first episode's frames ``(T, ...)``: the
    bytes of up to :data:`DICT_FRAMES` evenly spaced frames, about :data:`DICT_BYTES` in all and
    at least one whole frame (8 zero bytes without frames)."""
    if frames is None or len(frames) == 0:
        return bytes(8)
    frames = np.asarray(frames)
    raw = b"".join(np.ascontiguousarray(frames[i]).tobytes() for i in _picks(frames))
    return raw if len(raw) >= 8 else raw + bytes(8 - len(raw))  # zstd wants a few bytes at least


def dictionary_pays(frames: np.ndarray | None, level: int) -> bool:
    """Whether a stream should keep its dictionary: True when, on up to :data:`TRIAL_FRAMES` of
    its first episode's frames that are not in the dictionary, one-frame chunks with it come out
    at least :data:`MIN_GAIN` smaller than plain zstd at the same level (or there are no such
    frames to try). Where it buys less — a camera whose frames share little, like a wrist camera
    moving with the gripper — plain zstd is the better layout: measured on real renders the
    dictionary cost that camera 1.16x the decode and 1.36x the encode time for 4 % less size."""
    if frames is None or len(frames) == 0:
        return True
    frames = np.asarray(frames)
    rest = np.setdiff1d(np.arange(len(frames)), _picks(frames))
    if len(rest) == 0:
        return True
    rest = rest[np.linspace(0, len(rest) - 1, min(len(rest), TRIAL_FRAMES)).round().astype(int)]
    with_dict = ZstdDictCodec(level=level, dictionary=sample_dictionary(frames), dict_type="raw").compressor()
    plain = zstandard.ZstdCompressor(level=level)
    a = sum(len(with_dict.compress(np.ascontiguousarray(frames[i]).data)) for i in rest)
    b = sum(len(plain.compress(np.ascontiguousarray(frames[i]).data)) for i in rest)
    return a <= (1 - MIN_GAIN) * b


register_codec(NAME, ZstdDictCodec)
