"""Unit tests of the teleop building blocks: image decoding and the resampling rules."""

from __future__ import annotations

import io

import numpy as np
import pytest

from ldp_data.sources.teleop import sync
from ldp_data.sources.teleop.images import BadImage, decode_compressed, decode_image, decode_raw


def _raw(img: np.ndarray, encoding: str, pad: int = 0, big: bool = False) -> dict:
    h, w = img.shape[:2]
    row = img.reshape(h, -1)
    if img.dtype == np.uint16:
        row = row.astype(">u2" if big else "<u2").view(np.uint8).reshape(h, -1)
    data = np.zeros((h, row.shape[1] + pad), dtype=np.uint8)
    data[:, : row.shape[1]] = row
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": int(big), "step": data.shape[1],
            "data": data.tobytes()}


def test_raw_encodings_and_row_step() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_raw(_raw(rgb, "rgb8", pad=3)), rgb)
    np.testing.assert_array_equal(decode_raw(_raw(rgb[..., ::-1].copy(), "bgr8", pad=1)), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(decode_raw(_raw(rgba, "rgba8")), rgb)
    mono = rgb[..., 0].copy()
    np.testing.assert_array_equal(decode_raw(_raw(mono[..., None], "mono8", pad=2)), np.repeat(mono[..., None], 3, 2))
    m16 = (mono.astype(np.uint16) << 8) | 0x55
    for big in (False, True):
        np.testing.assert_array_equal(decode_raw(_raw(m16[..., None], "mono16", big=big))[..., 0], mono)


def test_raw_malformed() -> None:
    img = np.zeros((4, 4, 3), np.uint8)
    msg = _raw(img, "rgb8")
    msg["data"] = msg["data"][:30]
    with pytest.raises(BadImage, match=r"image data is 30 bytes, expected step\*height = 12\*4 = 48"):
        decode_raw(msg)
    with pytest.raises(BadImage, match="row step 5 is shorter"):
        decode_raw(dict(_raw(img, "rgb8"), step=5))
    with pytest.raises(BadImage, match="unsupported image encoding 'yuv9'"):
        decode_raw(dict(_raw(img, "rgb8"), encoding="yuv9"))


def test_compressed_png_jpeg_resize() -> None:
    from PIL import Image

    img = np.zeros((40, 60, 3), np.uint8)
    img[:20] = (200, 10, 10)
    img[20:] = (10, 10, 200)
    for fmt in ("PNG", "JPEG"):
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format=fmt, quality=95)
        out = decode_image({"format": fmt.lower(), "data": buf.getvalue()}, (20, 30))
        assert out.shape == (20, 30, 3)
        assert abs(int(out[2, 5, 0]) - 200) <= 6 and abs(int(out[-3, 5, 2]) - 200) <= 6
    with pytest.raises(BadImage, match=r"cannot decode jpeg image of 10 bytes"):
        decode_compressed({"format": "jpeg", "data": b"\xff\xd8\xff\xe0\x00\x10JFIF"})
    with pytest.raises(BadImage, match="compressed depth"):
        decode_compressed({"format": "16UC1; compressedDepth png", "data": b"x" * 20})


def test_hold_never_uses_the_future() -> None:
    times = np.array([0, 100, 200, 300], dtype=np.int64)
    valid = np.array([True, True, False, True])
    steps = np.array([-5, 0, 50, 150, 210, 299, 460], dtype=np.int64)
    sel = sync.select(times, valid, steps, "hold", max_age_ns=100)
    assert sel.status.tolist() == [sync.BEFORE_FIRST, sync.OK, sync.OK, sync.OK, sync.BAD, sync.BAD, sync.STALE]
    assert sel.i0[1:4].tolist() == [0, 0, 1]
    assert np.all(times[sel.i0[sel.status == sync.OK]] <= steps[sel.status == sync.OK])


def test_nearest_and_linear() -> None:
    times = np.array([0, 100, 200], dtype=np.int64)
    vals = np.array([[0.0], [10.0], [20.0]])
    valid = np.ones(3, bool)
    steps = np.array([40, 60, 150, 260], dtype=np.int64)
    near = sync.select(times, valid, steps, "nearest", 50)
    assert near.i0[:3].tolist() == [0, 1, 1] and near.status.tolist() == [0, 0, 0, sync.STALE]
    lin = sync.select(times, valid, steps, "linear", 100)
    out = sync.apply(vals, lin, "linear")
    np.testing.assert_allclose(out[:3, 0], [4.0, 6.0, 15.0])
    assert lin.status[3] == sync.OK and out[3, 0] == 20.0  # no later sample: falls back to hold within max_age


def test_slerp_quaternions() -> None:
    yaw = np.array([0.0, np.pi / 2])
    q = np.stack([np.zeros(2), np.zeros(2), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    vals = np.concatenate([np.zeros((2, 3)), q], axis=1)
    sel = sync.select(np.array([0, 100]), np.ones(2, bool), np.array([50]), "slerp", 100)
    out = sync.apply(vals, sel, "slerp", quat_slots=[3])
    np.testing.assert_allclose(out[0, 3:], [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-12)
    # antipodal representation of the same end rotation still takes the short path
    vals[1, 3:] *= -1
    out2 = sync.apply(vals, sel, "slerp", quat_slots=[3])
    np.testing.assert_allclose(np.abs(out2[0, 3:]), np.abs(out[0, 3:]), atol=1e-12)


def test_grid() -> None:
    g = sync.make_grid(1_000, 1_000 + 1_000_000_000, 30.0)
    assert len(g) == 31 and g[0] == 1_000 and g[-1] == 1_000 + 1_000_000_000
