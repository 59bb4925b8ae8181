"""The ALOHA transfer-cube closed-loop env: agreement with the generator, options, rollouts, eval."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")

from ldp_data.errors import SimError  # noqa: E402
from ldp_data.sim.aloha import GeneratorConfig, TransferCubeGenerator  # noqa: E402
from ldp_data.sim.aloha.env import AlohaEnv, AlohaEnvSpec  # noqa: E402
from ldp_data.sim.env import build_env, env_spec, resolve_env_name  # noqa: E402
from ldp_data.store import Store  # noqa: E402
from tests.helpers import assert_one_line_error, run_cli  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.sim


def _env(name: str = "aloha-transfer-cube", cameras: list[str] | None = None, size: int = 64) -> AlohaEnv:
    spec = env_spec(name, cameras or [], size)
    assert isinstance(spec, AlohaEnvSpec)
    env = build_env(spec, seed=0)
    assert isinstance(env, AlohaEnv)
    return env


def test_registry_picks_aloha_by_name() -> None:
    for name in ("aloha-transfer-cube", "aloha_cube", "ALOHA-CUBE", "aloha_transfer_cube:generator_seed=2"):
        assert resolve_env_name(name) == "aloha-transfer-cube"
    spec = env_spec("aloha_cube:generator_seed=2", ["right_wrist"], 32)
    assert isinstance(spec, AlohaEnvSpec)
    assert spec.env_kwargs == {"generator_seed": 2} and spec.cameras == ["right_wrist"] and spec.image_size == (32, 32)
    assert spec.env_args()["type"] == "aloha-sim"


def test_scripted_actions_replayed_in_the_env_succeed_on_the_generators_seeds() -> None:
    """The generator's recorded joint targets, sent through the env from reset(seed=i), hand the
    cube over (reward 4) on the generator's episodes i: same cube pose, same scene, same reward."""
    cfg = GeneratorConfig(episodes=2, seed=0, cameras=[])
    env = _env()
    try:
        with TransferCubeGenerator(cfg) as gen:
            for i in range(cfg.episodes):
                ep = gen.episode(i)
                assert ep.success
                obs = env.reset(seed=i)
                np.testing.assert_array_equal(env.box_pose, ep.box_pose)
                np.testing.assert_array_equal(obs["qpos"].astype(np.float32), ep.qpos[0])
                assert set(obs) == {"qpos", "qvel"} and obs["qpos"].shape == (14,) and not env.success()
                rewards, successes = [], []
                for a in ep.action:
                    obs, r, ok = env.step(a)
                    rewards.append(r)
                    successes.append(ok)
                assert max(rewards) == 4 and any(successes), (i, max(rewards))
                assert successes == [r == 4 for r in rewards]
                # the float32 actions make the replay differ slightly from the recording, not the task
                assert np.abs(obs["qpos"] - ep.qpos[-1]).max() < 0.2
    finally:
        env.close()


def test_env_reproduces_the_generators_replay_exactly() -> None:
    """Fed the generator's own (float64) joint trajectory, the env's qpos/qvel/reward are bit-equal
    to the generator's replay: reset and step are the same physics."""
    cfg = GeneratorConfig(episodes=1, seed=3, cameras=["right_wrist"], image_height=16, image_width=16, horizon=40)
    env = _env("aloha-transfer-cube:generator_seed=3", ["right_wrist"], 16)
    try:
        with TransferCubeGenerator(cfg) as gen:
            ep = gen.episode(5)
            noise_rng = np.random.default_rng(np.random.SeedSequence([3, 5]).spawn(2)[1])
            traj, _ = gen._ee_rollout(ep.box_pose, noise_rng)
        obs = env.reset(seed=5)
        np.testing.assert_array_equal(env.box_pose, ep.box_pose)
        for t in range(cfg.horizon):
            np.testing.assert_array_equal(obs["qpos"].astype(np.float32), ep.qpos[t])
            np.testing.assert_array_equal(obs["qvel"].astype(np.float32), ep.qvel[t])
            np.testing.assert_array_equal(obs["right_wrist_image"], ep.images["right_wrist"][t])
            obs, r, _ = env.step(traj[t])
            assert r == ep.reward[t]
        state = env.get_state()
        assert state.shape == (env.state_dim,) and env.action_dim == 14
        env.set_state(state)
        np.testing.assert_array_equal(env.get_state(), state)
    finally:
        env.close()


