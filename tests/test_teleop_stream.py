"""Teleop ingest streams one episode at a time: memory does not grow with the recording."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ldp_data.sources.teleop import parse_mapping
from ldp_data.sources.teleop.ingest import TeleopIngest, open_recording
from tests.helpers import ROOT
from tests.teleop_fixtures import TeleopSpec, base_mapping, write_mcap


def test_first_episode_is_handed_out_before_the_later_frames_are_read(tmp_path: Path) -> None:
    """Of a recording with two episodes, the first is built from the frames read so far; the
    second episode's frames are decoded only after it was handed out (and its frames freed)."""
    path = write_mcap(tmp_path / "gap.mcap", TeleopSpec(duration_s=4.0, gap=(1.5, 2.5), dropout=None))
    image_topics = {"/camera/wrist/image_raw", "/camera/front/compressed"}
    with open_recording(path, "mcap") as rec:
        real_iter = rec.iter_raw
        read: list[tuple[str, int]] = []

        def counting(topics):  # the real reader; only counts what pass 2 has read
            for raw in real_iter(topics):
                if set(topics) <= image_topics:
                    read.append((raw.topic, raw.log_ns))
                yield raw

        rec.iter_raw = counting  # type: ignore[method-assign]
        ing = TeleopIngest(rec, parse_mapping(base_mapping()))
        it = ing.iter_episodes()
        first = next(it)
        n_first = len(read)
        t_end_first = int(first.report["file"]["t0_ns"]) + int(first.report["segment"]["t_end_s"] * 1e9)
        # read up to the first episode's end, not into the second (it starts after the 1 s gap)
        assert n_first and max(t for _, t in read) < t_end_first + int(0.5e9)
        second = next(it)
        assert len(read) > n_first and second.report["segment"]["index"] == 1
        assert next(it, None) is None
        total = sum(rec.topics[t].count or 0 for t in image_topics)
        assert len(set(read)) == len(read) <= total  # pass 2 read each image message at most once


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["mcap", "rosbag2-sqlite3"])
def test_peak_rss_flat_in_recording_length(fmt: str, tmp_path: Path) -> None:
    """40 s and 200 s recordings (two 96x128 JPEG cameras at 30 Hz, 4 s demos split by markers,
    8 vs 40 episodes): the ingest's peak RSS, each in a fresh process, within 10 %.

    The margin: a fresh process importing the ingest stack and store peaks near 100-110 MiB here,
    one 4 s episode in flight is ~6 MiB of 64x64 frames (slab plus episode arrays), and malloc
    arenas settle after a few episodes (so both recordings hold several). Measured: 1.05 (MCAP)
    and 1.04 (sqlite3) streaming; the whole-file ingest this replaced gave 2.6 and 2.5.
    ``--chunk-kib 512`` keeps several MCAP chunks per file: a reader holds a chunk, and one
    4 MiB chunk would be the whole of a small recording.
    """
    out = tmp_path / "rss.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_teleop.py"), "--minutes", str(40 / 60), str(200 / 60),
         "--camera", "96x128", "--size", "64", "--episode-s", "4", "--idle-s", "1", "--chunk-kib", "512",
         "--format", fmt, "--json", str(out)], capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads(out.read_text())
    short, long_ = (r["ingest"] for r in res["runs"])
    assert short["episodes"] >= 6 and long_["episodes"] >= 4 * short["episodes"]  # 5x the demos, really
    assert long_["output_frames"] > 4 * short["output_frames"]
    assert np.isfinite(res["rss_ratio"]) and res["rss_ratio"] < 1.10, proc.stdout


def test_a_bad_frame_later_in_the_file_drops_only_its_steps(tmp_path: Path) -> None:
    """Frames that fail to decode in the second episode drop that episode's steps only; the first
    episode (handed out before they were read) is as without them, and the reports of later
    episodes count every bad frame found (docs/teleop.md, the sync report)."""
    from ldp_data.sources.teleop import ingest_recording
    from tests.teleop_fixtures import T0_NS, write_mcap_raw

    spec = TeleopSpec(duration_s=4.0, gap=(1.5, 2.5), dropout=None)

    def corrupt(t: float) -> tuple:
        ns = T0_NS + int(t * 1e9)
        return ("/camera/front/compressed", "sensor_msgs/msg/CompressedImage", ns,
                {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}}, "format": "png", "data": b"junk"})

    clean = ingest_recording(write_mcap_raw(tmp_path / "clean.mcap", spec), parse_mapping(base_mapping()))
    bad = ingest_recording(write_mcap_raw(tmp_path / "bad.mcap", spec, extra=[corrupt(3.01), corrupt(3.02)]),
                           parse_mapping(base_mapping()))
    assert len(clean) == len(bad) == 2
    assert bad[0].content_hash() == clean[0].content_hash() and bad[0].source_key == clean[0].source_key
    assert bad[0].report["file"]["bad_messages"]["count"] == 0
    assert bad[1].length < clean[1].length  # the steps that hold a bad frame are dropped
    dropped = bad[1].report["steps"]["dropped_by_reason"]["obs/front_image"]
    assert dropped["bad_message"] == clean[1].length - bad[1].length
    # only frames some step uses are decoded: 3.01 s is superseded by 3.02 s before the next step
    listed = bad[1].report["file"]["bad_messages"]
    assert listed["count"] == len(listed["first"]) == 1 and listed["first"][0]["t_s"] > 2.9
    assert all("the data" in b["reason"] and " at 0x" not in b["reason"] for b in bad[1].report["file"]["bad_messages"]["first"])
