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
    """20 s and 100 s recordings (two 96x128 JPEG cameras at 30 Hz, 10 s demos): the ingest's
    peak RSS, each in a fresh process, within 10 %.

    The margin: a fresh process importing the ingest stack peaks near 90-100 MiB; whole-file
    ingest held every decoded 64x64 frame plus the episode copies, +80 MiB from 20 s to 100 s
    here (ratio ~1.8); streaming holds one 10 s episode (~7 MiB of frames) whatever the length.
    """
    out = tmp_path / "rss.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_teleop.py"), "--minutes", str(20 / 60), str(100 / 60),
         "--camera", "96x128", "--size", "64", "--episode-s", "10", "--idle-s", "1", "--format", fmt,
         "--json", str(out)], capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads(out.read_text())
    short, long_ = (r["ingest"] for r in res["runs"])
    assert long_["episodes"] >= 4 * short["episodes"] >= 4  # the long one really holds 5x the demos
    assert long_["output_frames"] > 4 * short["output_frames"]
    assert res["rss_ratio"] < 1.10, proc.stdout
    assert np.isfinite(res["rss_ratio"])
