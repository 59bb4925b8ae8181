"""`ingest render`: replay the real robosuite Lift demo's states, render, recompute obs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("robosuite")

from ldp_data.errors import SimError  # noqa: E402
from ldp_data.sim.replay import RenderOptions, read_state_file, render_demo, render_into_store  # noqa: E402
from ldp_data.store import Store  # noqa: E402
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint  # noqa: E402

pytestmark = pytest.mark.sim

LIFT = "robosuite_raw/lift_panda_demo.hdf5"


@pytest.fixture
def lift_demo(shared_data: Path) -> Path:
    p = shared_data / LIFT
    if not p.exists():
        pytest.skip(f"{LIFT} is not in the shared data")
    return p


def _cube_qpos_addr() -> int:
    """Where the cube's free joint sits in the flattened state [time, qpos..., qvel...]."""
    from ldp_data.sim.env import SimEnv, env_spec

    env = SimEnv(env_spec("Lift"))
    try:
        return 1 + int(env.sim.model.get_joint_qpos_addr("cube_joint0")[0])
    finally:
        env.close()


def test_raw_demo_metadata(lift_demo: Path) -> None:
    jobs = read_state_file(lift_demo, RenderOptions(cameras=[]))
    assert [j.demo for j in jobs] == ["demo_1"]  # 1-based raw robosuite naming
    job = jobs[0]
    assert job.file_format == "robosuite-raw"
    assert job.spec.env_name == "Lift"
    assert job.spec.env_kwargs["controller_configs"]["type"] == "OSC_POSE"
    # model_file 'model_1.xml' is resolved next to the file, in models/<prefix>_model_1.xml
    assert job.model_xml is not None and job.model_xml.lstrip().startswith("<mujoco")


def test_replayed_cube_matches_recorded_states(lift_demo: Path) -> None:
    """obs/object (from the env's observables) agrees with the cube pose in the states."""
    ep = render_demo(read_state_file(lift_demo, RenderOptions(cameras=[]))[0], RenderOptions(cameras=[]))
    with h5py.File(lift_demo) as f:
        states = f["data/demo_1/states"][()]
    n = states.shape[0]
    assert ep.length == n + 1 and ep.terminal_obs
    addr = _cube_qpos_addr()
    cube_from_states = states[:, addr : addr + 3]
    cube_from_obs = ep.streams["obs/object"][:n, :3]
    np.testing.assert_allclose(cube_from_obs, cube_from_states, atol=1e-5)
    # the human lifted the cube: it rises >1 cm and the env calls the last states a success
    assert cube_from_states[-1, 2] - cube_from_states[0, 2] > 0.01
    assert ep.streams["success"][-1] and not ep.streams["success"][0]
    assert ep.success is True and ep.optimal is True and ep.has_actions
    np.testing.assert_array_equal(ep.streams["state"][:n], states)
    np.testing.assert_array_equal(ep.streams["action"][:n], f_actions(lift_demo))
    assert np.isnan(ep.streams["action"][n]).all()
    # the gripper closes on the cube somewhere in the middle of the demo
    gq = ep.streams["obs/robot0_gripper_qpos"][:, 0]
    assert gq.max() - gq.min() > 0.01


def f_actions(path: Path) -> np.ndarray:
    with h5py.File(path) as f:
        return f["data/demo_1/actions"][()].astype(np.float32)


