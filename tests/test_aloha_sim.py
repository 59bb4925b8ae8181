"""ALOHA sim transfer-cube generator: scripted policy success, noisy failures, ACT files, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")  # only its assets are used; find_spec would do, but skip cleanly

from ldp_data.errors import ConfigError  # noqa: E402
from ldp_data.sim.aloha import GeneratorConfig, NoiseConfig, TransferCubeGenerator, run_generation  # noqa: E402
from ldp_data.sim.aloha.scene import CAMERAS, JOINT_SCENE, AlohaScene  # noqa: E402
from ldp_data.sources.aloha import AlohaSource, episode_files  # noqa: E402
from ldp_data.store import Store  # noqa: E402
from tests.helpers import assert_one_line_error, run_cli  # noqa: E402

pytestmark = pytest.mark.sim


def test_scene_has_wrist_cameras() -> None:
    scene = AlohaScene(JOINT_SCENE)
    try:
        assert set(scene.camera_names()) == set(CAMERAS)
        assert {"left_wrist", "right_wrist", "top"} <= set(scene.camera_names())
        frame = scene.render("right_wrist", 24, 32)
        assert frame.shape == (24, 32, 3) and frame.dtype == np.uint8 and frame.std() > 1
    finally:
        scene.close()


def test_clean_policy_succeeds_on_most_seeds() -> None:
    cfg = GeneratorConfig(episodes=10, seed=0, cameras=[])  # full 400 steps, no rendering
    with TransferCubeGenerator(cfg) as gen:
        eps = [gen.episode(i) for i in range(cfg.episodes)]
    rewards = [ep.max_reward for ep in eps]
    assert sum(ep.success for ep in eps) >= 8, rewards  # measured: 10/10 (and 20/20 on seeds 0..19)
    # reward levels rise through the task: the right hand lifts the cube (2) before the handover (4)
    r = eps[0].reward
    assert r[:150].max() <= 2 and 2 in r[150:250] and r.max() == 4
    # the cube pose is randomised per episode, inside the documented ranges
    xy = np.array([ep.box_pose[:2] for ep in eps])
    assert len({tuple(v) for v in xy.round(6)}) == 10
    assert (xy[:, 0] >= 0).all() and (xy[:, 0] <= 0.2).all() and (xy[:, 1] >= 0.4).all() and (xy[:, 1] <= 0.6).all()


def test_noisy_policy_fails_on_some_seeds() -> None:
    cfg = GeneratorConfig(episodes=6, seed=1, cameras=[], noise=NoiseConfig(action_std=0.05))
    with TransferCubeGenerator(cfg) as gen:
        eps = [gen.episode(i) for i in range(cfg.episodes)]
    assert sum(not ep.success for ep in eps) >= 2, [ep.max_reward for ep in eps]  # measured: 6/6 fail
    assert all(ep.to_episode().optimal is False for ep in eps if not ep.success)


def test_deterministic_per_seed() -> None:
    cfg = GeneratorConfig(episodes=1, seed=7, cameras=["right_wrist"], image_height=16, image_width=16, horizon=15)
    with TransferCubeGenerator(cfg) as gen:
        a = gen.episode(3)
        b = gen.episode(3)
        c = gen.episode(4)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.images["right_wrist"], b.images["right_wrist"])
    assert not np.array_equal(a.box_pose, c.box_pose)


def test_generated_act_files_ingest_equal(tmp_path: Path) -> None:
    cfg = GeneratorConfig(
        episodes=2, seed=5, cameras=["right_wrist", "top"], image_height=16, image_width=16, horizon=20
    )
    made = []
    summary = run_generation(cfg, out_dir=tmp_path / "act", on_episode=made.append)
    assert summary.episodes == 2 and len(summary.files) == 2
    files = episode_files([tmp_path / "act"])
    assert [Path(f).name for f in files] == ["episode_0.hdf5", "episode_1.hdf5"]
    with h5py.File(files[0]) as f:  # ACT layout
        assert bool(f.attrs["sim"]) is True
        assert f["observations/qpos"].shape == (20, 14) and f["observations/qpos"].dtype == np.float32
        assert f["observations/images/right_wrist"].shape == (20, 16, 16, 3)
        assert f["action"].shape == (20, 14)
    for path, gen in zip(files, made, strict=True):
        with AlohaSource(path) as src:
            src.validate()
            ep = next(src.iter_episodes())
        np.testing.assert_array_equal(ep.streams["obs/right_wrist_image"], gen.images["right_wrist"])
        np.testing.assert_array_equal(ep.streams["obs/top_image"], gen.images["top"])
        np.testing.assert_array_equal(ep.streams["obs/qpos"], gen.qpos)
        np.testing.assert_array_equal(ep.streams["action"], gen.action)
        assert ep.success is False and ep.optimal is False  # 20 steps cannot finish the transfer
        assert ep.task == "aloha_cube"
        assert ep.content_hash() == gen.to_episode().content_hash()  # same data either way


def test_cli_generate_into_store_then_ingest_files_are_duplicates(tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    out = tmp_path / "act"
    proc = run_cli(
        "generate", "aloha-transfer-cube", "-n", "2", "--seed", "3", "--horizon", "12", "--image-size", "16",
        "--out", str(out), "--store", str(store), "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["episodes"] == 2 and d["added_ids"] == [0, 1] and d["steps"] == 24 and d["steps_per_s"] > 0
    with Store.open(store) as st:
        recs = st.episodes()
        assert [r.success for r in recs] == [False, False] and all(r.has_actions for r in recs)
        assert st.stream_specs["obs/right_wrist_image"].shape == [16, 16, 3]
        assert st.stream_specs["action"].names[0] == "left_waist"
        assert st.provenance()[-1].command == "generate aloha-transfer-cube"
    proc = run_cli("ingest", "aloha", str(out), "--store", str(store), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["duplicates"] == 2

    again = run_cli("generate", "aloha-transfer-cube", "-n", "1", "--horizon", "5", "--out", str(out))
    assert_one_line_error(again, "episode_0.hdf5: already exists")
    bad = run_cli("generate", "aloha-transfer-cube", "-n", "1", "--noise", "wobble=1", "--out", str(tmp_path / "x"))
    assert_one_line_error(bad, "--noise: 'wobble=1' is not NAME=VALUE")


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="box_xy_std"):
        NoiseConfig.parse("box_xy_std=-1")
    with pytest.raises(ValueError, match="unknown camera"):
        GeneratorConfig(cameras=["wrist"])
    assert GeneratorConfig().image_height == 64 and GeneratorConfig().image_width == 64
    assert NoiseConfig.parse("box-xy-std=0.01, action_std=0.02").action_std == 0.02


def test_workers_give_the_same_episodes(tmp_path: Path) -> None:
    cfg = GeneratorConfig(episodes=3, seed=2, cameras=["right_wrist"], image_height=8, image_width=8, horizon=10)
    one: list = []
    two: list = []
    run_generation(cfg, out_dir=tmp_path / "a", on_episode=one.append)
    s = run_generation(cfg, out_dir=tmp_path / "b", workers=2, on_episode=two.append)
    assert [e.index for e in two] == [0, 1, 2] and s.episodes == 3
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.qpos, b.qpos)
        np.testing.assert_array_equal(a.images["right_wrist"], b.images["right_wrist"])