def test_bad_env_options_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(SimError, match="unknown option 'wobble'; the ALOHA env's options are generator_seed"):
        env_spec("aloha-transfer-cube:wobble=1")
    with pytest.raises(SimError, match="unknown option 'noise'"):
        env_spec("aloha-transfer-cube", env_kwargs={"noise": 0.1})
    with pytest.raises(SimError, match="option generator_seed: .*integer"):
        env_spec("aloha-transfer-cube:generator_seed=abc")
    with pytest.raises(SimError, match="unknown camera 'agentview' for env aloha-transfer-cube: cameras are top"):
        env_spec("aloha-transfer-cube", ["agentview"])
    env = _env()
    try:
        with pytest.raises(SimError, match="action has 7 values; expected 14"):
            env.reset(seed=0)
            env.step(np.zeros(7))
        with pytest.raises(SimError, match="seeds must be non-negative"):
            env.reset(seed=-1)
    finally:
        env.close()
    proc = run_cli("rollout", "--env", "aloha-transfer-cube:wobble=1", "--policy", "random", "-n", "1",
                   "--store", str(tmp_path / "s.zarr"))
    assert_one_line_error(proc, "SimError", "unknown option 'wobble'")
    assert not (tmp_path / "s.zarr").exists()


def test_rollout_records_aloha_episodes_in_store_conventions(tmp_path: Path) -> None:
    """`ldp-data rollout` in the ALOHA env writes the generator's streams (qpos, qvel, wrist camera)."""
    store = tmp_path / "r.zarr"
    run_cli("rollout", "--env", "aloha-transfer-cube", "--policy", "random", "-n", "2", "--horizon", "6",
            "--cameras", "right_wrist", "--image-size", "16", "--store", str(store), "--json", check=True)
    with Store.open(store) as st:
        eps = st.episodes()
        assert len(eps) == 2
        ep = eps[0]
        assert ep.task == "aloha_cube" and ep.success is False and ep.length == 7
        names = set(st.stream_names)
        assert {"obs/qpos", "obs/qvel", "obs/right_wrist_image", "action", "reward"} <= names
        assert "obs/robot0_eef_pos" not in names
        data = st.read_episode(ep.id, ["obs/qpos", "obs/right_wrist_image"])
        q, img = data["obs/qpos"], data["obs/right_wrist_image"]
        assert q.shape == (7, 14) and img.shape == (7, 16, 16, 3) and img.dtype == np.uint8
        assert st.stream_specs["action"].names[0] == "left_waist"
        assert st.stream_specs["action"].rate_hz == 50.0


@pytest.mark.slow
def test_tiny_state_run_evaluates_in_the_aloha_env(tmp_path: Path) -> None:
    """Generate 3 short scripted episodes (labelled optimal), train the state DP recipe for a few steps, evaluate it
    for 2 short episodes with `ldp-data eval --parallel 2` (the batched lockstep path) and the
    per-episode path."""
    from ldp_data.curation import LabelChange, label, split_paper
    from ldp_data.recipes import Recipe
    from ldp_data.sim.aloha import run_generation
    from ldp_models.training.pipeline import train

    store = tmp_path / "aloha.zarr"
    with Store.open_or_create(store, command="test") as st:
        run_generation(GeneratorConfig(episodes=3, seed=0, cameras=[], horizon=40), store=st)
        label(st, None, LabelChange(optimal=True))  # 40 steps end before the handover: call them demos
        split_paper(st, "paper", expert=2, val=1, pick="first")
    r = Recipe.load(ROOT / "recipes" / "aloha_cube" / "state" / "dp.yaml",
                    {"store": str(store), "train.steps": 10, "train.batch_size": 8, "train.warmup_steps": 2,
                     "train.checkpoint_every": 10})
    assert r.data.image_key is None and r.data.proprio_keys == ["obs/qpos"] and r.eval.env == "aloha-transfer-cube"
    run = tmp_path / "run"
    train(r, run, device="cpu")
    proc = run_cli("eval", str(run), "--episodes", "2", "--horizon", "16", "--parallel", "2", "--sampler", "ddim", "--ddim-steps", "2",
                   "--json", check=True)
    d = json.loads(proc.stdout)
    assert d["env"] == "aloha-transfer-cube" and d["episodes"] == 2
    assert [p["seed"] for p in d["per_episode"]] == [100000, 100001]  # the recipe's eval seeds
    assert all(1 <= p["steps"] <= 16 for p in d["per_episode"])
    assert (run / "eval" / "aloha-transfer-cube_seed100000_n2_ddim2-eta1.json").exists()
    # the per-episode path, failures written back into the store as suboptimal ALOHA episodes
    proc = run_cli("eval", str(run), "--episodes", "1", "--horizon", "8", "--store", str(store), "--json", check=True)
    assert json.loads(proc.stdout)["written_to_store"] == 1
    with Store.open(store) as st:
        last = st.episodes()[-1]
        assert last.task == "aloha_cube" and last.optimal is False and "eval" in last.tags
        assert st.read_episode(last.id, ["obs/qpos"])["obs/qpos"].shape == (9, 14)