@pytest.mark.slow
def test_render_real_lift_demo_into_store(lift_demo: Path, tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    proc = run_cli("ingest", "render", str(lift_demo), "--store", str(store), "--image-size", "32", "--json",
                   check=True, timeout=600)
    summary = json.loads(proc.stdout)
    assert summary["added"] == 1 and summary["steps_added"] == 413
    with Store.open(store) as st:
        (rec,) = st.episodes()
        assert rec.source_kind == "robosuite-render" and rec.source_key == "data/demo_1"
        assert rec.optimal is True and rec.has_actions is True and rec.success is True and rec.length == 413
        frames = st.read_episode(rec.id, streams=["obs/agentview_image"])["obs/agentview_image"]
    assert frames.shape == (413, 32, 32, 3) and frames.dtype == np.uint8
    flat = frames.reshape(len(frames), -1).astype(np.float32)
    assert (flat.max(axis=1) > 0).all(), "a frame rendered black"
    assert (flat.std(axis=1) > 5).all(), "a frame is blank (uniform)"
    # frames change over time: the arm moves, so first and last frames differ visibly
    assert np.abs(flat[0] - flat[-1]).mean() > 3
    assert len({f.tobytes() for f in frames}) > 100
    # upright: the table (bright, bottom of the agentview image) is below the dark background
    top, bottom = frames[0, :4].mean(), frames[0, -4:].mean()
    assert bottom > top
    # resumable: a second run skips the stored demo and leaves the store unchanged
    before = store_fingerprint(store)
    again = json.loads(run_cli("ingest", "render", str(lift_demo), "--store", str(store), "--image-size", "32",
                               "--json", check=True).stdout)
    assert again["skipped_already_stored"] == 1 and again["added"] == 0
    assert store_fingerprint(store) == before


def _copy_with_states(src: Path, dst: Path, cols: int) -> Path:
    shutil.copy(src, dst)
    (dst.parent / "models").mkdir(exist_ok=True)
    with h5py.File(dst, "a") as f:
        g = f["data/demo_1"]
        states = g["states"][()]
        del g["states"]
        g["states"] = states[:, :cols]
    return dst


def test_states_that_do_not_fit_the_model(lift_demo: Path, tmp_path: Path) -> None:
    bad = _copy_with_states(lift_demo, tmp_path / "lift_bad.hdf5", 31)
    store = tmp_path / "s.zarr"
    # a store with one good episode first, to show a failed render leaves it as it was
    with Store.open_or_create(store) as st:
        render_into_store(st, [lift_demo], RenderOptions(cameras=[]))
    before = store_fingerprint(store)
    with Store.open_or_create(store) as st, pytest.raises(SimError, match=r"lift_bad\.hdf5: demo_1: states: dimension 31"):
        render_into_store(st, [bad], RenderOptions(cameras=[]))
    assert store_fingerprint(store) == before
    proc = run_cli("ingest", "render", str(bad), "--store", str(store), "--cameras", "none")
    assert_one_line_error(proc, "SimError", "lift_bad.hdf5", "demo_1", "states", "32")
    assert store_fingerprint(store) == before


def test_unknown_camera_is_a_clear_error(lift_demo: Path, tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    with Store.open_or_create(store) as st:
        render_into_store(st, [lift_demo], RenderOptions(cameras=[]))
    before = store_fingerprint(store)
    other = tmp_path / "again.hdf5"  # another source file, so it is not skipped as already stored
    shutil.copy(lift_demo, other)
    proc = run_cli("ingest", "render", str(other), "--store", str(store), "--cameras", "agentview,nocam")
    assert_one_line_error(proc, "SimError", "unknown camera 'nocam'", "agentview")
    assert store_fingerprint(store) == before


def test_unknown_obs_key(lift_demo: Path, tmp_path: Path) -> None:
    with Store.open_or_create(tmp_path / "s.zarr") as st:
        with pytest.raises(SimError, match="obs/robot0_nothing: the Lift env has no such observation"):
            render_into_store(st, [lift_demo], RenderOptions(cameras=[], obs_keys=("robot0_nothing",)))
        assert st.n_episodes == 0


@pytest.mark.slow
def test_two_workers_give_the_same_episodes(lift_demo: Path, tmp_path: Path) -> None:
    short = tmp_path / "lift_short_demo.hdf5"  # a second, different demo: the first 150 steps
    shutil.copy(lift_demo, short)
    with h5py.File(short, "a") as f:
        g = f["data/demo_1"]
        for name in ("states", "actions", "joint_torques"):
            arr = g[name][()]
            del g[name]
            g[name] = arr[:150]
    opts = RenderOptions(cameras=[])
    with Store.open_or_create(tmp_path / "a.zarr") as a:
        render_into_store(a, [lift_demo, short], opts, workers=1)
        ha = [(r.source_key, r.length, r.content_hash) for r in a.episodes()]
    with Store.open_or_create(tmp_path / "b.zarr") as b:
        render_into_store(b, [lift_demo, short], opts, workers=2)
        hb = [(r.source_key, r.length, r.content_hash) for r in b.episodes()]
    assert [h[1] for h in ha] == [413, 151]
    assert ha == hb  # same content, same order, whichever process rendered it


def test_robomimic_state_only_file_renders_back_the_rollout(tmp_path: Path) -> None:
    """A robomimic file (env_args + states + model_file XML, obs removed) renders back to the
    observations the rollout that wrote it recorded — in the stored model, not a stand-in."""
    from ldp_data.sim.rollout import RolloutOptions, run_rollouts

    out = tmp_path / "lift_rollout.hdf5"
    opts = RolloutOptions(env="Lift", policy="scripted", episodes=1, horizon=20, cameras=["agentview"], image_size=32)
    with Store.open_or_create(tmp_path / "direct.zarr") as st:
        run_rollouts(opts, store=st, out=str(out))
        direct = st.read_episode(0)
    with h5py.File(out, "a") as f:  # make it a low-dim-less, image-less "raw" robomimic file
        del f["data/demo_0/obs"], f["data/demo_0/next_obs"]
    (job,) = read_state_file(out, RenderOptions(image_size=(32, 32)))
    assert job.file_format == "robomimic" and job.model_note == "stored model_file XML"
    ep = render_demo(job, RenderOptions(image_size=(32, 32), model="stored"))
    assert ep.attrs["model"] == "stored model_file XML"
    n = ep.length - 1
    assert ep.length == direct["action"].shape[0] == 21
    # robosuite computes a stepped obs from kinematics of the state before the last physics
    # substep (2 ms earlier); replay computes it from the state itself: equal to within the
    # motion of one substep (< 3 mm here), exactly equal at the reset state
    for name in ("obs/robot0_eef_pos", "obs/object", "obs/robot0_gripper_qpos"):
        np.testing.assert_allclose(ep.streams[name][:n], direct[name][:n], atol=3e-3, err_msg=name)
        np.testing.assert_allclose(ep.streams[name][0], direct[name][0], atol=1e-6, err_msg=name)
    img, ref = ep.streams["obs/agentview_image"][:n].astype(int), direct["obs/agentview_image"][:n].astype(int)
    assert np.abs(img - ref).mean() < 2.0  # same states, same renderer: (nearly) the same pixels
    assert (img[0] == ref[0]).all()
    np.testing.assert_array_equal(ep.streams["action"][:n], direct["action"][:n])
