"""Shards written by concurrent array-job tasks, read as one collection, merged into one store.

Real robomimic files (written with h5py by ``ldp_data.testing``), real CLI processes started at
once, real zarr stores on disk; the single-store ingest of the same files is the reference.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ldp_data.curation import LabelChange, label, split_paper
from ldp_data.errors import CollectionError, ReadOnlyStoreError
from ldp_data.inspect import role, summarize
from ldp_data.recipes import Recipe, resolve
from ldp_data.samplers import FrameSampler, ObsLayout, TransitionSampler, WindowSampler, compute_stats
from ldp_data.sources.base import ingest_sources, iter_factories
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.store import Collection, Store
from ldp_data.store.collection import files_for_shard, read_manifest, shard_task, write_manifest
from ldp_data.store.merge import merge
from ldp_data.testing.synthetic import write_robomimic
from tests.helpers import ROOT, assert_one_line_error, run_cli, store_fingerprint

N_SHARDS = 3
PROPRIO = ["obs/robot0_eef_pos", "obs/object"]


def _files(d: Path) -> list[Path]:
    """Seven files: five of successful demos, two of failures (suboptimal by --optimality from-success)."""
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(5):
        out.append(write_robomimic(d / f"demos_{k}.hdf5", n_demos=2 + k % 2, length=[9 + k, 12 + k, 7][: 2 + k % 2],
                                   image_size=12, seed=10 + k, masks={"better": [0]},
                                   success=[True] * (2 + k % 2)))
    for k in range(2):
        out.append(write_robomimic(d / f"fail_{k}.hdf5", n_demos=3, length=10 + k, image_size=12, seed=50 + k,
                                   success=[False, False, True]))
    return out


INGEST = ("--optimality", "from-success", "--tag", "lift")


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "ldp_data", *args]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Three shards written by three CLI processes running at the same time (each told its index
    the way a scheduler tells it), a manifest over them, and the single-store ingest of the same files."""
    d = tmp_path_factory.mktemp("coll")
    files = _files(d / "raw")
    env = dict(os.environ, COLUMNS="200")
    for k in ("JOB_COMPLETION_INDEX", "SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT"):
        env.pop(k, None)
    task_env = [  # a Kubernetes indexed Job, a SLURM array (--array=1-3), an explicit option
        ({"JOB_COMPLETION_INDEX": "0"}, ["--num-shards", "3"]),
        ({"SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_COUNT": "3"}, []),
        ({}, ["--shard-index", "2", "--num-shards", "3"]),
    ]
    # every task gets the whole list (in a different order): the rule partitions it the same way
    orders = [files, files[::-1], files[3:] + files[:3]]
    procs, started = [], []
    for (extra_env, opts), order in zip(task_env, orders, strict=True):
        started.append(time.monotonic())
        procs.append(subprocess.Popen(
            _cmd("ingest", "robomimic", *map(str, order), "--store", str(d / "shards" / "part-{index}.zarr"),
                 *INGEST, *opts, "--json"),
            cwd=ROOT, env={**env, **extra_env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    ended = [0.0] * len(procs)
    while any(e == 0.0 for e in ended):
        for i, p in enumerate(procs):
            if ended[i] == 0.0 and p.poll() is not None:
                ended[i] = time.monotonic()
        time.sleep(0.02)
    outs = [p.communicate() for p in procs]
    for p, (_, e) in zip(procs, outs, strict=True):
        assert p.returncode == 0, e
    assert max(started) < min(ended), "the three tasks did not run at the same time"
    single = d / "single.zarr"  # the reference: one process ingests every file into one store
    with Store.create(single) as st:
        ingest_sources(st, iter_factories(map(str, files), lambda p: RobomimicSource(p, RobomimicOptions(
            optimality="from-success", extra_tags=("lift",)))), command="ingest robomimic", args={})
    shards = [d / "shards" / f"part-{i}.zarr" for i in range(N_SHARDS)]
    manifest = d / "lift.collection.json"
    write_manifest(manifest, shards)
    with Collection.open(manifest) as coll:
        created = coll.describe()
    return {"dir": d, "files": files, "shards": shards, "manifest": manifest, "single": single,
            "created": created, "ingests": [json.loads(o) for o, _ in outs]}


def _key(r) -> str:
    return r.content_hash


def test_array_tasks_partition_the_files(built: dict) -> None:
    files = sorted(map(str, built["files"]))
    for i, shard in enumerate(built["shards"]):
        with Store.open(shard) as st:
            uris = {r.source_uri for r in st.episodes()}
        assert uris == set(files[i::N_SHARDS]), i  # file k of the sorted list -> shard k mod 3
    assert sum(o["added"] for o in built["ingests"]) == Store.open(built["single"]).n_episodes


def test_collection_reads_like_one_store(built: dict) -> None:
    with Store.open(built["manifest"]) as coll, Store.open(built["single"]) as one:
        assert isinstance(coll, Collection)
        assert (coll.n_episodes, coll.n_steps) == (one.n_episodes, one.n_steps)
        assert coll.stream_specs.keys() == one.stream_specs.keys()
        # ids: shard k's episodes follow the earlier shards' (docs/store-format.md)
        offs = [0]
        for shard in built["shards"]:
            offs.append(offs[-1] + Store.open(shard).n_episodes)
        assert [s["ids"] for s in built["created"]["shards"]] == [[a, b - 1] for a, b in zip(offs, offs[1:], strict=False)]
        recs, ref = {_key(r): r for r in coll.episodes()}, {_key(r): r for r in one.episodes()}
        assert recs.keys() == ref.keys()
        for h, r in recs.items():
            o = ref[h]
            for f in ("optimal", "success", "has_actions", "length", "tags", "quality", "source_uri", "source_key",
                      "terminal_obs", "task"):
                assert getattr(r, f) == getattr(o, f), (f, h)
            a, b = coll.read_episode(r.id), one.read_episode(o.id)
            assert a.keys() == b.keys()
            for name in a:
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
            # global steps: a frame read by the collection's step index is the episode's frame
            np.testing.assert_array_equal(coll.read_frame("obs/agentview_image", r.start + 1), b["obs/agentview_image"][1])
        assert np.array_equal(np.diff(np.r_[0, coll.episode_ends]), [r.length for r in coll.episodes()])
        # a batch of steps from every shard, in any order, reads as the single store's same steps
        pairs = [(r.start + t, ref[h].start + t) for h, r in recs.items() for t in (0, r.length - 1)]
        order = np.random.default_rng(0).permutation(len(pairs))
        cs, os_ = [pairs[i][0] for i in order], [pairs[i][1] for i in order]
        a, b = coll.read_batch(cs), one.read_batch(os_)
        assert a.keys() == b.keys() and "action_valid" in a
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        # the same query language, collection-wide ids
        for q in ("optimal=true", "optimal=false and has_actions=true", "tag:better", "id in 2..6", "not tag:better"):
            assert len(coll.episodes(q)) == len(one.episodes(q)) or q.startswith("id"), q
        assert [r.id for r in coll.episodes("id in 2..6")] == [2, 3, 4, 5, 6]
        a, b = summarize(coll), summarize(one)
        for k in ("episodes", "frames", "by_role", "by_source_flags", "tags", "success", "lengths"):
            assert a[k] == b[k], k
        np.testing.assert_allclose(a["actions"]["mean"], b["actions"]["mean"], rtol=1e-6)
        assert a["collection"]["duplicate_episodes"] == 0
        assert len(coll.provenance()) == N_SHARDS and {r.index for r in coll.provenance()} == {0, 1, 2}
        assert sorted({r.ingest for r in coll.episodes()}) == [0, 1, 2]


def _public(cls: type) -> set[str]:
    """The public attribute names of ``cls``. Under mutation testing (scripts/mutation) mutmut
    adds a copy of every method to its class for each of its mutants, named
    ``x\u01c1Class\u01c1method__mutmut_N`` (U+01C1, a character no name of ours has): those
    are mutmut's, not the API, and would make Store look like it has hundreds of methods
    Collection lacks."""
    return {n for n in dir(cls) if not n.startswith("_") and "\u01c1" not in n}


def test_collection_has_the_store_read_api() -> None:
    """Everything a reader may call on a Store exists on a Collection (a new Store read API
    needs its collection counterpart): the guard for the samplers' interface."""
    creation = {"create", "open_or_create"}
    mine = _public(Collection)
    missing = {n for n in _public(Store) if n not in creation} - mine
    assert not missing, f"Collection lacks {sorted(missing)}"


def _recipe(store: str, **kw: object) -> Recipe:
    base: dict = {"name": "t", "store": store, "split": "paper",
                  "data": {"image_key": None, "proprio_keys": PROPRIO},
                  "vae": {"where": "", "parts": None},
                  "planner": {"parts": ["expert", "action_free"]}, "idm": {"parts": ["expert", "suboptimal"]},
                  "horizons": {"window": 9, "action": 4}}
    base.update(kw)
    return Recipe.model_validate(base)


def test_samplers_by_role_on_a_collection(built: dict) -> None:
    """Selections by role over the manifest: the IDM pools hold the very transitions of the
    single store, every batch is exactly 50/50 optimal/suboptimal; windows and frames sample."""
    layout = ObsLayout(latent_key=None, proprio_keys=PROPRIO)
    samplers = []
    for path in (built["manifest"], built["single"]):
        with Store.open(path) as st:
            opt = [r.id for r in st.episodes("optimal=true and has_actions=true")]
            sub = [r.id for r in st.episodes("optimal=false and has_actions=true")]
            assert (len(opt), len(sub)) == (14, 4)
            stats = compute_stats(st, layout, opt, opt + sub)
        samplers.append((TransitionSampler(str(path), opt, sub, layout, stats, batch_size=16, seed=3), opt, stats))
    (ts, opt, stats), (ts_one, _, stats_one) = samplers
    np.testing.assert_array_equal(stats.obs_min, stats_one.obs_min)
    assert ts.counts() == ts_one.counts()
    for (name, data, idx), (name1, data1, idx1) in zip(ts.pools, ts_one.pools, strict=True):
        assert name == name1  # the same transitions (s, s_next, a), whatever the episode order
        rows = np.sort(np.concatenate([data.obs[idx], data.obs[idx + 1], data.actions[idx]], 1), axis=0)
        ref = np.sort(np.concatenate([data1.obs[idx1], data1.obs[idx1 + 1], data1.actions[idx1]], 1), axis=0)
        np.testing.assert_array_equal(rows, ref)
    rng = np.random.default_rng(0)
    for _ in range(20):
        b = ts.sample(rng)
        assert int(b["optimal"].sum()) == 8 and len(b["optimal"]) == 16
        assert torch_isfinite(b["action"])
    ws = WindowSampler(str(built["manifest"]), opt, layout, stats, horizon=4, batch_size=8)
    w = ws.sample(rng)
    assert w["future"].shape == (8, 3, stats.obs_min.shape[0]) and set(w["episode"].tolist()) <= set(opt)
    n = Store.open(built["manifest"]).n_episodes
    fs = FrameSampler(str(built["manifest"]), list(range(n)), "obs/agentview_image", batch_size=6)
    assert fs.sample(rng)["image"].shape == (6, 3, 12, 12) and len(fs) == Store.open(built["manifest"]).n_steps


def test_split_and_recipe_on_a_collection(built: dict, tmp_path: Path) -> None:
    """A paper split made through the collection (routed to the shards) and a recipe whose
    store: is the manifest: the same role counts as on one store."""
    import shutil

    manifest = _copy_collection(built, tmp_path)
    d = manifest.parent
    single = tmp_path / "single.zarr"
    shutil.copytree(built["single"], single)
    for path in (manifest, single):
        with Store.open(path, mode="a", command="split") as st:
            split_paper(st, "paper", expert=3, action_free=5, suboptimal=4, val=1, seed=0)
            label(st, "split:paper=action_free", LabelChange(strip_actions=True))
    recipe_file = d / "r.yaml"
    recipe_file.write_text(json.dumps(_recipe("c.json").model_dump(mode="json")))
    with Store.open(manifest) as coll, Store.open(single) as one:
        assert summarize(coll)["by_role"] == summarize(one)["by_role"]
        assert summarize(coll)["splits"] == summarize(one)["splits"]
        rc, ro = resolve(Recipe.load(recipe_file), coll), resolve(_recipe(str(single)), one)
        assert rc.counts() == ro.counts() == {"vae": 0, "planner": 8, "idm_optimal": 3, "idm_suboptimal": 4, "val": 1}
        assert {role(coll.episode(i)) for i in rc.idm_suboptimal} == {"suboptimal"}
        assert {role(coll.episode(i)) for i in rc.planner} == {"expert", "action-free"}
    for shard in d.glob("shards/*.zarr"):  # the split went into each shard's own table, logged there
        with Store.open(shard) as st:
            assert [p.command for p in st.provenance()][-2:] == ["split", "label"]


def torch_isfinite(x) -> bool:
    import torch

    return bool(torch.isfinite(x).all())


def _compare_to_single(merged: Path, single: Path) -> None:
    with Store.open(merged) as m, Store.open(single) as one:
        assert (m.n_episodes, m.n_steps) == (one.n_episodes, one.n_steps)
        assert m.stream_specs == one.stream_specs
        recs, ref = {_key(r): r for r in m.episodes()}, {_key(r): r for r in one.episodes()}
        assert recs.keys() == ref.keys()
        for h, r in recs.items():
            o = ref[h]
            assert r.model_dump(exclude={"id", "start", "ingest"}) == o.model_dump(exclude={"id", "start", "ingest"})
            assert m.episode_attrs(r.id) == one.episode_attrs(o.id)
            a = m.read_episode(r.id, include_stripped=True)
            b = one.read_episode(o.id, include_stripped=True)
            assert a.keys() == b.keys()
            for name in a:
                assert a[name].dtype == b[name].dtype
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_merge_gives_the_single_store_ingest(built: dict, tmp_path: Path) -> None:
    """The CLI path: collection create, inspect on the manifest, merge; merged = single ingest."""
    manifest = tmp_path / "lift.collection.json"
    d = json.loads(run_cli("collection", "create", str(manifest), *map(str, built["shards"]), "--json",
                           check=True).stdout)
    n = Store.open(built["single"]).n_episodes
    assert d["episodes"] == n and [s["episodes"] for s in d["shards"]] == [s["episodes"] for s in built["created"]["shards"]]
    info = json.loads(run_cli("inspect", str(manifest), "--json", check=True).stdout)
    assert info["episodes"] == n and len(info["collection"]["shards"]) == N_SHARDS
    assert info["by_role"] == summarize(Store.open(built["single"]))["by_role"]
    out = tmp_path / "merged.zarr"
    proc = run_cli("merge", str(manifest), "--store", str(out), "--json", check=True)
    d = json.loads(proc.stdout)
    assert (d["episodes_in"], d["added"], d["duplicates"]) == (n, n, 0)
    _compare_to_single(out, built["single"])
    with Store.open(out) as m:
        prov = m.provenance()
        assert [p.command for p in prov] == ["merge"] and len(prov[0].args["shards"]) == N_SHARDS
        assert all(s["provenance"][0]["command"] == "ingest robomimic" for s in prov[0].args["shards"])
    # merging again (a rerun, or the shards named one by one) adds nothing: counts in = out
    d = merge(built["shards"], out).as_dict()
    assert (d["episodes_in"], d["added"], d["duplicates"]) == (n, 0, n)


def test_merge_carries_flags_splits_trims_scores(built: dict, tmp_path: Path) -> None:
    """Edits made through the collection (strip, tags, quality, a split, a score, a trim) come
    through merge exactly as the same edits on the single store."""
    import shutil

    manifest = _copy_collection(built, tmp_path)
    single = tmp_path / "single.zarr"
    shutil.copytree(built["single"], single)
    for path in (manifest, single):
        with Store.open(path, mode="a", command="edit") as st:
            by_hash = sorted(st.episodes(), key=_key)
            ids = np.array([r.id for r in by_hash[:3]])
            label(st, "id in [" + ",".join(map(str, ids)) + "]",
                  LabelChange(strip_actions=True, quality="good", add_tags=["picked"]))
            score = np.full(st.n_episodes, np.nan)
            head = np.zeros(st.n_episodes, np.int64)
            for rank, r in enumerate(by_hash):
                if rank % 2:
                    score[r.id] = rank / 10
                head[r.id] = rank % 3
            with st.operation("score test"):
                st.write_columns({"score.test": score, "trim.head": head}, {"score.test": {"method": "rank"}})
            st.update_episodes({"splits": (ids, [{"s": "train"}, {"s": "val"}, {"s": "train"}])})
    out = tmp_path / "merged.zarr"
    res = merge([manifest], out)
    assert (res.episodes_in, len(res.added)) == (Store.open(single).n_episodes,) * 2
    _compare_to_single(out, single)
    with Store.open(out) as m:
        recs = m.episodes()
        assert sum(r.actions_stripped for r in recs) == 3 and sum("picked" in r.tags for r in recs) == 3
        assert sum("score.test" in r.scores for r in recs) == len(recs) // 2
        assert m.column_info("score.test")["method"] == "rank"
        assert sorted(r.splits.get("s", "") for r in recs if r.splits) == ["train", "train", "val"]
        assert any(r.trim_head for r in recs)


def test_failed_merge_leaves_no_store(built: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A merge that fails half-way (here: reading the 5th episode) leaves no new store, and
    leaves an existing target exactly as it was."""
    from ldp_data.errors import StoreError
    from ldp_data.store import merge as merge_mod

    real, calls = merge_mod.read_whole, []

    def failing(st, rec):
        calls.append(rec.id)
        if len(calls) == 5:
            raise StoreError(f"{st.path}: episode {rec.id}: unreadable (injected)")
        return real(st, rec)

    monkeypatch.setattr(merge_mod, "read_whole", failing)
    out = tmp_path / "new.zarr"
    with pytest.raises(StoreError, match="injected"):
        merge_mod.merge([built["manifest"]], out)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".new.zarr")]
    target = tmp_path / "existing.zarr"
    import shutil

    shutil.copytree(built["shards"][0], target)
    before = store_fingerprint(target)
    calls.clear()
    with pytest.raises(StoreError, match="injected"):
        merge_mod.merge(built["shards"][1:], target)
    assert store_fingerprint(target) == before


def test_incompatible_shards_are_one_line_errors(built: dict, tmp_path: Path) -> None:
    other = tmp_path / "other.zarr"
    with Store.create(other) as st:
        ingest_sources(st, [lambda: RobomimicSource(str(built["files"][0]), RobomimicOptions(image_size=(8, 8)))],
                       command="ingest robomimic", args={})
    manifest = tmp_path / "bad.json"
    proc = run_cli("collection", "create", str(manifest), str(built["shards"][0]), str(other))
    line = assert_one_line_error(proc, "CollectionError", "obs/agentview_image", "shape", "other.zarr", "part-0.zarr")
    assert "[8, 8, 3]" in line and not manifest.exists()
    proc = run_cli("merge", str(built["shards"][0]), str(other), "--store", str(tmp_path / "m.zarr"))
    assert_one_line_error(proc, "CollectionError", "obs/agentview_image", "other.zarr")
    assert not (tmp_path / "m.zarr").exists()


def _write(p: Path, obj: object) -> Path:
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def test_bad_manifests_are_one_line_errors(built: dict, tmp_path: Path) -> None:
    good = json.loads(built["manifest"].read_text())
    rel = os.path.relpath(built["shards"][0], tmp_path)
    cases = [
        ('{"format": "ldp-data-collection", "version": 1, "shards": [', "not JSON (line 1"),
        ({"format": "ldp-data-collection", "version": 2, "shards": [{"path": rel}]}, "manifest version 2"),
        ({"format": "ldp-data-collection", "version": 1, "shards": []}, "shards: List should have at least 1"),
        ({"format": "ldp-data-collection", "version": 1, "shards": [{"path": rel, "colour": 1}]}, "shards.0.colour"),
        ({"format": "ldp-data-collection", "version": 1, "shards": [{"path": rel}, {"path": rel}]},
         "shards.1.path: '" + rel + "' is already shard 0"),
        ({"format": "ldp-data-collection", "version": 1, "shards": [{"path": "nowhere.zarr"}]},
         "shard 0 (nowhere.zarr): no store there"),
        ({"format": "ldp-data-collection", "version": 1, "shards": [{"path": rel, "episodes": 999}]},
         "the manifest pins 999"),
        ({"format": "ldp-data-collection", "version": 1,
          "shards": [{"path": rel, "episodes": good["shards"][0]["episodes"], "steps": 1}]}, "the manifest says 1"),
    ]
    for i, (content, needle) in enumerate(cases):
        p = _write(tmp_path / f"m{i}.json", content)
        with pytest.raises(CollectionError) as err:
            Collection.open(p)
        msg = str(err.value)
        assert needle in msg and str(p) in msg and "\n" not in msg, (needle, msg)
    # through the CLI, as a user sees it: one line, no traceback
    assert_one_line_error(run_cli("inspect", str(tmp_path / "m6.json")), "CollectionError", "pins 999")


def test_collection_writes_only_where_meaningful(built: dict, tmp_path: Path) -> None:
    from tests.test_store import make_episode

    with Store.open(built["manifest"]) as coll:
        with pytest.raises(ReadOnlyStoreError, match="read-only"):
            coll.update_episodes({"quality": (np.array([0]), ["x"])})
    with Store.open(built["manifest"], mode="a") as coll:
        with pytest.raises(ReadOnlyStoreError, match="does not take new episodes.*merge"):
            coll.append_episode(make_episode(4, seed=0))


def test_pinned_counts_keep_ids_when_a_shard_grows(built: dict, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "c"
    shutil.copytree(built["dir"] / "shards", d / "shards")
    shards = [d / "shards" / f"part-{i}.zarr" for i in range(N_SHARDS)]
    pinned, live = d / "pinned.json", d / "live.json"
    write_manifest(pinned, shards)
    write_manifest(live, shards, pin=False)
    assert read_manifest(pinned).shards[0].path == "shards/part-0.zarr"  # relative to the manifest
    before = [(r.id, r.content_hash) for r in Collection.open(pinned).episodes()]
    extra = write_robomimic(tmp_path / "extra.hdf5", n_demos=2, length=6, image_size=12, seed=99)
    with Store.open(shards[0], mode="a") as st:
        ingest_sources(st, [lambda: RobomimicSource(str(extra), RobomimicOptions())], command="ingest robomimic",
                       args={})
    with Collection.open(pinned) as c:
        assert [(r.id, r.content_hash) for r in c.episodes()] == before
        assert c.describe()["shards"][0]["not_shown"] == 2
    with Collection.open(live) as c:
        assert c.n_episodes == len(before) + 2


def test_shard_rule_and_scheduler_variables() -> None:
    files = [f"f{i}.hdf5" for i in range(7)]
    parts = [files_for_shard(files[::-1], i, 3) for i in range(3)]
    assert sorted(sum(parts, [])) == files and parts[0] == ["f0.hdf5", "f3.hdf5", "f6.hdf5"]
    assert shard_task(None, None, {"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_MIN": "4",
                                   "SLURM_ARRAY_TASK_COUNT": "4"}) == (1, 4)
    assert shard_task(None, 8, {"JOB_COMPLETION_INDEX": "7"}) == (7, 8)
    for env, count, needle in (({}, 4, "no shard index"), ({"JOB_COMPLETION_INDEX": "2"}, None, "no shard count"),
                               ({"JOB_COMPLETION_INDEX": "x"}, 2, "not an integer"),
                               ({"JOB_COMPLETION_INDEX": "4"}, 4, "outside [0, 4)")):
        with pytest.raises(CollectionError, match=needle.replace("[", r"\[").replace(")", r"\)")):
            shard_task(None, count, env)


def test_array_task_without_placeholder_or_files(built: dict, tmp_path: Path) -> None:
    proc = run_cli("ingest", "robomimic", str(built["files"][0]), "--store", str(tmp_path / "one.zarr"),
                   "--shard-index", "0", "--num-shards", "2")
    assert_one_line_error(proc, "CollectionError", "{index}")
    proc = run_cli("ingest", "robomimic", str(built["files"][0]), "--store", str(tmp_path / "p-{index}.zarr"),
                   "--shard-index", "1", "--num-shards", "2", "--json", check=True)
    assert json.loads(proc.stdout)["added"] == 0 and not list(tmp_path.glob("p-*"))
    proc = run_cli("ingest", "robomimic", str(built["files"][0]), "--store", str(built["manifest"]))
    assert_one_line_error(proc, "ReadOnlyStoreError", "does not take new episodes")


def _copy_collection(built: dict, tmp_path: Path) -> Path:
    import shutil

    d = tmp_path / "c"
    shutil.copytree(built["dir"] / "shards", d / "shards")
    manifest = d / "c.json"
    write_manifest(manifest, [d / "shards" / f"part-{i}.zarr" for i in range(N_SHARDS)])
    return manifest


def test_scores_and_trims_through_a_collection(built: dict, tmp_path: Path) -> None:
    """score and trim on a manifest give every episode the value the same command gives it on
    the single store (the columns are written into each shard)."""
    import shutil

    from ldp_data.scores import score_store

    manifest = _copy_collection(built, tmp_path)
    single = tmp_path / "single.zarr"
    shutil.copytree(built["single"], single)
    got = []
    for path in (manifest, single):
        with Store.open(path, mode="a", command="score") as st:
            res = score_store(st, "smoothness")
            assert res.scored == st.n_episodes
        with Store.open(path) as st:
            got.append({r.content_hash: r.scores for r in st.episodes()})
    assert got[0] == got[1] and all("score.smoothness" in s for s in got[0].values())
    with Store.open(manifest) as coll:
        assert len(coll.episodes("score.smoothness < q25")) == len(Store.open(single).episodes("score.smoothness < q25"))
        assert coll.column_info("score.smoothness")["method"] == "smoothness"
    proc = run_cli("trim", str(manifest), "--idle", "--json", check=True)
    assert json.loads(proc.stdout)["matched"] == len(got[0])


def test_derived_stream_written_into_every_shard(built: dict, tmp_path: Path) -> None:
    """What train does with latents: blocks by collection step land in the shards holding the
    steps; a derived stream only some shards hold is left out of the collection, with a warning."""
    from ldp_data.store.collection import CollectionWarning

    manifest = _copy_collection(built, tmp_path)
    with Store.open(manifest, mode="a", command="encode") as coll:
        blocks = [(r.start, np.full((r.length, 2), r.id, np.float32)) for r in coll.episodes()]
        with coll.operation("train: encode latents", {}):
            coll.write_derived_stream("latent/test", [2], "float32", {"vae_checkpoint": "abc"}, iter(blocks))
    with Store.open(manifest) as coll:
        assert coll.stream_specs["latent/test"].derived_from == {"vae_checkpoint": "abc"}
        for r in coll.episodes():
            assert (coll.read_episode(r.id, ["latent/test"])["latent/test"] == r.id).all()
    shard0 = tmp_path / "c" / "shards" / "part-0.zarr"
    with Store.open(shard0, mode="a") as st, st.operation("other vae"):
        st.write_derived_stream("latent/test", [2], "float32", {"vae_checkpoint": "other"}, iter(()))
    with pytest.warns(CollectionWarning, match="latent/test.*different producers"):
        coll = Collection.open(manifest)
    assert "latent/test" not in coll.stream_specs and coll.describe()["dropped_streams"] == ["latent/test"]


KILL_CHILD = """
import os, signal, sys
from ldp_data.store.merge import merge
seen = []
def on_episode():
    seen.append(1)
    if len(seen) == 4:  # four episodes committed into the hidden build: die without cleaning up
        os.kill(os.getpid(), signal.SIGKILL)
merge([sys.argv[1]], sys.argv[2], on_episode=on_episode)
"""


def test_merge_killed_mid_way_leaves_no_store(built: dict, tmp_path: Path) -> None:
    """SIGKILL half-way through a merge into a new store: nothing at OUT; the rerun merges all and
    removes the killed merge's hidden build."""
    out = tmp_path / "merged.zarr"
    proc = subprocess.run([sys.executable, "-c", KILL_CHILD, str(built["manifest"]), str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == -9, proc.stderr
    assert not out.exists()
    left = [p for p in tmp_path.iterdir() if p.name.startswith(".merged.zarr.")]
    assert len(left) == 1  # the half-built store, hidden
    res = merge([built["manifest"]], out)
    assert len(res.added) == Store.open(built["single"]).n_episodes
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".merged.zarr.")]
    _compare_to_single(out, built["single"])
