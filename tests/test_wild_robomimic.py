"""robomimic-compatible files in the wild (issue 12): nested ``states`` groups, state-only files,
and bad inputs that used to end in a traceback or pass silently. Every file is written here
with h5py; each test asserts the exact outcome: the right content, or one line naming file
and field with the store's fingerprint unchanged."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from ldp_data.errors import ConfigError, SourceError
from ldp_data.sources.base import ingest_sources
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.store import Store

from .helpers import assert_one_line_error, run_cli, store_fingerprint

MakeFile = Callable[..., Path]


def ingest(store_path: Path, *files: Path, **opts: object) -> dict:
    with Store.open_or_create(store_path, command="ingest robomimic") as st:
        o = RobomimicOptions(**opts)  # type: ignore[arg-type]
        return ingest_sources(st, [lambda f=f: RobomimicSource(f, o) for f in files],
                              command="ingest robomimic", args={}).as_dict()


def write_nested_states(path: Path, n_demos: int = 2, length: int = 9) -> dict[str, dict[str, np.ndarray]]:
    """A recorder of another simulator: nested ``states`` and ``initial_state`` groups, no
    ``total`` attribute, no next_obs / rewards / dones, 8-d absolute-pose actions, a non-robosuite
    env_args. Returns what each demo holds, for comparison."""
    rng = np.random.default_rng(3)
    truth: dict[str, dict[str, np.ndarray]] = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Isaac-Stack-Cube-v0", "type": 2, "env_kwargs": {}})
        for k in range(n_demos):
            g = data.create_group(f"demo_{k}")
            d = {
                "actions": rng.normal(size=(length, 8)).astype(np.float32),
                "obs/joint_pos": rng.normal(size=(length, 9)).astype(np.float32),
                "obs/eef_pos": rng.normal(size=(length, 3)).astype(np.float32),
                "obs/table_cam_image": rng.integers(0, 255, size=(length, 16, 16, 3), dtype=np.uint8),
                "states/articulation/robot/joint_position": rng.normal(size=(length, 9)),
                "states/articulation/robot/joint_velocity": rng.normal(size=(length, 9)),
                "states/rigid_object/cube_1/root_pose": rng.normal(size=(length, 7)),
                "initial_state/articulation/robot/joint_position": rng.normal(size=(1, 9)),
            }
            for name, arr in d.items():
                g.create_dataset(name, data=arr)
            g["states/articulation/robot"].create_dataset("name", data=np.bytes_("franka"))  # not per-step
            g.attrs["num_samples"] = length
            g.attrs["success"] = True
            truth[f"demo_{k}"] = d
    return truth


def test_nested_states_ingest_exactly(tmp_path: Path, store_path: Path) -> None:
    path = tmp_path / "isaac.hdf5"
    truth = write_nested_states(path)
    d = ingest(store_path, path)
    assert d["added"] == 2
    assert any("states/articulation/robot/name" in w and "skipped" in w for w in d["warnings"])
    with Store.open(store_path) as st:
        assert "state/articulation/robot/joint_position" in st.stream_names
        assert not any(n.startswith("state/") and "initial" in n for n in st.stream_names)
        for rec in st.episodes():
            want = truth[rec.source_key.split("/")[-1]]
            ep = st.read_episode(rec.id)
            assert rec.length == 9 and not rec.terminal_obs  # no next_obs: no final row
            assert rec.task == "Isaac-Stack-Cube-v0"
            np.testing.assert_array_equal(ep["action"], want["actions"])
            np.testing.assert_array_equal(ep["obs/joint_pos"], want["obs/joint_pos"])
            np.testing.assert_array_equal(ep["obs/table_cam_image"], want["obs/table_cam_image"])
            for leaf in ("articulation/robot/joint_position", "rigid_object/cube_1/root_pose"):
                np.testing.assert_array_equal(ep[f"state/{leaf}"], want[f"states/{leaf}"])
            assert "reward" not in ep and "done" not in ep


def test_nested_states_via_cli(tmp_path: Path, store_path: Path) -> None:
    path = tmp_path / "isaac.hdf5"
    write_nested_states(path, n_demos=1)
    proc = run_cli("ingest", "robomimic", str(path), "--store", str(store_path))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "warning:" in proc.stderr and "states/articulation/robot/name" in proc.stderr


def _state_only(path: Path, n: int = 2, length: int = 7) -> Path:
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env"] = "Lift"
        for k in range(1, n + 1):  # raw robosuite collections are 1-based
            g = data.create_group(f"demo_{k}")
            g["states"] = rng.normal(size=(length, 32))
            g["actions"] = rng.normal(size=(length, 7))
    return path


def test_state_only_file_is_refused_with_a_pointer(tmp_path: Path, store_path: Path) -> None:
    path = _state_only(tmp_path / "raw.hdf5")
    with pytest.raises(SourceError, match=r"raw.hdf5: demo_1: obs: missing: a state-only file.*ingest render"):
        ingest(store_path, path)
    assert not store_path.exists()  # the failed first ingest left nothing behind
    proc = run_cli("ingest", "robomimic", str(path), "--store", str(store_path), "--image-size", "64")
    assert_one_line_error(proc, "raw.hdf5", "obs", "ingest render", "--state-only")
    assert not store_path.exists()


def test_state_only_when_asked(tmp_path: Path, store_path: Path) -> None:
    path = _state_only(tmp_path / "raw.hdf5")
    with pytest.raises(ConfigError, match="--state-only"):
        RobomimicOptions(state_only=True, image_size=(64, 64))
    ingest(store_path, path, state_only=True)
    with Store.open(store_path) as st, h5py.File(path) as f:
        assert st.n_episodes == 2
        assert sorted(st.stream_names) == ["action", "state"]
        np.testing.assert_array_equal(st.read_episode(0)["state"], f["data/demo_1/states"][()])


# -- bad inputs ------------------------------------------------------------------------------

def _damage(kind: str, path: Path) -> tuple[str, ...]:
    """Damage a good file in one way; return the pieces the error line must name."""
    with h5py.File(path, "r+") as f:
        g = f["data/demo_1"]
        if kind == "impossible-length":
            del g["actions"]
            g.create_dataset("actions", shape=(10**12, 7), dtype=np.float32, chunks=(1024, 7))
            return ("demo_1", "actions", "declares")
        if kind == "impossible-length-obs":
            del g["obs/object"]
            g.create_dataset("obs/object", shape=(10**12, 10), dtype=np.float64)
            return ("demo_1", "obs/object")
        if kind == "no-actions":
            del g["actions"]
            return ("demo_1", "actions", "missing")
        if kind == "nan-obs":
            v = g["obs/robot0_eef_pos"][()]
            v[4, 1] = np.nan
            g["obs/robot0_eef_pos"][...] = v
            return ("demo_1", "obs/robot0_eef_pos", "NaN/inf", "step 4")
        if kind == "inf-obs":
            v = g["obs/object"][()]
            v[0, 0] = np.inf
            g["obs/object"][...] = v
            return ("demo_1", "obs/object", "NaN/inf", "step 0")
        if kind == "env-args-not-json":
            f["data"].attrs["env_args"] = "{'env_name': 'Lift'"  # python repr, cut short
            return ("data", "env_args", "not a JSON object", "--task")
        if kind == "num-samples":
            g.attrs["num_samples"] = int(g["actions"].shape[0]) + 5
            return ("demo_1", "num_samples", "actions has")
        if kind == "states-group-length":
            del g["states"]
            g["states/robot/qpos"] = np.zeros((3, 9))
            return ("demo_1", "states/robot/qpos", "steps")
        if kind == "obs-not-group":
            del g["obs"]
            g["obs"] = np.zeros((3,))
            return ("demo_1", "obs", "not a group")
        if kind == "rewards-length":
            del g["rewards"]
            g["rewards"] = np.zeros((2,))
            return ("demo_1", "rewards", "values")
    raise ValueError(kind)


BAD = ["impossible-length", "impossible-length-obs", "no-actions", "nan-obs", "inf-obs", "env-args-not-json",
       "num-samples", "states-group-length", "obs-not-group", "rewards-length"]


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_one_line_store_unchanged(make_robomimic: MakeFile, store_path: Path, kind: str) -> None:
    good = make_robomimic("good.hdf5", n_demos=2, seed=1)
    ingest(store_path, good)
    before = store_fingerprint(store_path)
    bad = make_robomimic("bad.hdf5", n_demos=3, seed=2)
    with h5py.File(bad, "r+") as f:
        f["data/demo_1"].attrs["num_samples"] = f["data/demo_1/actions"].shape[0]
    needles = _damage(kind, bad)
    with pytest.raises(SourceError) as err:
        ingest(store_path, bad)
    msg = str(err.value)
    assert "\n" not in msg and "bad.hdf5" in msg
    for n in needles:
        assert n in msg, (n, msg)
    assert store_fingerprint(store_path) == before


@pytest.mark.parametrize("kind", ["impossible-length", "no-actions", "nan-obs", "env-args-not-json"])
def test_bad_input_cli(make_robomimic: MakeFile, store_path: Path, kind: str) -> None:
    good = make_robomimic("good.hdf5", n_demos=2, seed=1)
    run_cli("ingest", "robomimic", str(good), "--store", str(store_path), check=True)
    before = store_fingerprint(store_path)
    bad = make_robomimic("bad.hdf5", n_demos=3, seed=2)
    needles = _damage(kind, bad)
    proc = run_cli("ingest", "robomimic", str(bad), "--store", str(store_path))
    assert_one_line_error(proc, "bad.hdf5", *needles)
    assert store_fingerprint(store_path) == before


def test_env_args_not_json_with_task_is_a_named_warning(make_robomimic: MakeFile, store_path: Path) -> None:
    bad = make_robomimic("bad.hdf5", n_demos=2)
    _damage("env-args-not-json", bad)
    d = ingest(store_path, bad, task="Lift")
    assert d["added"] == 2
    assert len(d["warnings"]) == 1 and "bad.hdf5: data: env_args: is not a JSON object" in d["warnings"][0]
    with Store.open(store_path) as st:
        assert st.provenance()[-1].summary["warnings"] == d["warnings"]
        assert {r.task for r in st.episodes()} == {"lift"}  # --task Lift, canonical name


def test_mask_naming_a_missing_demo_is_a_named_warning(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=3, masks={"train": [0, 1, 7], "valid": [2]})
    proc = run_cli("ingest", "robomimic", str(path), "--store", str(store_path), "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["added"] == 3
    assert d["warnings"] == [f"{path}: mask/train: names demo_7, which the file does not have; "
                             "the tag is set on the demos that exist"]
    assert "warning:" in proc.stderr and "mask/train" in proc.stderr
    with Store.open(store_path) as st:
        assert [("train" in r.tags) for r in st.episodes()] == [True, True, False]
        assert st.provenance()[-1].summary["warnings"] == d["warnings"]


def test_lock_names_the_real_command(make_robomimic: MakeFile, store_path: Path) -> None:
    """While a first ingest holds a new store, a second writer is told which command holds it."""
    from ldp_data.errors import StoreLockedError

    with Store.open_or_create(store_path, command="ingest robomimic") as st:
        assert st.n_episodes == 0
        with pytest.raises(StoreLockedError, match="running 'ingest robomimic'"):
            Store.open(store_path, mode="a", command="label")


def test_failed_first_ingest_leaves_no_directory(make_robomimic: MakeFile, tmp_path: Path) -> None:
    bad = make_robomimic("bad.hdf5", n_demos=2)
    _damage("nan-obs", bad)
    for store in (tmp_path / "new.zarr", tmp_path / "deep" / "er" / "new.zarr"):
        proc = run_cli("ingest", "robomimic", str(bad), "--store", str(store))
        assert_one_line_error(proc, "obs/robot0_eef_pos")
        assert not store.exists()
        assert not list(store.parent.glob(".*ldp-new-*"))
    empty = tmp_path / "made_by_user.zarr"
    empty.mkdir()
    proc = run_cli("ingest", "robomimic", str(bad), "--store", str(empty))
    assert proc.returncode == 1
    assert empty.is_dir() and not any(empty.iterdir())  # the user's empty directory is left as it was


def test_abandoned_build_directory_is_cleaned_and_store_created(make_robomimic: MakeFile, tmp_path: Path) -> None:
    """A creator killed mid-build leaves only a hidden sibling; the next create removes it."""
    store = tmp_path / "s.zarr"
    stale = tmp_path / ".s.zarr.ldp-new-99999-deadbeef"
    (stale / "data").mkdir(parents=True)
    (stale / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group"}')
    (stale / ".ldp-lock").write_text("")
    good = make_robomimic("good.hdf5", n_demos=2)
    ingest(store, good)
    assert not stale.exists()
    with Store.open(store) as st:
        assert st.n_episodes == 2


def test_task_names_are_canonical_with_the_source_spelling_kept(make_robomimic: MakeFile, store_path: Path) -> None:
    """robomimic files say 'Lift', rollouts 'lift': the store holds one name, queries take either."""
    from ldp_data.episode import Episode

    ingest(store_path, make_robomimic(n_demos=2))
    with Store.open(store_path, mode="a") as st, st.operation("test"):
        st.append_episode(Episode(streams={"action": np.zeros((3, 7), np.float32)}, source_kind="rollout",
                                  source_uri="x", source_key="0", task="lift"))
        st.append_episode(Episode(streams={"action": np.ones((3, 7), np.float32)}, source_kind="other",
                                  source_uri="x", source_key="1", task="Isaac-Stack-Cube-v0"))
    with Store.open(store_path) as st:
        recs = st.episodes()
        assert [r.task for r in recs] == ["lift", "lift", "lift", "Isaac-Stack-Cube-v0"]
        assert [st.episode_attrs(r.id).get("source_task") for r in recs] == ["Lift", "Lift", None, None]
        assert len(st.episodes("task=Lift")) == len(st.episodes("task=lift")) == 3
        assert len(st.episodes("task!=LIFT")) == 1
