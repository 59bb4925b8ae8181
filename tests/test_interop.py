"""Interop round trips: store → HF datasets / LeRobot v3.0 / DP zarr → (store), and bad inputs."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ldp_data.episode import Episode
from ldp_data.errors import ConfigError, MissingDependencyError, QueryError, StoreFormatError
from ldp_data.interop.common import ingest_with_splits
from ldp_data.interop.dp_zarr import export_dp_zarr
from ldp_data.interop.hf import HFSource, export_hf
from ldp_data.interop.lerobot import LeRobotSource, export_lerobot
from ldp_data.interop.robomimic import export_robomimic
from ldp_data.store import Store
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint
from tests.interop_fixtures import build_store, make_episode

RECORD_FIELDS = ("length", "source_kind", "source_uri", "source_key", "content_hash", "task", "optimal",
                 "has_actions", "actions_stripped", "success", "quality", "tags", "splits", "streams", "terminal_obs")


def ingest(kind: str, path: Path, store_path: Path) -> dict:
    splits: dict[int, dict[str, str]] = {}
    cls = HFSource if kind == "hf" else LeRobotSource
    with Store.open_or_create(store_path, command=f"ingest {kind}") as st:
        return ingest_with_splits(st, [lambda: cls(path, splits)], splits, command=f"ingest {kind}", args={})


def assert_same_episodes(a_path: Path, b_path: Path, ids: list[int] | None = None) -> None:
    """Episodes ``ids`` of store A equal store B's episodes 0.. in every record field, attrs,
    report, stream spec and every step of every stream (pixels bit for bit)."""
    with Store.open(a_path) as a, Store.open(b_path) as b:
        recs_a = [a.episode(i) for i in ids] if ids is not None else a.episodes()
        recs_b = b.episodes()
        assert len(recs_a) == len(recs_b)
        for ra, rb in zip(recs_a, recs_b, strict=True):
            for f in RECORD_FIELDS:
                assert getattr(ra, f) == getattr(rb, f), (ra.id, f, getattr(ra, f), getattr(rb, f))
            assert a.episode_attrs(ra.id) == b.episode_attrs(rb.id)
            assert a.episode_report(ra.id) == b.episode_report(rb.id)
            xa, xb = a.read_episode(ra.id), b.read_episode(rb.id)
            assert sorted(xa) == sorted(xb)
            for k in xa:
                assert xa[k].dtype == xb[k].dtype, k
                np.testing.assert_array_equal(xa[k], xb[k], err_msg=f"episode {ra.id} {k}")
        for name, spec in b.stream_specs.items():
            assert a.stream_specs[name] == spec, name


# -- Hugging Face --------------------------------------------------------------------------------
def test_hf_round_trip_is_lossless(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", depth=True)
    res = export_hf(Store.open(src), tmp_path / "hf")
    assert (res.episodes, res.frames) == (5, sum(9 + i for i in range(5)))
    summary = ingest("hf", tmp_path / "hf", tmp_path / "back.zarr")
    assert summary["added"] == 5 and summary["splits_set"] == 5
    assert_same_episodes(src, tmp_path / "back.zarr")
    # the same episodes again are recognised (equal content hashes): nothing added
    assert ingest("hf", tmp_path / "hf", tmp_path / "back.zarr")["duplicates"] == 5


def test_hf_export_opens_with_datasets(tmp_path: Path) -> None:
    import datasets

    src = build_store(tmp_path / "src.zarr", depth=True)
    export_hf(Store.open(src), tmp_path / "hf")
    ds = datasets.load_from_disk(str(tmp_path / "hf"))
    st = Store.open(src)
    assert ds.num_rows == st.n_steps
    assert isinstance(ds.features["obs/agentview_image"], datasets.Image)
    assert isinstance(ds.features["obs/depth_image"], datasets.Image)
    assert ds.features["optimal"] == datasets.Value("bool")
    rec = st.episode(3)
    row = ds[rec.start + 2]
    assert row["episode_index"] == 3 and row["frame_index"] == 2 and row["index"] == rec.start + 2
    frames = st.read_steps(3, 2, 3)
    np.testing.assert_array_equal(np.asarray(row["obs/agentview_image"]), frames["obs/agentview_image"][0])
    np.testing.assert_array_equal(np.asarray(row["obs/depth_image"])[..., None], frames["obs/depth_image"][0])
    np.testing.assert_array_equal(np.asarray(row["obs/eef_pos"], np.float32), frames["obs/eef_pos"][0])
    assert row["optimal"] is rec.optimal and row["success"] is rec.success and row["has_actions"] is True
    assert row["tags"] == sorted(rec.tags) and row["task"] == rec.task and row["quality"] == (rec.quality or "")
    assert row["split/default"] == rec.splits["default"]
    # the unknown tristates are nulls; the action-free episode's rows have NaN actions, mask false
    unknown = st.episodes("optimal=unknown")[0]
    assert ds[unknown.start]["optimal"] is None
    af = st.episodes("has_actions=false")[0]
    r = ds[af.start]
    assert r["has_actions"] is False and r["action_valid"] is False and all(np.isnan(r["action"]))
    last = ds[rec.stop - 1]  # terminal observation: no action
    assert last["action_valid"] is False
    side = json.loads((tmp_path / "hf" / "ldp_data.json").read_text())
    assert side["episodes"][3]["source_key"] == rec.source_key and side["episodes"][3]["attrs"] == st.episode_attrs(3)


def test_hf_robomimic_round_trip(make_robomimic, tmp_path: Path) -> None:  # noqa: ANN001
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

    f = make_robomimic("lift.hdf5", n_demos=3, length=10, image_size=32)
    src = tmp_path / "rm.zarr"
    with Store.open_or_create(src, command="ingest robomimic") as st:
        ingest_sources(st, [lambda: RobomimicSource(str(f), RobomimicOptions())], command="ingest robomimic", args={})
    export_hf(Store.open(src), tmp_path / "hf")
    ingest("hf", tmp_path / "hf", tmp_path / "back.zarr")
    assert_same_episodes(src, tmp_path / "back.zarr")


def test_hf_selection_by_query_and_split(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr")
    st = Store.open(src)
    want = [r.id for r in st.episodes("split:default=train and has_actions=true")]
    res = export_hf(st, tmp_path / "hf", where="has_actions=true", split="default=train")
    assert res.episodes == len(want) > 0
    ingest("hf", tmp_path / "hf", tmp_path / "back.zarr")
    assert_same_episodes(src, tmp_path / "back.zarr", ids=want)


def test_hf_import_of_a_foreign_dataset(tmp_path: Path) -> None:
    """A save_to_disk folder that ldp-data did not write: episode_index + image + vector columns."""
    import datasets

    rng = np.random.default_rng(3)
    imgs = rng.integers(0, 256, (7, 8, 8, 3), dtype=np.uint8)
    from PIL import Image

    ds = datasets.Dataset.from_dict(
        {"episode_index": [0, 0, 0, 1, 1, 1, 1], "front": [Image.fromarray(x) for x in imgs],
         "action": rng.normal(size=(7, 2)).astype(np.float32).tolist(), "task": ["push"] * 7},
        features=datasets.Features({"episode_index": datasets.Value("int64"), "front": datasets.Image(),
                                    "action": datasets.Sequence(datasets.Value("float32"), length=2),
                                    "task": datasets.Value("string")}))
    ds.save_to_disk(str(tmp_path / "foreign"))
    assert ingest("hf", tmp_path / "foreign", tmp_path / "s.zarr")["added"] == 2
    st = Store.open(tmp_path / "s.zarr")
    recs = st.episodes()
    assert [r.length for r in recs] == [3, 4] and recs[0].optimal is None and recs[0].task == "push"
    assert recs[0].source_kind == "hf" and recs[1].has_actions
    np.testing.assert_array_equal(st.read_episode(1)["obs/front_image"], imgs[3:])


# -- LeRobot ---------------------------------------------------------------------------------------
def test_lerobot_export_matches_v30_fields(tmp_path: Path) -> None:
    import pandas as pd

    src = build_store(tmp_path / "src.zarr")
    st = Store.open(src)
    res = export_lerobot(st, tmp_path / "lr", drop_action_free=True)
    kept = st.episodes("has_actions=true")
    assert res.episodes == len(kept) == 4 and res.dropped_action_free == 1
    root = tmp_path / "lr"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    # every episode ends in a final observation (no action): it is left out of the frame table
    assert info["total_episodes"] == 4 and info["total_frames"] == sum(r.length - 1 for r in kept)
    assert info["total_tasks"] == 2 and info["splits"] == {"train": "0:4"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    f = info["features"]
    assert f["observation.images.agentview"] == {"dtype": "image", "shape": [12, 12, 3],
                                                 "names": ["height", "width", "channels"]}
    assert f["observation.eef_pos"] == {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]}
    assert f["action"] == {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]}
    assert f["next.reward"]["shape"] == [1] and f["next.done"]["dtype"] == "bool"
    assert f["state"] == {"dtype": "float64", "shape": [6], "names": None}  # (2, 3) flattened
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k]["shape"] == [1]
    assert f["timestamp"]["dtype"] == "float32" and f["index"]["dtype"] == "int64"
    for k in ("is_action_valid", "episode_is_optimal", "episode_has_actions", "episode_success"):
        assert k in f
    assert "action_is_valid" not in f  # LeRobot would take it for an action output (prefix match)
    assert f["observation.state"] == {"dtype": "float32", "shape": [3],
                                      "names": ["eef_pos.x", "eef_pos.y", "eef_pos.z"]}

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert sorted(tasks.index) == ["can", "lift"] and sorted(tasks["task_index"]) == [0, 1]  # canonical names

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == [0, 1, 2, 3]
    start = 0
    for e, rec in zip(eps, kept, strict=True):
        assert e["length"] == rec.length - 1 and e["tasks"] == [rec.task]
        assert (e["dataset_from_index"], e["dataset_to_index"]) == (start, start + rec.length - 1)
        assert (e["data/chunk_index"], e["data/file_index"]) == (0, 0)
        assert e["stats/action/count"] == [rec.length - 1]  # the final row has no action
        start += rec.length - 1

    pf = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert pf.metadata.num_row_groups == 4  # one row group per episode
    hf_meta = json.loads(pf.schema_arrow.metadata[b"huggingface"])
    assert hf_meta["info"]["features"]["observation.images.agentview"]["_type"] == "Image"
    frames = pf.read()
    assert set(f) == set(frames.column_names)
    assert frames.column("index").to_pylist() == list(range(info["total_frames"]))
    ep_col = np.asarray(frames.column("episode_index"))
    for e in eps:
        assert (ep_col[e["dataset_from_index"]:e["dataset_to_index"]] == e["episode_index"]).all()
    # per-frame flags equal the episode's
    rec = kept[1]
    sl = slice(eps[1]["dataset_from_index"], eps[1]["dataset_to_index"])
    assert set(np.asarray(frames.column("episode_is_optimal"))[sl]) == {{True: 1, False: 0, None: -1}[rec.optimal]}
    assert np.asarray(frames.column("is_action_valid"))[sl].tolist() == [True] * (rec.length - 1)
    np.testing.assert_allclose(np.asarray(frames.column("timestamp"))[sl], np.arange(rec.length - 1) / 20, rtol=1e-6)

    stats = json.loads((root / "meta/stats.json").read_text())
    acts = np.concatenate([st.read_episode(r.id)["action"][:-1] for r in kept])
    np.testing.assert_allclose(stats["action"]["mean"], acts.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["action"]["std"], acts.std(0), rtol=1e-5)
    np.testing.assert_allclose(stats["action"]["min"], acts.min(0), rtol=1e-6)
    assert stats["action"]["count"] == [len(acts)]
    assert np.asarray(stats["observation.images.agentview"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}

    # LeRobot reads the frames with datasets' parquet loader and the features from info.json
    import datasets

    from ldp_data.interop.lerobot import _hf_features

    loaded = datasets.load_dataset("parquet", data_files=str(root / "data/chunk-000/file-000.parquet"),
                                   split="train", cache_dir=str(tmp_path / "hf_cache"), features=_hf_features(f))
    assert loaded.num_rows == info["total_frames"]
    first = loaded[eps[1]["dataset_from_index"]]  # frame 0 of kept[1]
    np.testing.assert_array_equal(np.asarray(first["observation.images.agentview"]),
                                  st.read_steps(rec.id, 0, 1)["obs/agentview_image"][0])
    assert first["episode_index"] == 1 and first["frame_index"] == 0

    side = pq.read_table(root / "meta/ldp_episodes.parquet").to_pylist()
    assert [s["is_optimal"] for s in side] == [{True: 1, False: 0, None: -1}[r.optimal] for r in kept]
    assert [s["tags"] for s in side] == [sorted(r.tags) for r in kept]


def test_lerobot_round_trip(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr")
    st = Store.open(src)
    export_lerobot(st, tmp_path / "lr", where="has_actions=true")
    ingest("lerobot", tmp_path / "lr", tmp_path / "back.zarr")
    assert_same_episodes(src, tmp_path / "back.zarr", ids=[r.id for r in st.episodes("has_actions=true")])


def test_lerobot_foreign_v30_without_sidecars(tmp_path: Path) -> None:
    """Our export minus the ldp-data files is a plain LeRobot v3.0 dataset: it imports with
    conventional names, unknown optimality and success from next.success."""
    src = build_store(tmp_path / "src.zarr", action_free=())
    st = Store.open(src)
    export_lerobot(st, tmp_path / "lr")
    (tmp_path / "lr/meta/ldp_data.json").unlink()
    (tmp_path / "lr/meta/ldp_episodes.parquet").unlink()
    ingest("lerobot", tmp_path / "lr", tmp_path / "back.zarr")
    b = Store.open(tmp_path / "back.zarr")
    assert b.n_episodes == st.n_episodes
    for ra, rb in zip(st.episodes(), b.episodes(), strict=True):
        assert rb.source_kind == "lerobot" and rb.optimal is None and rb.task == ra.task
        # a plain LeRobot reader sees the frames that have an action: the final observation
        # lives in ldp-data's own meta/ldp_final_obs.parquet
        m = ra.length - 1
        assert rb.length == m
        xa, xb = st.read_episode(ra.id), b.read_episode(rb.id)
        np.testing.assert_array_equal(xa["obs/agentview_image"][:m], xb["obs/agentview_image"])
        np.testing.assert_array_equal(xa["action"][:m], xb["action"])
        assert np.isfinite(xb["action"]).all()
        np.testing.assert_array_equal(xa["reward"][:m], xb["reward"])
        np.testing.assert_array_equal(xa["state"].reshape(ra.length, -1)[:m], xb["state"])
        np.testing.assert_array_equal(xa["obs/eef_pos"][:m], xb["obs/state"])  # observation.state
    assert b.stream_specs["obs/eef_pos"].names == ["x", "y", "z"]


def _write_v21(root: Path, lengths: list[int], size: int = 10) -> dict:
    """A LeRobot v2.1 folder written by hand from formats.md §5.2 (one parquet per episode)."""
    import datasets
    import pyarrow as pa

    rng = np.random.default_rng(7)
    feats = {
        "observation.images.top": {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    hf = datasets.Features({
        "observation.images.top": datasets.Image(),
        "observation.state": datasets.Sequence(datasets.Value("float32"), length=2),
        "action": datasets.Sequence(datasets.Value("float32"), length=2),
        "next.success": datasets.Value("bool"), "timestamp": datasets.Value("float32"),
        "frame_index": datasets.Value("int64"), "episode_index": datasets.Value("int64"),
        "index": datasets.Value("int64"), "task_index": datasets.Value("int64"),
    })
    from ldp_data.interop._arrow import image_array, vector_array

    truth: dict = {"images": [], "state": [], "action": []}
    (root / "meta").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    g = 0
    eps = []
    for e, n in enumerate(lengths):
        img = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
        state = rng.normal(size=(n, 2)).astype(np.float32)
        act = rng.normal(size=(n, 2)).astype(np.float32)
        truth["images"].append(img)
        truth["state"].append(state)
        truth["action"].append(act)
        cols = {
            "observation.images.top": image_array(img), "observation.state": vector_array(state),
            "action": vector_array(act), "next.success": pa.array(np.arange(n) == n - 1 if e == 0 else np.zeros(n, bool)),
            "timestamp": pa.array((np.arange(n) / 10).astype(np.float32)), "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.full(n, e)), "index": pa.array(np.arange(g, g + n)),
            "task_index": pa.array(np.full(n, e % 2)),
        }
        schema = hf.arrow_schema
        pq.write_table(pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema),
                       root / f"data/chunk-000/episode_{e:06d}.parquet")
        eps.append({"episode_index": e, "tasks": [["pick", "place"][e % 2]], "length": n})
        g += n
    info = {"codebase_version": "v2.1", "robot_type": "toy", "total_episodes": len(lengths), "total_frames": g,
            "total_tasks": 2, "total_videos": 0, "total_chunks": 1, "chunks_size": 1000, "fps": 10,
            "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": feats}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in eps))
    (root / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": "pick"}\n{"task_index": 1, "task": "place"}\n')
    return truth


def test_lerobot_v21_folder_ingests(tmp_path: Path) -> None:
    truth = _write_v21(tmp_path / "v21", [5, 7, 4])
    res = ingest("lerobot", tmp_path / "v21", tmp_path / "s.zarr")
    assert res["added"] == 3
    st = Store.open(tmp_path / "s.zarr")
    recs = st.episodes()
    assert [r.length for r in recs] == [5, 7, 4]
    assert [r.task for r in recs] == ["pick", "place", "pick"]
    assert [r.success for r in recs] == [True, False, False] and all(r.optimal is None for r in recs)
    assert recs[0].source_key == "episode_000000" and st.episode_attrs(0)["lerobot"]["codebase_version"] == "v2.1"
    for i, r in enumerate(recs):
        d = st.read_episode(r.id)
        np.testing.assert_array_equal(d["obs/top_image"], truth["images"][i])
        np.testing.assert_array_equal(d["obs/state"], truth["state"][i])
        np.testing.assert_array_equal(d["action"], truth["action"][i])
    assert st.stream_specs["obs/state"].names == ["x", "y"] and st.stream_specs["obs/state"].rate_hz == 10


def test_lerobot_video_needs_pyav(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without PyAV, video features give an error naming the install line (PyAV hidden here)."""
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` raises ImportError, as when absent
    _write_v21(tmp_path / "v21", [3])
    info = json.loads((tmp_path / "v21/meta/info.json").read_text())
    info["features"]["observation.images.top"]["dtype"] = "video"
    (tmp_path / "v21/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(MissingDependencyError, match="pip install av"):
        LeRobotSource(tmp_path / "v21").validate()
    with pytest.raises(MissingDependencyError, match="pip install av"):
        export_lerobot(Store.open(build_store(tmp_path / "s.zarr", action_free=())), tmp_path / "lr", video=True)
    assert not (tmp_path / "lr").exists()


def assert_frames_match(got: np.ndarray, want: np.ndarray, *, channel_atol: float = 4.0, pixel_mae: float = 4.0) -> None:
    """Lossy video frames against the originals: each frame's per-channel mean within
    ``channel_atol`` levels and the mean absolute per-pixel error under ``pixel_mae``."""
    got, want = got.astype(float), want.astype(float)
    assert got.shape == want.shape, (got.shape, want.shape)
    np.testing.assert_allclose(got.mean(axis=(1, 2)), want.mean(axis=(1, 2)), atol=channel_atol)
    mae = np.abs(got - want).mean(axis=(1, 2, 3))
    assert (mae < pixel_mae).all(), mae


def assert_frames_match_and_check_is_sharp(got: np.ndarray, want: np.ndarray) -> None:
    assert_frames_match(got, want)
    for name, wrong in (("RGB/BGR swap", got[..., ::-1]), ("horizontal flip", got[:, :, ::-1]),
                        ("vertical flip", got[:, ::-1]), ("transpose", got.transpose(0, 2, 1, 3))):
        with pytest.raises(AssertionError):
            assert_frames_match(wrong, want)
            pytest.fail(f"a {name} would pass the video check")


def _ramp_store(path: Path, lengths: list[int]) -> Path:
    """Smooth 64×64 frames whose brightness encodes (episode, frame): video-friendly and checkable."""
    yy, xx = np.mgrid[0:64, 0:64]
    with Store.open_or_create(path, command="t") as st, st.operation("t"):
        for e, n in enumerate(lengths):
            level = 40 + 6 * np.arange(n) + 50 * e
            # x and y ramps of different slopes and a distinct level per channel: a flip, a transpose
            # or an RGB/BGR swap changes the picture far more than the codec does
            ramp = xx // 2 + yy // 6
            img = np.clip(level[:, None, None, None] + ramp[None, :, :, None] + np.array([0, 25, 50]), 0, 255)
            st.append_episode(Episode(
                streams={"obs/front_image": img.astype(np.uint8), "action": np.full((n, 2), e, np.float32)},
                source_kind="t", source_uri="t", source_key=str(e), optimal=True))
    return path


@pytest.mark.parametrize("codec", ["libsvtav1", "libx264"])
def test_lerobot_video_round_trip(tmp_path: Path, codec: str) -> None:
    av = pytest.importorskip("av", reason="PyAV is not installed: video export/import cannot run here")
    if codec not in av.codecs_available:
        pytest.skip(f"this PyAV has no {codec} encoder")
    src = _ramp_store(tmp_path / "src.zarr", [12, 20, 9])
    res = export_lerobot(Store.open(src), tmp_path / "lr", video=True, video_codec=codec)
    assert res.extra["video"] == ["observation.images.front"]
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    ft = info["features"]["observation.images.front"]
    assert ft["dtype"] == "video" and ft["info"]["video.fps"] == 20 and ft["info"]["video.pix_fmt"] == "yuv420p"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert "observation.images.front" not in pq.read_schema(tmp_path / "lr/data/chunk-000/file-000.parquet").names
    eps = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["videos/observation.images.front/from_timestamp"] for e in eps] == [0.0, 12 / 20, 32 / 20]
    assert (tmp_path / "lr/videos/observation.images.front/chunk-000/file-000.mp4").exists()
    ingest("lerobot", tmp_path / "lr", tmp_path / "back.zarr")
    a, b = Store.open(src), Store.open(tmp_path / "back.zarr")
    for ra, rb in zip(a.episodes(), b.episodes(), strict=True):
        # lossy, but every frame is the right one, the right way round, with its channels in order
        assert_frames_match_and_check_is_sharp(b.read_episode(rb.id)["obs/front_image"],
                                               a.read_episode(ra.id)["obs/front_image"])
        np.testing.assert_array_equal(a.read_episode(ra.id)["action"], b.read_episode(rb.id)["action"])


def test_lerobot_v21_with_videos_ingests(tmp_path: Path) -> None:
    av = pytest.importorskip("av", reason="PyAV is not installed: video import cannot run here")
    root = tmp_path / "v21"
    truth = _write_v21(root, [6, 8], size=64)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.top"]["dtype"] = "video"
    info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    (root / "meta/info.json").write_text(json.dumps(info))
    yy, xx = np.mgrid[0:64, 0:64]
    for e, n in enumerate([6, 8]):
        frames = np.clip((30 + 20 * np.arange(n) + 40 * e)[:, None, None, None] + (xx // 2 + yy // 6)[None, :, :, None]
                         + np.array([0, 25, 50]), 0, 255).astype(np.uint8)
        truth["images"][e] = frames
        path = root / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as out:
            s = out.add_stream("mpeg4", rate=10)
            s.width = s.height = 64
            s.pix_fmt = "yuv420p"
            for i, f in enumerate(frames):
                vf = av.VideoFrame.from_ndarray(f, format="rgb24")
                vf.pts = i
                for p in s.encode(vf):
                    out.mux(p)
            for p in s.encode():
                out.mux(p)
    ingest("lerobot", root, tmp_path / "s.zarr")
    st = Store.open(tmp_path / "s.zarr")
    for e, rec in enumerate(st.episodes()):
        assert_frames_match_and_check_is_sharp(st.read_episode(rec.id)["obs/top_image"], truth["images"][e])
        np.testing.assert_array_equal(st.read_episode(rec.id)["action"], truth["action"][e])


@pytest.mark.slow
@pytest.mark.lerobot
def test_lerobot_dataset_loads_export(tmp_path: Path) -> None:
    """Optional: LeRobot's own loader opens the export (skipped unless lerobot imports here)."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # noqa: BLE001 - any import failure means: not available here
        pytest.skip(f"lerobot is not importable here ({type(exc).__name__}: {exc})")
    from lerobot.datasets.utils import dataset_to_policy_features

    src = _dropout_store(tmp_path / "src.zarr")
    export_lerobot(Store.open(src), tmp_path / "lr")
    ds = LeRobotDataset("local/ldp-export", root=tmp_path / "lr")
    st = Store.open(src)
    recs = st.episodes()
    kept = [r.length - 1 if r.terminal_obs else r.length for r in recs]
    assert len(ds) == sum(kept) and ds.num_episodes == st.n_episodes
    item = ds[3]
    np.testing.assert_allclose(item["action"].numpy(), st.read_frame("action", 3), rtol=1e-6)
    # what LeRobot's policies take from the features: one action output, observation.state
    pf = dataset_to_policy_features(ds.meta.features)
    assert [k for k, v in pf.items() if v.type.name == "ACTION"] == ["action"]
    assert pf["observation.state"].shape == (3,) and pf["observation.images.front"].type.name == "VISUAL"
    # 16-step action windows (DiffusionPolicy's horizon): never NaN, padded past each end
    win = LeRobotDataset("local/ldp-export", root=tmp_path / "lr",
                         delta_timestamps={"action": [i / ds.fps for i in range(16)]})
    start = 0
    for rec, m in zip(recs, kept, strict=True):
        x = st.read_episode(rec.id)
        for t in range(m):
            it = win[start + t]
            assert np.isfinite(it["action"].numpy()).all()
            assert it["action_is_pad"].numpy().tolist() == [t + k >= m for k in range(16)]
            idx = np.minimum(np.arange(t, t + 16), m - 1)
            ok = x["action_valid"][idx]
            np.testing.assert_array_equal(it["action"].numpy()[ok], x["action"][idx][ok])
        start += m


# -- Diffusion Policy zarr ---------------------------------------------------------------------------
def test_dp_zarr_layout_and_values(tmp_path: Path) -> None:
    import zarr

    src = build_store(tmp_path / "src.zarr")
    st = Store.open(src)
    res = export_dp_zarr(st, tmp_path / "dp.zarr", where="optimal=true", drop_action_free=True)
    kept = [r for r in st.episodes("optimal=true") if r.has_actions]
    assert res.episodes == len(kept)
    root = zarr.open_group(str(tmp_path / "dp.zarr"), mode="r")
    assert root.metadata.zarr_format == 2  # DP's ReplayBuffer is written for zarr 2
    assert (tmp_path / "dp.zarr/.zgroup").exists() and (tmp_path / "dp.zarr/meta/episode_ends/.zarray").exists()
    ends = root["meta/episode_ends"][:]
    # the final observation of each episode (no action after it) is left out
    assert ends.dtype == np.int64 and ends.tolist() == np.cumsum([r.length - 1 for r in kept]).tolist()
    data = root["data"]
    assert sorted(data.array_keys()) == ["action", "action_valid", "agentview_image", "done", "eef_pos",
                                          "reward", "state", "wrist_image"]
    for _, arr in data.arrays():  # DP's constructor check: every data array spans episode_ends[-1] steps
        assert arr.shape[0] == ends[-1]
    img = data["agentview_image"]
    assert img.dtype == np.uint8 and img.shape[1:] == (12, 12, 3) and img.chunks == (1, 12, 12, 3)
    assert data["action"].dtype == np.float32
    zarray = json.loads((tmp_path / "dp.zarr/data/agentview_image/.zarray").read_text())
    assert zarray["compressor"]["id"] == "blosc" and zarray["filters"] is None
    start = 0
    for e, rec in enumerate(kept):
        x = st.read_episode(rec.id)
        stop = int(ends[e])
        m = rec.length - 1
        np.testing.assert_array_equal(img[start:stop], x["obs/agentview_image"][:m])
        np.testing.assert_array_equal(data["action"][start:stop], x["action"][:m])
        np.testing.assert_array_equal(data["action_valid"][start:stop], x["action_valid"][:m])
        start = stop
    assert np.isfinite(data["action"][:]).all()
    meta = root["meta"]
    assert meta["is_optimal"][:].tolist() == [1] * len(kept)
    assert meta["has_actions"][:].tolist() == [True] * len(kept)
    assert meta["final_obs_dropped"][:].tolist() == [True] * len(kept)
    assert meta["success"][:].tolist() == [{True: 1, False: 0, None: -1}[r.success] for r in kept]
    assert list(meta["source_key"][:]) == [r.source_key for r in kept]
    assert [json.loads(t) for t in meta["tags"][:]] == [sorted(r.tags) for r in kept]
    assert list(meta["split_default"][:]) == [r.splits["default"] for r in kept]
    assert all(len(v.shape) == 1 for _, v in meta.arrays()) and not list(meta.group_keys())
    assert root.attrs["ldp_data"]["key_to_stream"]["agentview_image"] == "obs/agentview_image"


# -- bad inputs -----------------------------------------------------------------------------------
def test_action_free_refused_with_count_or_dropped(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", action_free=(1, 3))
    for fmt in ("lerobot", "dp-zarr"):
        proc = run_cli("export", str(src), str(tmp_path / fmt), "--to", fmt)
        assert_one_line_error(proc, "ConfigError", "2 of 5 selected episodes have no actions", "--drop-action-free")
        assert not (tmp_path / fmt).exists()
        proc = run_cli("export", str(src), str(tmp_path / fmt), "--to", fmt, "--drop-action-free", "--json", check=True)
        d = json.loads(proc.stdout)
        assert d["episodes"] == 3 and d["dropped_action_free"] == 2
    # HF keeps action-free episodes (NaN actions, has_actions false)
    d = json.loads(run_cli("export", str(src), str(tmp_path / "hf"), "--to", "hf", "--json", check=True).stdout)
    assert d["episodes"] == 5
    proc = run_cli("export", str(src), str(tmp_path / "x"), "--to", "dp-zarr", "--where", "has_actions=false",
                   "--drop-action-free")
    assert_one_line_error(proc, "QueryError", "action-free")


def test_mismatched_features_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    with Store.open_or_create(path, command="t") as st, st.operation("t"):
        st.append_episode(make_episode(0))
        st.append_episode(make_episode(1, cameras=("agentview",)))  # no wrist camera
    for fmt, fn in (("hf", export_hf), ("lerobot", export_lerobot), ("dp-zarr", export_dp_zarr)):
        with pytest.raises(StoreFormatError, match="episode 1: streams differ from episode 0: lacks obs/wrist_image"):
            fn(Store.open(path), tmp_path / fmt)
        assert not (tmp_path / fmt).exists()
    proc = run_cli("export", str(path), str(tmp_path / "o"), "--to", "hf")
    assert_one_line_error(proc, "StoreFormatError", "lacks obs/wrist_image", "--where")
    # narrowing the selection makes it exportable
    assert export_hf(Store.open(path), tmp_path / "o", where="id=0").episodes == 1


def test_existing_output_refused_unless_overwrite(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", action_free=())
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    for fmt in ("hf", "lerobot", "dp-zarr"):
        proc = run_cli("export", str(src), str(out), "--to", fmt)
        assert_one_line_error(proc, "ConfigError", "exists", "--overwrite")
        assert (out / "keep.txt").read_text() == "mine"
    run_cli("export", str(src), str(out), "--to", "dp-zarr", "--overwrite", check=True)
    assert not (out / "keep.txt").exists() and (out / "meta/episode_ends").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left
    with pytest.raises(ConfigError, match="must not be the store"):
        export_hf(Store.open(src), src / "inside", overwrite=True)


def test_selection_errors(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr")
    with pytest.raises(ConfigError, match="NAME=PART"):
        export_hf(Store.open(src), tmp_path / "o", split="train")
    with pytest.raises(QueryError, match="matches no episodes"):
        export_hf(Store.open(src), tmp_path / "o", split="default=nope")
    proc = run_cli("export", str(src), str(tmp_path / "o"), "--to", "hf", "--where", "bogus~1")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr


def test_bad_import_inputs_leave_store_unchanged(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", action_free=())
    target = build_store(tmp_path / "target.zarr", n=1)
    before = store_fingerprint(target)
    n_log = len(Store.open(target).provenance())
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run_cli("ingest", "hf", str(empty), "--store", str(target))
    assert_one_line_error(proc, "SourceError", "not a datasets.save_to_disk folder")
    proc = run_cli("ingest", "lerobot", str(empty), "--store", str(target))
    assert_one_line_error(proc, "SourceError", "meta/info.json")

    export_lerobot(Store.open(src), tmp_path / "lr")
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    proc = run_cli("ingest", "lerobot", str(tmp_path / "lr"), "--store", str(target))
    assert_one_line_error(proc, "SourceError", "v1.6")
    info["codebase_version"] = "v3.0"
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    (tmp_path / "lr/data/chunk-000/file-000.parquet").unlink()
    proc = run_cli("ingest", "lerobot", str(tmp_path / "lr"), "--store", str(target))
    assert_one_line_error(proc, "SourceFieldError", "file-000.parquet is missing")

    export_hf(Store.open(src), tmp_path / "hf")
    side = json.loads((tmp_path / "hf/ldp_data.json").read_text())
    side["episodes"][2]["length"] += 1
    (tmp_path / "hf/ldp_data.json").write_text(json.dumps(side))
    proc = run_cli("ingest", "hf", str(tmp_path / "hf"), "--store", str(target))
    assert_one_line_error(proc, "SourceFieldError", "episode_index=2", "length")
    side["episodes"][2]["length"] -= 1
    side["episodes"][0]["optimal"] = "maybe"
    (tmp_path / "hf/ldp_data.json").write_text(json.dumps(side))
    proc = run_cli("ingest", "hf", str(tmp_path / "hf"), "--store", str(target))
    assert_one_line_error(proc, "SourceError", "ldp_data.json", "episodes.0.optimal")
    assert store_fingerprint(target) == before
    assert len(Store.open(target).provenance()) == n_log  # refused before anything was logged


def test_cli_round_trip_and_help(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", n=3)
    run_cli("export", str(src), str(tmp_path / "hf"), "--to", "hf", "--split", "default=train", check=True)
    d = json.loads(run_cli("ingest", "hf", str(tmp_path / "hf"), "--store", str(tmp_path / "b.zarr"), "--json",
                           check=True).stdout)
    st = Store.open(src)
    assert d["added"] == len(st.episodes("split:default=train"))
    assert_same_episodes(src, tmp_path / "b.zarr", ids=[r.id for r in st.episodes("split:default=train")])
    for args in (["export", "--help"], ["ingest", "hf", "--help"], ["ingest", "lerobot", "--help"]):
        out = run_cli(*args, check=True).stdout
        assert "Example" in out
    shutil.rmtree(tmp_path / "hf")


# -- trainer-ready exports: independent readers -----------------------------------------------------
# Each reader below follows the target format's documentation (LeRobot v3.0's meta/info.json +
# parquet layout and its delta-timestamp padding, Diffusion Policy's replay buffer and
# SequenceSampler, robomimic's HDF5 layout), not the exporter's code.
def _dropout_store(path: Path) -> Path:
    """Episodes whose actions drop out inside the episode (teleop), one without a final
    observation, and no reward / done streams (as teleop and ALOHA stores have)."""
    rng = np.random.default_rng(11)
    with Store.open_or_create(path, command="t") as st, st.operation("t"):
        for e, (n, gaps, terminal) in enumerate([(12, [0, 5, 6], True), (9, [4], False), (10, [], True)]):
            a = rng.normal(size=(n, 3)).astype(np.float32)
            a[gaps] = np.nan
            if terminal:
                a[-1] = np.nan
            st.append_episode(Episode(
                streams={"obs/front_image": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
                         "obs/joint_pos": rng.normal(size=(n, 2)).astype(np.float32),
                         "obs/gripper": rng.normal(size=(n, 1)).astype(np.float32), "action": a},
                source_kind="mcap", source_uri="rec.mcap", source_key=f"ep{e}", task="pick",
                optimal=[True, None, False][e], success=[True, False, None][e], tags=["teleop", f"op{e % 2}"],
                terminal_obs=terminal))
    return path


def _png(blob: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(blob)))


def _read_lerobot(root: Path) -> tuple[dict, list[dict], dict[str, np.ndarray]]:
    """info.json, the episode table and every frame column (images decoded), as LeRobot's
    v3.0 layout documents them."""
    info = json.loads((root / "meta/info.json").read_text())
    eps: list[dict] = []
    for f in sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet")):
        eps.extend(pq.read_table(f).to_pylist())
    eps.sort(key=lambda e: e["episode_index"])
    files = sorted({info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
                    for e in eps})
    import pyarrow as pa

    table = pa.concat_tables([pq.read_table(root / f) for f in files])
    cols: dict[str, np.ndarray] = {}
    for key, ft in info["features"].items():
        col = table.column(key).to_pylist()
        if ft["dtype"] == "image":
            cols[key] = np.stack([_png(x["bytes"]) for x in col])
        else:
            cols[key] = np.asarray(col, dtype=ft["dtype"])
    return info, eps, cols


def _lerobot_window(index: int, ep: dict, deltas: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """LeRobot's delta-timestamp query: frame indices clamped to the episode, and is_pad."""
    want = index + np.asarray(deltas)
    lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
    return np.clip(want, lo, hi - 1), (want < lo) | (want >= hi)


def test_lerobot_export_read_back_by_an_independent_reader(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr", action_free=(), depth=True)
    st = Store.open(src)
    res = export_lerobot(st, tmp_path / "lr")
    info, eps, cols = _read_lerobot(tmp_path / "lr")
    f = info["features"]
    # LeRobot picks features by prefix: only `action` is an output; inputs are observation.*
    assert [k for k in f if k.startswith("action")] == ["action"]
    assert sorted(k for k in f if k.startswith("observation")) == [
        "observation.eef_pos", "observation.images.agentview", "observation.images.depth",
        "observation.images.wrist", "observation.state"]
    assert res.extra["state"] == ["obs/eef_pos"] and res.extra["final_obs_moved"] == 5
    recs = st.episodes()
    assert info["total_frames"] == len(cols["index"]) == sum(r.length - 1 for r in recs)
    assert np.isfinite(cols["action"]).all()
    for e, (ep, rec) in enumerate(zip(eps, recs, strict=True)):
        x = st.read_episode(rec.id)
        m = rec.length - 1
        sl = slice(ep["dataset_from_index"], ep["dataset_to_index"])
        assert ep["length"] == m and (cols["episode_index"][sl] == e).all()
        assert cols["frame_index"][sl].tolist() == list(range(m))
        np.testing.assert_array_equal(cols["observation.images.agentview"][sl], x["obs/agentview_image"][:m])
        np.testing.assert_array_equal(cols["observation.images.wrist"][sl], x["obs/wrist_image"][:m])
        np.testing.assert_array_equal(cols["observation.images.depth"][sl], x["obs/depth_image"][:m, ..., 0])
        np.testing.assert_array_equal(cols["observation.state"][sl], x["obs/eef_pos"][:m])
        np.testing.assert_array_equal(cols["observation.eef_pos"][sl], x["obs/eef_pos"][:m])
        np.testing.assert_array_equal(cols["action"][sl], x["action"][:m])
        np.testing.assert_array_equal(cols["next.reward"][sl], x["reward"][:m])
        np.testing.assert_array_equal(cols["state"][sl], x["state"][:m].reshape(m, -1))
        assert cols["is_action_valid"][sl].all()
        assert (cols["episode_is_optimal"][sl] == {True: 1, False: 0, None: -1}[rec.optimal]).all()
        # every 16-step action window LeRobot can draw is finite; past the end it is padding
        for i in range(sl.start, sl.stop):
            idx, pad = _lerobot_window(i, ep, list(range(16)))
            assert np.isfinite(cols["action"][idx]).all()
            assert pad.sum() == max(0, i + 16 - sl.stop)
    # the final observations are in ldp-data's own file, one row per episode
    fin = pq.read_table(tmp_path / "lr/meta/ldp_final_obs.parquet").to_pylist()
    assert [r["episode_index"] for r in fin] == list(range(5))
    for r, rec in zip(fin, recs, strict=True):
        last = st.read_steps(rec.id, rec.length - 1, rec.length)
        np.testing.assert_array_equal(_png(r["observation.images.agentview"]["bytes"]), last["obs/agentview_image"][0])
        assert r["frame_index"] == rec.length - 1 and r["is_action_valid"] is False and r["index"] == -1
    stats = json.loads((tmp_path / "lr/meta/stats.json").read_text())
    allstate = np.concatenate([st.read_episode(r.id)["obs/eef_pos"][:-1] for r in recs])
    np.testing.assert_allclose(stats["observation.state"]["mean"], allstate.mean(0), rtol=1e-5)


def test_lerobot_dropouts_hold_actions_and_come_back(tmp_path: Path) -> None:
    src = _dropout_store(tmp_path / "src.zarr")
    st = Store.open(src)
    res = export_lerobot(st, tmp_path / "lr", state_keys=["gripper", "obs/joint_pos"])
    assert res.extra["held_actions"] == 4 and res.extra["final_obs_moved"] == 2
    info, eps, cols = _read_lerobot(tmp_path / "lr")
    assert info["features"]["observation.state"]["names"] == ["gripper.0", "joint_pos.0", "joint_pos.1"]
    assert np.isfinite(cols["action"]).all()
    for ep, rec in zip(eps, st.episodes(), strict=True):
        x = st.read_episode(rec.id)
        m = rec.length - 1 if rec.terminal_obs else rec.length
        sl = slice(ep["dataset_from_index"], ep["dataset_to_index"])
        assert sl.stop - sl.start == m
        ok = x["action_valid"][:m]
        np.testing.assert_array_equal(cols["is_action_valid"][sl], ok)
        np.testing.assert_array_equal(cols["action"][sl][ok], x["action"][:m][ok])
        # a held row repeats the last real action before it (the first real one at the start)
        for t in np.flatnonzero(~ok):
            before = np.flatnonzero(ok[:t])
            src_t = before[-1] if len(before) else np.flatnonzero(ok)[0]
            np.testing.assert_array_equal(cols["action"][sl][t], x["action"][src_t])
        np.testing.assert_array_equal(cols["observation.state"][sl],
                                      np.concatenate([x["obs/gripper"], x["obs/joint_pos"]], axis=1)[:m])
    # ingest gives back the NaN rows, the final observations and the content hashes
    ingest("lerobot", tmp_path / "lr", tmp_path / "back.zarr")
    assert_same_episodes(src, tmp_path / "back.zarr")
    with pytest.raises(ConfigError, match="no stream 'nope'"):
        export_lerobot(st, tmp_path / "x", state_keys=["nope"])
    with pytest.raises(ConfigError, match="not a numeric low-dim"):
        export_lerobot(st, tmp_path / "x", state_keys=["front_image"])
    export_lerobot(st, tmp_path / "nostate", state_keys=[])
    assert "observation.state" not in json.loads((tmp_path / "nostate/meta/info.json").read_text())["features"]
    proc = run_cli("export", str(src), str(tmp_path / "cli"), "--to", "lerobot", "--state-keys", "joint_pos", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["state"] == ["obs/joint_pos"]


def _dp_create_indices(ends: np.ndarray, seq: int, pad_before: int, pad_after: int) -> list[tuple[int, ...]]:
    """Diffusion Policy's SequenceSampler index table, from its documented behaviour: windows
    of ``seq`` steps start from ``-pad_before`` to ``len - seq + pad_after`` within each episode;
    the part outside the episode is filled by repeating its first / last row."""
    out = []
    start = 0
    for end in ends:
        n = int(end) - start
        for i in range(-pad_before, n - seq + pad_after + 1):
            b0, b1 = start + max(i, 0), start + min(i + seq, n)
            s0 = b0 - (start + i)
            s1 = seq - ((start + i + seq) - b1)
            out.append((b0, b1, s0, s1))
        start = int(end)
    return out


def _dp_sample(arr: np.ndarray, b0: int, b1: int, s0: int, s1: int, seq: int) -> np.ndarray:
    part = arr[b0:b1]
    if s0 == 0 and s1 == seq:
        return part
    full = np.empty((seq, *arr.shape[1:]), arr.dtype)
    full[s0:s1] = part
    full[:s0] = part[0]
    full[s1:] = part[-1]
    return full


@pytest.mark.parametrize("seq,pad_before,pad_after", [(16, 1, 7), (4, 0, 0), (10, 3, 9)])
def test_dp_zarr_windows_as_its_sampler_draws_them(tmp_path: Path, seq: int, pad_before: int, pad_after: int) -> None:
    import zarr

    src = _dropout_store(tmp_path / "src.zarr")
    st = Store.open(src)
    res = export_dp_zarr(st, tmp_path / "dp.zarr")
    assert res.extra["final_obs_dropped"] == 2 and res.extra["held_actions"] == 4
    root = zarr.open_group(str(tmp_path / "dp.zarr"), mode="r")
    ends = root["meta/episode_ends"][:]
    data = {k: root["data"][k][:] for k in ("action", "action_valid", "front_image", "joint_pos")}
    assert np.isfinite(data["action"]).all()
    # expected windows, built from the store: each episode's rows with an action, edge-padded
    recs = st.episodes()
    per_ep = []
    for rec in recs:
        x = st.read_episode(rec.id)
        m = rec.length - 1 if rec.terminal_obs else rec.length
        ok = x["action_valid"][:m]
        a = x["action"][:m].copy()
        for t in np.flatnonzero(~ok):  # held: the last real action before, else the first real one
            before = np.flatnonzero(ok[:t])
            a[t] = x["action"][before[-1] if len(before) else np.flatnonzero(ok)[0]]
        per_ep.append({"action": a, "front_image": x["obs/front_image"][:m], "joint_pos": x["obs/joint_pos"][:m],
                       "action_valid": ok})
    windows = _dp_create_indices(ends, seq, pad_before, pad_after)
    expect_count = sum(max(0, len(e["action"]) - seq + pad_after + pad_before + 1) for e in per_ep)
    assert len(windows) == expect_count > 0
    k = 0
    for e in per_ep:
        n = len(e["action"])
        for i in range(-pad_before, n - seq + pad_after + 1):
            b0, b1, s0, s1 = windows[k]
            k += 1
            want_idx = np.clip(np.arange(i, i + seq), 0, n - 1)
            for key in data:
                got = _dp_sample(data[key], b0, b1, s0, s1, seq)
                np.testing.assert_array_equal(got, e[key][want_idx], err_msg=f"{key} window {k}")
                if key == "action":
                    assert np.isfinite(got).all()


# -- robomimic ------------------------------------------------------------------------------------
def _robomimic_store(make_robomimic, path: Path, **kw: object) -> Path:  # noqa: ANN001
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

    f = make_robomimic("src.hdf5", **kw)
    with Store.open_or_create(path, command="ingest robomimic") as st:
        ingest_sources(st, [lambda: RobomimicSource(str(f), RobomimicOptions(optimality="from-success"))],
                       command="ingest robomimic", args={})
    with Store.open(path, mode="a") as st:
        from ldp_data.curation import split_fractions

        split_fractions(st, "default", val=0.34, seed=0, stratify=[])
    return path


def _ingest_robomimic(f: Path, store_path: Path) -> None:
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

    with Store.open_or_create(store_path, command="ingest robomimic") as st:
        ingest_sources(st, [lambda: RobomimicSource(str(f), RobomimicOptions())], command="ingest robomimic", args={})


def test_robomimic_export_read_back_with_h5py(make_robomimic, tmp_path: Path) -> None:  # noqa: ANN001
    import h5py

    src = _robomimic_store(make_robomimic, tmp_path / "src.zarr", n_demos=4, length=[9, 12, 7, 10], image_size=16,
                           success=[True, False, True, True], masks={"better": [0, 2], "worse": [1]})
    st = Store.open(src)
    out = tmp_path / "export.hdf5"
    res = export_robomimic(st, out)
    assert res.episodes == 4 and res.frames == 9 + 12 + 7 + 10 and res.extra["filled_datasets"] == 0
    assert res.extra["final_reward_or_state_not_written"] == 0  # robomimic's final rows hold NaN there
    recs = st.episodes()
    with h5py.File(out, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        from ldp_data.interop.models import RobomimicAttrs

        side = RobomimicAttrs.model_validate_json(data.attrs["ldp_data"])
        assert side.env_args_from_source and "default_train" in side.derived_masks and "better" not in side.derived_masks
        assert int(data.attrs["total"]) == res.frames
        demos = sorted(data.keys(), key=lambda k: int(k.split("_")[1]))
        assert demos == ["demo_0", "demo_1", "demo_2", "demo_3"]
        for demo, rec in zip(demos, recs, strict=True):
            g = data[demo]
            x = st.read_episode(rec.id)
            n = rec.length - 1  # the final observation is next_obs[-1]
            assert int(g.attrs["num_samples"]) == n == g["actions"].shape[0]
            for key in ("agentview_image", "robot0_eye_in_hand_image", "robot0_eef_pos", "object"):
                np.testing.assert_array_equal(g[f"obs/{key}"][()], x[f"obs/{key}"][:n])
                np.testing.assert_array_equal(g[f"next_obs/{key}"][()], x[f"obs/{key}"][1:])
            assert g["actions"].dtype == np.float64 and np.isfinite(g["actions"][()]).all()
            np.testing.assert_array_equal(g["actions"][()], x["action"][:n].astype(np.float64))
            np.testing.assert_array_equal(g["rewards"][()], x["reward"][:n].astype(np.float64))
            np.testing.assert_array_equal(g["dones"][()], x["done"][:n].astype(np.int64))
            np.testing.assert_array_equal(g["states"][()], x["state"][:n])
            assert bool(g.attrs["success"]) is rec.success
            assert int(g.attrs["ldp_optimal"]) == {True: 1, False: 0, None: -1}[rec.optimal]
            assert g.attrs["ldp_quality"] == (rec.quality or "") and json.loads(g.attrs["ldp_tags"]) == sorted(rec.tags)
            assert json.loads(g.attrs["ldp_splits"]) == rec.splits and g.attrs["ldp_content_hash"] == rec.content_hash
        masks = {k: sorted(v.decode() for v in f[f"mask/{k}"][()]) for k in f["mask"]}
    demo_of = {rec.id: f"demo_{i}" for i, rec in enumerate(recs)}
    for part in ("train", "val"):
        assert masks[f"default_{part}"] == sorted(demo_of[r.id] for r in st.episodes(f"split:default={part}"))
    assert masks["better"] == ["demo_0", "demo_2"] and masks["worse"] == ["demo_1"]
    assert masks["ldp_quality_better"] == ["demo_0", "demo_2"]
    assert masks["ldp_optimal"] == ["demo_0", "demo_2", "demo_3"] and masks["ldp_suboptimal"] == ["demo_1"]
    assert masks["ldp_success"] == ["demo_0", "demo_2", "demo_3"] and masks["ldp_failure"] == ["demo_1"]


def test_robomimic_export_ingest_round_trip(make_robomimic, tmp_path: Path) -> None:  # noqa: ANN001
    src = _robomimic_store(make_robomimic, tmp_path / "src.zarr", n_demos=3, length=[8, 11, 6], image_size=16,
                           success=[True, False, True], masks={"better": [0]})
    run_cli("export", str(src), str(tmp_path / "e.hdf5"), "--to", "robomimic", check=True)
    _ingest_robomimic(tmp_path / "e.hdf5", tmp_path / "back.zarr")
    a, b = Store.open(src), Store.open(tmp_path / "back.zarr")
    assert [r.content_hash for r in a.episodes()] == [r.content_hash for r in b.episodes()]
    for ra, rb in zip(a.episodes(), b.episodes(), strict=True):
        assert (rb.length, rb.terminal_obs, rb.success, rb.tags) == (ra.length, ra.terminal_obs, ra.success, ra.tags)
    # the same file again adds nothing: the store recognises the content hashes
    _ingest_robomimic(tmp_path / "e.hdf5", tmp_path / "back.zarr")
    assert Store.open(tmp_path / "back.zarr").n_episodes == 3


def test_robomimic_export_of_dropouts_without_rewards(tmp_path: Path) -> None:
    import h5py

    src = _dropout_store(tmp_path / "src.zarr")
    st = Store.open(src)
    res = export_robomimic(st, tmp_path / "e.hdf5")
    assert res.extra["held_actions"] == 4 and res.extra["filled_datasets"] == 6
    with h5py.File(tmp_path / "e.hdf5", "r") as f:
        for i, rec in enumerate(st.episodes()):
            g = f[f"data/demo_{i}"]
            x = st.read_episode(rec.id)
            n = rec.length - 1 if rec.terminal_obs else rec.length
            a = g["actions"][()]
            assert a.shape[0] == n and np.isfinite(a).all()
            np.testing.assert_array_equal(g["action_valid"][()], x["action_valid"][:n])
            np.testing.assert_array_equal(a[x["action_valid"][:n]], x["action"][:n][x["action_valid"][:n]])
            assert g["rewards"][()].tolist() == [0.0] * n and g["dones"][()].tolist() == [0] * (n - 1) + [1]
            assert "ldp_filled" in g["rewards"].attrs and "ldp_filled" in g["dones"].attrs
            if not rec.terminal_obs:  # nothing observed after the last action: robomimic repeats it
                np.testing.assert_array_equal(g["next_obs/joint_pos"][-1], x["obs/joint_pos"][-1])
    _ingest_robomimic(tmp_path / "e.hdf5", tmp_path / "back.zarr")
    b = Store.open(tmp_path / "back.zarr")
    assert [r.content_hash for r in st.episodes()] == [r.content_hash for r in b.episodes()]
    assert [sorted(r.tags) for r in b.episodes()] == [sorted(r.tags) for r in st.episodes()]


def test_robomimic_export_refusals(tmp_path: Path) -> None:
    src = build_store(tmp_path / "src.zarr")
    proc = run_cli("export", str(src), str(tmp_path / "e.hdf5"), "--to", "robomimic")
    assert_one_line_error(proc, "ConfigError", "have no actions", "--drop-action-free")
    assert not (tmp_path / "e.hdf5").exists() and not list(tmp_path.glob("*.partial"))
    run_cli("export", str(src), str(tmp_path / "e.hdf5"), "--to", "robomimic", "--drop-action-free", check=True)
    proc = run_cli("export", str(src), str(tmp_path / "e.hdf5"), "--to", "robomimic", "--drop-action-free")
    assert_one_line_error(proc, "ConfigError", "exists", "--overwrite")
    proc = run_cli("export", str(src), str(src / "x.hdf5"), "--to", "robomimic", "--drop-action-free")
    assert_one_line_error(proc, "ConfigError", "inside it")
    with Store.open(src, mode="a") as st:
        st.update_episodes({"tags": (np.array([0]), [["default_train"]])})
    with pytest.raises(ConfigError, match="tag 'default_train'"):
        export_robomimic(Store.open(src), tmp_path / "e2.hdf5", drop_action_free=True)
    assert not (tmp_path / "e2.hdf5").exists()
    proc = run_cli("export", str(src), str(tmp_path / "lr"), "--to", "hf", "--state-keys", "eef_pos")
    assert_one_line_error(proc, "ConfigError", "--state-keys")


def _robomimic_importable() -> None:
    deps = Path(__file__).resolve().parents[1] / "bench" / ".deps"
    if deps.exists() and str(deps) not in sys.path:
        sys.path.append(str(deps))
    try:
        import robomimic.utils.obs_utils  # noqa: F401
        from robomimic.utils.dataset import SequenceDataset  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means: not available here
        pytest.skip(f"robomimic is not importable here ({type(exc).__name__}: {exc}); it is installed for the "
                    f"benchmarks only (README, Benchmarks)")


@pytest.mark.slow
@pytest.mark.peer
def test_robomimic_sequence_dataset_reads_export(make_robomimic, tmp_path: Path) -> None:  # noqa: ANN001
    """robomimic's own loader (benchmark environment only) reads the export: every sample of a
    10-step window, padding at the episode's end included, equals the store's data."""
    _robomimic_importable()
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    src = _robomimic_store(make_robomimic, tmp_path / "src.zarr", n_demos=3, length=[8, 11, 6], image_size=16,
                           success=[True, True, False])
    st = Store.open(src)
    export_robomimic(st, tmp_path / "e.hdf5")
    ObsUtils.initialize_obs_modality_mapping_from_dict(
        {"low_dim": ["robot0_eef_pos", "object"], "rgb": ["agentview_image"]})
    train = st.episodes("split:default=train")
    ds = SequenceDataset(hdf5_path=str(tmp_path / "e.hdf5"), obs_keys=("agentview_image", "robot0_eef_pos", "object"),
                         dataset_keys=("actions", "rewards", "dones"), load_next_obs=True, frame_stack=1,
                         seq_length=10, pad_frame_stack=True, pad_seq_length=True, get_pad_mask=True,
                         goal_mode=None, hdf5_cache_mode=None, hdf5_use_swmr=True, hdf5_normalize_obs=False,
                         filter_by_attribute="default_train")
    assert len(ds) == sum(r.length - 1 for r in train)
    i = 0
    for rec in sorted(train, key=lambda r: r.id):
        x = st.read_episode(rec.id)
        n = rec.length - 1
        for t in range(n):
            item = ds[i]
            i += 1
            idx = np.clip(np.arange(t, t + 10), 0, n - 1)  # robomimic pads with the last step
            np.testing.assert_allclose(item["actions"], x["action"][idx], rtol=0, atol=0)
            assert np.isfinite(item["actions"]).all()
            np.testing.assert_array_equal(item["obs"]["robot0_eef_pos"], x["obs/robot0_eef_pos"][idx])
            np.testing.assert_array_equal(item["obs"]["agentview_image"], x["obs/agentview_image"][idx])
            np.testing.assert_array_equal(item["next_obs"]["object"], x["obs/object"][idx + 1])
            assert item["pad_mask"].reshape(-1).tolist() == [bool(k < n) for k in range(t, t + 10)]


def test_lerobot_video_export_keeps_the_final_observation(tmp_path: Path) -> None:
    av = pytest.importorskip("av", reason="PyAV is not installed: video export cannot run here")
    if "libx264" not in av.codecs_available:
        pytest.skip("this PyAV has no libx264 encoder")
    src = build_store(tmp_path / "src.zarr", n=2, action_free=(), cameras=("agentview",), size=32)
    res = export_lerobot(Store.open(src), tmp_path / "lr", video=True, video_codec="libx264")
    assert res.extra["final_obs_moved"] == 2
    eps = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    a = Store.open(src)
    # the videos hold the frame table's rows only
    assert [e["videos/observation.images.agentview/to_timestamp"] for e in eps] == [8 / 20, (8 + 9) / 20]
    ingest("lerobot", tmp_path / "lr", tmp_path / "back.zarr")
    b = Store.open(tmp_path / "back.zarr")
    for ra, rb in zip(a.episodes(), b.episodes(), strict=True):
        assert rb.length == ra.length and rb.terminal_obs
        x, y = a.read_episode(ra.id), b.read_episode(rb.id)
        np.testing.assert_array_equal(x["action"], y["action"])
        np.testing.assert_array_equal(x["obs/agentview_image"][-1], y["obs/agentview_image"][-1])  # PNG: exact
