"""ACT/ALOHA HDF5 ingest: sim (raw frames) and real (JPEG rows + compress_len) layouts."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from ldp_data.errors import ConfigError, SourceError, SourceFieldError
from ldp_data.sources.aloha import JOINT_NAMES, AlohaOptions, AlohaSource, episode_files
from ldp_data.sources.base import ingest_sources, iter_factories, resize_images
from ldp_data.store import Store
from ldp_data.testing.aloha import write_act_episode_file
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint

cv2 = pytest.importorskip("cv2")

REAL_CAMS = ("cam_high", "cam_low", "cam_left_wrist")  # recording order differs from alphabetical


def read_one(path: Path, **opts: object):
    with AlohaSource(path, AlohaOptions(**opts)) as src:  # type: ignore[arg-type]
        src.validate()
        eps = list(src.iter_episodes())
    assert len(eps) == 1
    return eps[0]


def test_sim_layout_roundtrip(tmp_path: Path) -> None:
    src = write_act_episode_file(tmp_path / "episode_0.hdf5", length=10, cameras=("top", "angle"))
    ep = read_one(tmp_path / "episode_0.hdf5")
    assert sorted(ep.streams) == ["action", "obs/angle_image", "obs/qpos", "obs/qvel", "obs/top_image"]
    for cam in ("top", "angle"):
        np.testing.assert_array_equal(ep.streams[f"obs/{cam}_image"], src["frames"][cam])  # type: ignore[index]
    np.testing.assert_array_equal(ep.streams["obs/qpos"], src["qpos"])
    np.testing.assert_array_equal(ep.streams["obs/qvel"], src["qvel"])
    np.testing.assert_array_equal(ep.streams["action"], src["action"])
    assert ep.streams["action"].dtype == np.float32
    for name in ("obs/qpos", "obs/qvel", "action"):
        assert ep.stream_info[name].names == JOINT_NAMES
        assert ep.stream_info[name].rate_hz == 50.0
    assert ep.stream_info["obs/top_image"].rate_hz == 50.0
    assert ep.source_kind == "aloha" and ep.source_key == "episode_0"
    assert ep.success is None and ep.optimal is None  # ACT files record no success
    assert "sim" in ep.tags and ep.attrs["sim"] is True
    ep.validate()


def test_float64_qpos_is_accepted(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    src = write_act_episode_file(p, length=6)
    with h5py.File(p, "a") as f:
        del f["observations/qpos"]
        f["observations/qpos"] = np.asarray(src["qpos"], np.float64)
    ep = read_one(p)
    assert ep.streams["obs/qpos"].dtype == np.float32
    np.testing.assert_array_equal(ep.streams["obs/qpos"], src["qpos"])


def test_real_compressed_layout_equals_decoded_jpeg(tmp_path: Path) -> None:
    p = tmp_path / "episode_3.hdf5"
    src = write_act_episode_file(p, length=8, cameras=REAL_CAMS, compress=True, effort=True, sim=False, size=(48, 64))
    ep = read_one(p)
    assert sorted(ep.streams) == [
        "action", "obs/cam_high_image", "obs/cam_left_wrist_image", "obs/cam_low_image",
        "obs/effort", "obs/qpos", "obs/qvel",
    ]  # fmt: skip
    for cam in REAL_CAMS:
        rows = src["jpeg"][cam]  # type: ignore[index]
        expect = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in rows])
        got = ep.streams[f"obs/{cam}_image"]
        assert got.shape == (8, 48, 64, 3)
        np.testing.assert_array_equal(got, expect)  # what ACT's loader (cv2.imdecode) returns
        # JPEG is lossy, but the decoded frames are close to what was recorded
        assert np.abs(got.astype(int) - src["frames"][cam].astype(int)).mean() < 12  # type: ignore[index]
        assert ep.stream_info[f"obs/{cam}_image"].extra["jpeg"] is True
    # compress_len rows follow the recording order; each camera found its own row
    assert ep.stream_info["obs/cam_low_image"].extra["compress_len_row"] == 1
    assert ep.stream_info["obs/cam_left_wrist_image"].extra["compress_len_row"] == 2
    np.testing.assert_array_equal(ep.streams["obs/effort"], src["effort"])
    assert ep.stream_info["obs/effort"].names == JOINT_NAMES
    np.testing.assert_array_equal(ep.streams["obs/qpos"], src["qpos"])
    np.testing.assert_array_equal(ep.streams["action"], src["action"])
    assert "real" in ep.tags and ep.attrs["compress"] is True

    rgb = read_one(p, jpeg_channels="rgb", cameras=["cam_high"])
    np.testing.assert_array_equal(rgb.streams["obs/cam_high_image"], ep.streams["obs/cam_high_image"][..., ::-1])


def test_compressed_without_compress_len(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    src = write_act_episode_file(p, length=5, cameras=("cam_high",), compress=True, sim=False)
    with h5py.File(p, "a") as f:
        del f["compress_len"]
    ep = read_one(p)
    rows = src["jpeg"]["cam_high"]  # type: ignore[index]
    expect = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in rows])
    np.testing.assert_array_equal(ep.streams["obs/cam_high_image"], expect)


def test_camera_selection_and_resize(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    src = write_act_episode_file(p, length=6, cameras=REAL_CAMS, compress=True, sim=False, size=(48, 64))
    ep = read_one(p, cameras=["cam_left_wrist"], image_size=(16, 16))
    assert [s for s in ep.streams if s.endswith("_image")] == ["obs/cam_left_wrist_image"]
    got = ep.streams["obs/cam_left_wrist_image"]
    assert got.shape == (6, 16, 16, 3)
    rows = src["jpeg"]["cam_left_wrist"]  # type: ignore[index]
    decoded = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in rows])
    np.testing.assert_array_equal(got, resize_images(decoded, (16, 16)))
    assert ep.stream_info["obs/cam_left_wrist_image"].resize == "area 48x64->16x16"

    raw = tmp_path / "raw.hdf5"
    srcr = write_act_episode_file(raw, length=4, cameras=("top", "angle"), size=(30, 40))
    up = read_one(raw, cameras=["angle"], image_size=(60, 80))
    assert up.streams["obs/angle_image"].shape == (4, 60, 80, 3)
    assert up.stream_info["obs/angle_image"].resize == "bicubic 30x40->60x80"
    np.testing.assert_array_equal(up.streams["obs/angle_image"], resize_images(srcr["frames"]["angle"], (60, 80)))  # type: ignore[index]

    with pytest.raises(SourceFieldError, match=r"/observations/images/front: no such camera; the file has"):
        read_one(raw, cameras=["front"])
    with pytest.raises(ConfigError):
        AlohaOptions(cameras=[])


def test_flags_from_options_and_success(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    write_act_episode_file(p, length=4, success=False)
    assert read_one(p).optimal is False and read_one(p).success is False  # auto: from success
    assert read_one(p, optimality="optimal").optimal is True
    q = tmp_path / "episode_1.hdf5"
    write_act_episode_file(q, length=4)
    assert read_one(q, optimality="suboptimal").optimal is False
    assert read_one(q).optimal is None
    with pytest.raises(SourceFieldError, match="records no success"):
        read_one(q, optimality="from-success")
    hidden = read_one(q, no_actions=True)
    assert hidden.actions_hidden and "action" in hidden.streams


def test_episode_files_sorted_numerically(tmp_path: Path) -> None:
    for i in (10, 2, 0):
        write_act_episode_file(tmp_path / f"episode_{i}.hdf5", length=3, seed=i)
    assert [Path(p).name for p in episode_files([tmp_path])] == ["episode_0.hdf5", "episode_2.hdf5", "episode_10.hdf5"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="no .hdf5"):
        episode_files([empty])
    with pytest.raises(SourceError, match="no such file or directory"):
        episode_files([tmp_path / "missing.hdf5"])


def test_ingest_into_store_and_duplicates(tmp_path: Path) -> None:
    files = []
    for i in range(3):
        p = tmp_path / f"episode_{i}.hdf5"
        write_act_episode_file(p, length=5 + i, cameras=("top",), seed=i)
        files.append(str(p))
    opts = AlohaOptions(image_size=(16, 16), optimality="optimal")
    with Store.create(tmp_path / "s.zarr") as st:
        s = ingest_sources(st, iter_factories(files, lambda f: AlohaSource(f, opts)), command="ingest aloha", args={})
        assert len(s.added) == 3 and s.steps_added == 5 + 6 + 7
        again = ingest_sources(
            st, iter_factories(files, lambda f: AlohaSource(f, opts)), command="ingest aloha", args={}
        )
        assert again.added == [] and len(again.duplicates) == 3
    with Store.open(tmp_path / "s.zarr") as st:
        recs = st.episodes()
        assert [r.length for r in recs] == [5, 6, 7] and all(r.optimal for r in recs)
        assert st.stream_specs["obs/qpos"].names == JOINT_NAMES
        assert st.stream_specs["obs/qpos"].rate_hz == 50.0
        assert st.stream_specs["obs/top_image"].shape == [16, 16, 3]
        got = st.read_episode(recs[1].id)
        with h5py.File(files[1]) as f:
            np.testing.assert_array_equal(got["obs/qpos"], f["observations/qpos"][()])
            np.testing.assert_array_equal(got["action"], f["action"][()])
            np.testing.assert_array_equal(
                got["obs/top_image"], resize_images(f["observations/images/top"][()], (16, 16))
            )


# -- bad inputs: one-line errors naming file / episode / field, store unchanged --------------------


def _break_missing_action(p: Path) -> None:
    with h5py.File(p, "a") as f:
        del f["action"]


def _break_length_mismatch(p: Path) -> None:
    with h5py.File(p, "a") as f:
        frames = f["observations/images/cam_high"][()]
        del f["observations/images/cam_high"]
        f["observations/images/cam_high"] = frames[:-2]


def _break_corrupt_jpeg(p: Path) -> None:
    with h5py.File(p, "a") as f:
        ds = f["observations/images/cam_high"]
        row = ds[3]
        row[2:200] = 0x5A  # the start marker stays; the headers after it are garbage
        ds[3] = row


def _break_no_cameras(p: Path) -> None:
    with h5py.File(p, "a") as f:
        del f["observations/images"]
        del f["compress_len"]


@pytest.mark.parametrize(
    ("breaker", "needles"),
    [
        (_break_missing_action, ("SourceFieldError", "episode_9.hdf5: episode_9: /action: missing")),
        (_break_length_mismatch, ("/observations/images/cam_high: has 4 frames but /action has 6 steps",)),
        (_break_corrupt_jpeg, ("/observations/images/cam_high: row 3: cannot decode JPEG",)),
        (_break_no_cameras, ("episode_9: /observations/images: missing: the file has no cameras",)),
    ],
    ids=["missing-action", "length-mismatch", "corrupt-jpeg", "no-cameras"],
)
def test_bad_input_leaves_store_unchanged(tmp_path: Path, breaker, needles) -> None:  # type: ignore[no-untyped-def]
    store = tmp_path / "s.zarr"
    first = tmp_path / "first" / "episode_0.hdf5"
    first.parent.mkdir()
    write_act_episode_file(first, length=5, cameras=("cam_high",), compress=True, sim=False)
    run_cli("ingest", "aloha", str(first), "--store", str(store), "--image-size", "16", check=True)
    before = store_fingerprint(store)

    good = tmp_path / "batch" / "episode_1.hdf5"  # valid, ingested before the bad file is reached
    good.parent.mkdir()
    write_act_episode_file(good, length=6, cameras=("cam_high",), compress=True, sim=False, seed=1)
    bad = tmp_path / "batch" / "episode_9.hdf5"
    write_act_episode_file(bad, length=6, cameras=("cam_high",), compress=True, sim=False, seed=9)
    breaker(bad)
    proc = run_cli("ingest", "aloha", str(good.parent), "--store", str(store), "--image-size", "16")
    assert_one_line_error(proc, *needles)
    assert store_fingerprint(store) == before


def test_not_hdf5(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    p.write_bytes(b"not hdf5 at all")
    with pytest.raises(SourceError, match="not an HDF5 file"):
        AlohaSource(p)


def test_long_raw_episode_resized_in_blocks(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    src = write_act_episode_file(p, length=123, cameras=("top",), size=(24, 32))  # > RAW_BLOCK frames
    ep = read_one(p, image_size=(8, 8))
    np.testing.assert_array_equal(ep.streams["obs/top_image"], resize_images(src["frames"]["top"], (8, 8)))  # type: ignore[index]


def test_long_compressed_episode_decoded_in_blocks(tmp_path: Path) -> None:
    p = tmp_path / "episode_0.hdf5"
    src = write_act_episode_file(p, length=107, cameras=("cam_high",), compress=True, sim=False, size=(24, 32))
    rows = src["jpeg"]["cam_high"]  # type: ignore[index]
    decoded = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in rows])
    np.testing.assert_array_equal(read_one(p).streams["obs/cam_high_image"], decoded)
    small = read_one(p, image_size=(8, 12)).streams["obs/cam_high_image"]
    np.testing.assert_array_equal(small, resize_images(decoded, (8, 12)))
