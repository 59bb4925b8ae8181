"""`ingest render` on files in the wild (issue 12): a robot without gripper joints, and a task
whose progress is not part of the MuJoCo state (robosuite Wipe: replaying states never wipes).
The state file is recorded here by running the real robosuite env."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("robosuite")

from tests.helpers import assert_one_line_error, run_cli, store_fingerprint  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def wipe_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A robomimic state file of 12 Wipe steps (WipingGripper: no gripper joints), recorded as a
    demo with ``success`` True — the episode a human wiped and the file says succeeded."""
    from ldp_data.sim.env import SimEnv, env_spec

    spec = env_spec("Wipe")
    env = SimEnv(spec)
    try:
        env.reset(seed=0)
        assert env.observe()["robot0_gripper_qpos"].shape == (0,)
        rng = np.random.default_rng(0)
        states, actions = [], []
        for _ in range(12):
            states.append(env.get_state())
            a = rng.uniform(-0.3, 0.3, size=env.action_dim)
            actions.append(a)
            env.step(a)
    finally:
        env.close()
    path = tmp_path_factory.mktemp("wipe") / "wipe.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(spec.env_args())
        g = data.create_group("demo_0")
        g["states"] = np.stack(states)
        g["actions"] = np.stack(actions)
        g.attrs["success"] = True
        g.attrs["num_samples"] = 12
    return path


def test_gripperless_and_unreproduced_success(wipe_file: Path, tmp_path: Path) -> None:
    from ldp_data.store import Store

    store = tmp_path / "s.zarr"
    proc = run_cli("ingest", "render", str(wipe_file), "--store", str(store), "--cameras", "none", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    d = json.loads(proc.stdout)
    assert d["added"] == 1 and d["steps_added"] == 13 and d["replay_mismatches"] == 1
    assert len(d["warnings"]) == 1 and "demo_0: success: the replay never succeeds" in d["warnings"][0]
    assert "warning:" in proc.stderr and "never succeeds" in proc.stderr
    with Store.open(store) as st:
        (rec,) = st.episodes()
        assert rec.optimal is None and rec.success is None
        attrs = st.episode_attrs(rec.id)
        assert attrs["replay_check"]["replayed_success"] is False
        assert attrs["replay_check"]["expected_from"] == "success attribute"
        assert "obs/robot0_gripper_qpos" not in st.stream_names  # zero-width: holds nothing, skipped
        ep = st.read_episode(rec.id)
        assert ep["obs/robot0_eef_pos"].shape == (13, 3) and np.isfinite(ep["obs/robot0_eef_pos"]).all()
        with h5py.File(wipe_file) as f:
            np.testing.assert_array_equal(ep["action"][:12], f["data/demo_0/actions"][()].astype(np.float32))
        assert st.provenance()[-1].summary["replay_mismatches"] == 1

    # --strict-replay: the same disagreement is a one-line error, the store unchanged
    before = store_fingerprint(store)
    other = tmp_path / "wipe_copy.hdf5"
    shutil.copy(wipe_file, other)
    proc = run_cli("ingest", "render", str(other), "--store", str(store), "--cameras", "none", "--strict-replay")
    assert_one_line_error(proc, "wipe_copy.hdf5", "demo_0", "success", "never succeeds", "--strict-replay")
    assert store_fingerprint(store) == before
