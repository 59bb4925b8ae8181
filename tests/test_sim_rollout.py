"""Scripted experts, the rollout loop, the policy protocol, robomimic HDF5 round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("robosuite")

from ldp_data.errors import SimError  # noqa: E402
from ldp_data.sim import Perturbation, Policy  # noqa: E402
from ldp_data.sim.rollout import RolloutOptions, iter_attempts, run_rollouts  # noqa: E402
from ldp_data.store import Store  # noqa: E402
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint  # noqa: E402

pytestmark = pytest.mark.sim


# -- policies used by the tests (also importable as tests.test_sim_rollout:Class) ---------------


class ZeroChunkPolicy:
    """Holds still with chunks of 4 zero actions (gripper open)."""

    def reset(self) -> None:
        self.calls = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["robot0_eef_pos"].shape == (3,)
        self.calls += 1
        chunk = np.zeros((4, 7))
        chunk[:, 6] = -1.0
        return chunk


class FlatActionPolicy:
    """Wrong: returns a flat (7,) action instead of a (k, 7) chunk."""

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.zeros(7)


class LateWrongPolicy:
    """Right shape for 10 steps, then a (1, 6) chunk: fails mid-episode."""

    def reset(self) -> None:
        self.t = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.t += 1
        return np.zeros((1, 7 if self.t <= 10 else 6))


def _attempts(**kw: object) -> list:
    return list(iter_attempts(RolloutOptions(**kw)))  # type: ignore[arg-type]


def test_scripted_lift_expert_succeeds_on_at_least_8_of_10_seeds() -> None:
    atts = _attempts(env="Lift", policy="scripted", episodes=10, horizon=150, seed=0)
    wins = sum(a.success for a in atts)
    assert wins >= 8, [a.success for a in atts]
    ep = atts[0].episode
    assert ep is not None and ep.success is True and ep.optimal is True and ep.has_actions
    # stops at the first success; the terminal row is that successful state
    assert ep.streams["success"][-1] and not ep.streams["success"][:-1].any()
    assert ep.length == atts[0].length + 1 and np.isnan(ep.streams["action"][-1]).all()
    assert ep.streams["done"][-2] and ep.streams["reward"][-2] == 1.0


def test_noisy_expert_fails_on_some_seeds() -> None:
    atts = _attempts(env="Lift", policy="scripted-noisy", episodes=10, horizon=120, seed=0,
                     perturbation=Perturbation.noisy_default())
    wins = sum(a.success for a in atts)
    assert 0 < wins < 10, [a.success for a in atts]
    failed = next(a.episode for a in atts if not a.success)
    assert failed.optimal is False and failed.has_actions and failed.success is False
    assert failed.length == 121  # ran to the horizon


def test_idle_head_and_pauses_stand_still_and_are_scored() -> None:
    from ldp_data.scores import motion

    plain = _attempts(env="Lift", policy="scripted", episodes=1, horizon=150, seed=3)[0]
    slow = _attempts(env="Lift", policy="scripted", episodes=1, horizon=150, seed=3,
                     perturbation=Perturbation(idle_head=12, pause_prob=0.05, pause_steps=6))[0]
    assert plain.success and slow.success and slow.length > plain.length + 12
    a = slow.episode.streams["action"]
    assert (a[:12, :6] == 0).all() and not (a[12, :6] == 0).all()
    v = motion.speed(slow.episode.streams["obs/robot0_eef_pos"].astype(float), 0.05)
    head, _ = motion.runs_at_ends(motion.idle_mask(v, None, 0.05), len(v) + 1)
    assert 12 <= head <= 14  # the controller takes a step or two to get going


def test_runs_are_reproducible_per_seed() -> None:
    a = _attempts(env="Lift", policy="scripted-noisy", episodes=2, horizon=30, seed=5,
                  perturbation=Perturbation.noisy_default())
    b = _attempts(env="Lift", policy="scripted-noisy", episodes=1, horizon=30, seed=6,
                  perturbation=Perturbation.noisy_default())
    assert a[1].episode.content_hash() == b[0].episode.content_hash()
    assert a[0].episode.content_hash() != a[1].episode.content_hash()


@pytest.mark.slow
@pytest.mark.parametrize("env", ["PickPlaceCan", "NutAssemblySquare"])
def test_can_and_square_experts(env: str) -> None:
    atts = _attempts(env=env, policy="scripted", episodes=5, horizon=350, seed=100)
    assert sum(a.success for a in atts) >= 4, [a.success for a in atts]


def test_policy_protocol_chunks() -> None:
    assert isinstance(ZeroChunkPolicy(), Policy)
    opts = RolloutOptions(env="Lift", policy="tests.test_sim_rollout:ZeroChunkPolicy", episodes=1, horizon=10)
    (att,) = list(iter_attempts(opts))
    ep = att.episode
    # chunks of 4 are executed whole; the horizon cuts the last one: 4 + 4 + 2 steps
    assert att.length == 10 and ep.length == 11 and not att.success and ep.optimal is False
    np.testing.assert_array_equal(ep.streams["action"][:10, 6], -1.0)


def test_keep_failures_cli(tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    proc = run_cli("rollout", "--env", "lift", "--policy", "scripted-noisy", "--episodes", "6", "--horizon", "60",
                   "--seed", "0", "--keep", "failures", "--store", str(store), "--json", check=True)
    s = json.loads(proc.stdout)
    assert s["attempts"] == 6 and s["kept"] == 6 - s["successes"] and s["added"] == s["kept"]
    assert 0 < s["kept"] < 6, s
    assert s["success_rate"] == round(s["successes"] / 6, 4)
    with Store.open(store) as st:
        recs = st.episodes()
        assert len(recs) == s["kept"]
        assert all(r.optimal is False and r.has_actions and r.success is False for r in recs)
        assert all(r.source_kind == "rollout" and "policy:scripted-noisy" in r.tags for r in recs)
        assert st.episodes("optimal=false and has_actions=true") == recs


def test_until_kept_successes(tmp_path: Path) -> None:
    with Store.open_or_create(tmp_path / "s.zarr") as st:
        s = run_rollouts(RolloutOptions(env="Lift", policy="scripted", horizon=100, keep="successes", until_kept=3),
                         store=st)
        assert s.kept == 3 and s.reached_target and st.n_episodes == 3
        assert all(r.optimal is True and r.success is True for r in st.episodes())


def _prefilled(tmp_path: Path) -> Path:
    store = tmp_path / "s.zarr"
    with Store.open_or_create(store) as st:
        run_rollouts(RolloutOptions(env="Lift", policy="scripted", episodes=1, horizon=60), store=st)
    return store


@pytest.mark.parametrize("policy,shape", [("FlatActionPolicy", "(7,)"), ("LateWrongPolicy", "(1, 6)")])
def test_wrongly_shaped_actions_leave_no_episode(tmp_path: Path, policy: str, shape: str) -> None:
    store = _prefilled(tmp_path)
    before = store_fingerprint(store)
    out = tmp_path / "r.hdf5"
    with Store.open_or_create(store) as st, pytest.raises(SimError, match=r"expected an action chunk \(k, 7\)"):
        run_rollouts(RolloutOptions(env="Lift", policy=f"tests.test_sim_rollout:{policy}", episodes=2, horizon=30),
                     store=st, out=str(out))
    assert store_fingerprint(store) == before
    assert not out.exists() and not list(tmp_path.glob("*.partial"))
    proc = run_cli("rollout", "--env", "Lift", "--policy", f"tests.test_sim_rollout:{policy}", "--episodes", "1",
                   "--horizon", "30", "--store", str(store))
    assert_one_line_error(proc, "SimError", f"returned shape {shape}", "expected an action chunk (k, 7)")
    assert store_fingerprint(store) == before


def test_unknown_env_and_camera_cli(tmp_path: Path) -> None:
    store = _prefilled(tmp_path)
    before = store_fingerprint(store)
    proc = run_cli("rollout", "--env", "Liftt", "--store", str(store))
    assert_one_line_error(proc, "SimError", "unknown env 'Liftt'")
    proc = run_cli("rollout", "--env", "Lift", "--cameras", "agentview,topcam", "--episodes", "1", "--store", str(store))
    assert_one_line_error(proc, "SimError", "unknown camera 'topcam'", "agentview")
    proc = run_cli("rollout", "--env", "Door", "--policy", "scripted", "--store", str(store))
    assert_one_line_error(proc, "SimError", "no scripted expert for env Door")
    assert store_fingerprint(store) == before


def test_rollout_hdf5_reingested_equals_direct_write(tmp_path: Path) -> None:
    """--out file.hdf5 read back by the robomimic ingest gives the episodes the store got."""
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

    out = tmp_path / "rollouts.hdf5"
    opts = RolloutOptions(env="Lift", policy="scripted-noisy", episodes=2, horizon=25, seed=3,
                          cameras=["agentview"], image_size=32, perturbation=Perturbation.noisy_default())
    with Store.open_or_create(tmp_path / "direct.zarr") as st:
        run_rollouts(opts, store=st, out=str(out))
        direct = [(st.episode(r.id), st.read_episode(r.id)) for r in st.episodes()]
    assert len(direct) == 2
    with RobomimicSource(out, RobomimicOptions(optimality="from-success")) as src:
        src.validate()
        back = list(src.iter_episodes())
    assert len(back) == 2
    for (rec, streams), ep in zip(direct, back, strict=True):
        assert ep.length == rec.length and ep.terminal_obs == rec.terminal_obs
        assert (ep.success, ep.optimal, ep.has_actions) == (rec.success, rec.optimal, rec.has_actions)
        # what robomimic's layout carries comes back bit for bit
        for name, arr in ep.streams.items():
            ref = streams[name]
            if name == "state":  # the terminal row's state has no slot in robomimic files
                arr, ref = arr[:-1], ref[:-1]
            assert arr.dtype == ref.dtype, name
            np.testing.assert_array_equal(arr, ref, err_msg=name)
        # and nothing but per-step success (no slot in robomimic files) is lost
        assert set(streams) - set(ep.streams) == {"success", "action_valid"}
    frames = back[0].streams["obs/agentview_image"]
    assert frames.shape[1:] == (32, 32, 3) and frames[0, -4:].mean() > frames[0, :4].mean()  # upright


def test_out_flipped_is_read_back_with_flip(tmp_path: Path) -> None:
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

    opts = RolloutOptions(env="Lift", policy="scripted", episodes=1, horizon=5, cameras=["agentview"], image_size=16)
    up, flipped = tmp_path / "up.hdf5", tmp_path / "flipped.hdf5"
    run_rollouts(opts, out=str(up))
    run_rollouts(opts, out=str(flipped), out_flip_images=True)
    import h5py

    with h5py.File(up) as a, h5py.File(flipped) as b:
        assert a["data"].attrs["image_orientation"] == "upright"
        assert b["data"].attrs["image_orientation"] == "flipped"
        np.testing.assert_array_equal(a["data/demo_0/obs/agentview_image"][()],
                                      b["data/demo_0/obs/agentview_image"][()][:, ::-1])
        assert json.loads(a["data"].attrs["env_args"])["env_name"] == "Lift"
        assert a["data/demo_0"].attrs["model_file"].startswith("<mujoco")
    with RobomimicSource(flipped, RobomimicOptions(flip_images=True)) as src:
        ep_f = next(src.iter_episodes())
    with RobomimicSource(up) as src:
        ep_u = next(src.iter_episodes())
    np.testing.assert_array_equal(ep_f.streams["obs/agentview_image"], ep_u.streams["obs/agentview_image"])
