"""``ldp_data.zstd_dict``: zstd with a dictionary kept in the array's metadata (an optional
image layout, ``--image-codec zstd-dict:N``).

One frame per chunk compresses poorly on its own: most of a frame (the table, the robot, the
background) is in every other frame of the same camera, but a one-frame zstd chunk cannot refer
to them. A zstd *dictionary* trained on a sample of the stream's frames gives every chunk that
shared context, so one-frame chunks compress like multi-frame ones (on real 84x84 robosuite
renders: 0.65x the PNG-per-frame size, against 1.14x for plain one-frame zstd chunks and 0.73x
for the default 4-frame chunks) while a random frame still costs one small decompression.

The dictionary is trained when the stream is created, on the frames of the first episode that
has it (``zstandard.train_dictionary``; a raw-content dictionary of evenly spaced sample frames
when there are too few to train on), and stored base64-encoded in the codec's configuration in
the array's ``zarr.json``, so the array is self-contained.

This is not a zarr core codec: zarr-python reads such an array once this module is imported
(``import ldp_data.store.zstd_dict`` registers it; an installed ldp-data also declares it under
the ``zarr.codecs`` entry point); other zarr implementations do not. The default layout stays
plain ``zstd``.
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

if TYPE_CHECKING:
    from zarr.core.array_spec import ArraySpec
    from zarr.core.buffer import Buffer

NAME = "ldp_data.zstd_dict"
DICT_BYTES = 112_640  # zstd's default dictionary size (110 KiB)


@dataclass(frozen=True)
class ZstdDictCodec(BytesBytesCodec):
    """zstd at ``level`` with ``dictionary`` (a zstd dictionary, trained or raw content)."""

    is_fixed_size = False
    level: int
    dictionary: bytes

    def __init__(self, *, level: int = 3, dictionary: bytes | str) -> None:
        if isinstance(dictionary, str):
            dictionary = base64.b64decode(dictionary)
        object.__setattr__(self, "level", int(level))
        object.__setattr__(self, "dictionary", bytes(dictionary))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ZstdDictCodec:
        _, config = parse_named_configuration(data, NAME)
        return cls(**config)

    def to_dict(self) -> dict[str, Any]:
        return {"name": NAME, "configuration": {"level": self.level,
                                                "dictionary": base64.b64encode(self.dictionary).decode("ascii")}}

    def zstd_dict(self) -> zstandard.ZstdCompressionDict:
        return zstandard.ZstdCompressionDict(self.dictionary)

    def compressor(self) -> zstandard.ZstdCompressor:
        return zstandard.ZstdCompressor(level=self.level, dict_data=self.zstd_dict())

    def decompressor(self) -> zstandard.ZstdDecompressor:
        return zstandard.ZstdDecompressor(dict_data=self.zstd_dict())

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer:
        def run() -> Buffer:
            raw = self.decompressor().decompress(chunk_bytes.as_numpy_array().tobytes())
            return chunk_spec.prototype.buffer.from_bytes(raw)

        return await asyncio.to_thread(run)

    async def _encode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer | None:
        def run() -> Buffer:
            return chunk_spec.prototype.buffer.from_bytes(self.compressor().compress(chunk_bytes.as_numpy_array().tobytes()))

        return await asyncio.to_thread(run)

    def compute_encoded_size(self, input_byte_length: int, chunk_spec: ArraySpec) -> int:
        raise NotImplementedError


def train(frames: np.ndarray, level: int) -> bytes:
    """A dictionary for a stream from its first frames ``(T, ...)``: trained when zstd can train
    on them, else the raw bytes of evenly spaced frames (up to :data:`DICT_BYTES`)."""
    frames = np.ascontiguousarray(frames)
    samples = [f.tobytes() for f in frames]
    try:
        if len(samples) >= 8:
            return zstandard.train_dictionary(DICT_BYTES, samples, level=level).as_bytes()  # type: ignore[no-any-return]
    except zstandard.ZstdError:
        pass
    per = max(frames[0].nbytes, 1)
    k = max(1, min(len(samples), DICT_BYTES // per))
    picks = np.linspace(0, len(samples) - 1, k).astype(int)
    raw = b"".join(samples[i] for i in picks)[:DICT_BYTES]
    return raw if len(raw) >= 8 else raw + bytes(8 - len(raw))  # zstd wants a few bytes at least


register_codec(NAME, ZstdDictCodec)
