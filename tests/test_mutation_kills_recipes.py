"""Recipe loading and resolving: behaviour the mutation run (docs/results/mutation-testing.md)
found unchecked in ``ldp_data/recipes.py``. Each test names the mutants it kills."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.recipes import Recipe, resolve
from ldp_data.store import Store

from .test_samplers import recipe, store  # noqa: F401  (the 20-episode store with a 'paper' split)


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_extends_merges_bases_in_order_and_overrides_win(tmp_path: Path) -> None:
    """Kills mutants of ``_load_raw`` / ``_deep_merge`` that drop a base, merge in the wrong order,
    replace a nested mapping instead of merging it, or keep ``extends`` in the result; and of
    ``_set_dotted`` that set the wrong key or level."""
    _write(tmp_path / "a.yaml", {"name": "a", "store": "s.zarr", "train": {"steps": 10, "lr": 0.5},
                                 "eval": {"episodes": 3}})
    _write(tmp_path / "b.yaml", {"train": {"steps": 20}, "task": "lift"})
    child = _write(tmp_path / "c.yaml", {"extends": ["a.yaml", "b.yaml"], "name": "c", "train": {"batch_size": 7}})
    r = Recipe.load(child, {"train.lr": 0.25, "eval.seed": 9})
    assert r.name == "c" and r.task == "lift"
    assert (r.train.steps, r.train.batch_size, r.train.lr) == (20, 7, 0.25)  # b over a, child over both
    assert (r.eval.episodes, r.eval.seed) == (3, 9)
    # a single base as a string
    one = _write(tmp_path / "d.yaml", {"extends": "a.yaml", "name": "d"})
    assert Recipe.load(one).train.steps == 10 and Recipe.load(one).name == "d"


def test_extends_cycle_is_an_error_naming_the_chain(tmp_path: Path) -> None:
    """Kills the mutant that drops the cycle check (it would recurse until RecursionError) and
    those that lose the file name from the message."""
    _write(tmp_path / "x.yaml", {"extends": "y.yaml", "name": "x", "store": "s"})
    _write(tmp_path / "y.yaml", {"extends": "x.yaml"})
    with pytest.raises(ConfigError, match=r"x\.yaml: extends itself through .*x\.yaml -> .*y\.yaml"):
        Recipe.load(tmp_path / "x.yaml")


def test_override_through_a_scalar_is_an_error(tmp_path: Path) -> None:
    """Kills mutants of ``_set_dotted``'s mapping check (a TypeError traceback instead)."""
    p = _write(tmp_path / "r.yaml", {"name": "r", "store": "s", "task": "lift"})
    with pytest.raises(ConfigError, match="override task.x: 'task' is not a mapping"):
        Recipe.load(p, {"task.x": 1})


def test_store_path_is_relative_to_the_recipe_file(tmp_path: Path) -> None:
    """Kills mutants of ``Recipe.load``'s store resolution: a relative store that exists beside the
    recipe becomes that absolute path; one that does not, or a URL, is left as written."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "s.zarr").mkdir()
    p = _write(tmp_path / "sub" / "r.yaml", {"name": "r", "store": "s.zarr"})
    assert Recipe.load(p).store == str((tmp_path / "sub" / "s.zarr").resolve())
    assert Recipe.load(p, {"store": "missing.zarr"}).store == "missing.zarr"
    assert Recipe.load(p, {"store": "s3://bucket/s.zarr"}).store == "s3://bucket/s.zarr"
    assert Recipe.load(p, {"store": "/abs/s.zarr"}).store == "/abs/s.zarr"


def test_resolved_counts_are_per_role(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants of ``ResolvedData.counts`` (a wrong key or list)."""
    r = resolve(recipe(store_path), store)
    assert r.counts() == {"vae": len(r.vae), "planner": len(r.planner), "idm_optimal": len(r.idm_optimal),
                          "idm_suboptimal": len(r.idm_suboptimal), "val": len(r.val)}
    assert r.counts() == {"vae": 16, "planner": 8, "idm_optimal": 4, "idm_suboptimal": 8, "val": 2}


def test_state_space_recipe_has_no_vae_and_needs_proprio(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants of ``resolve``'s state-space branch (image_key null): no VAE episodes, the
    planner still checked, and no proprio keys is an error."""
    r = resolve(recipe(store_path, data={"image_key": None, "proprio_keys": ["obs/pos"]}), store)
    assert r.vae == [] and len(r.planner) == 8
    with pytest.raises(ConfigError, match="state-space recipe .* needs proprio_keys"):
        resolve(recipe(store_path, data={"image_key": None, "proprio_keys": []}), store)


def test_stream_kind_errors(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants that drop the image / low-dim kind checks of ``resolve``."""
    with pytest.raises(ConfigError, match="'obs/pos' is not an image stream"):
        resolve(recipe(store_path, data={"image_key": "obs/pos", "proprio_keys": ["obs/pos"], "image_size": 8}), store)
    with pytest.raises(ConfigError, match="'obs/agentview_image' is an image stream, not a low-dim one"):
        resolve(recipe(store_path, data={"image_key": "obs/agentview_image",
                                         "proprio_keys": ["obs/agentview_image"], "image_size": 8}), store)
    with pytest.raises(ConfigError, match="it has obs/agentview_image"):
        resolve(recipe(store_path, data={"image_key": "obs/none", "proprio_keys": ["obs/pos"], "image_size": 8}),
                store)


def test_idm_fraction_bounds(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants of the optimal_fraction checks: 1.0 needs no suboptimal episodes, 0.0 needs no
    optimal ones, and a fraction > 0 without optimal episodes is an error."""
    r = resolve(recipe(store_path, idm={"parts": ["expert"], "optimal_fraction": 1.0}), store)
    assert r.idm_suboptimal == [] and len(r.idm_optimal) == 4
    r = resolve(recipe(store_path, idm={"parts": ["suboptimal"], "optimal_fraction": 0.0}), store)
    assert r.idm_optimal == [] and len(r.idm_suboptimal) == 8
    with pytest.raises(ConfigError, match="optimal_fraction 0.5 but the selection has no optimal"):
        resolve(recipe(store_path, idm={"parts": ["suboptimal"], "optimal_fraction": 0.5}), store)


def test_default_parts_leave_out_validation_and_unsplit_episodes(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants of ``_select``'s default (parts null): every part of the split but the
    validation parts, and no episode outside the split; without a split, every match."""
    r = resolve(recipe(store_path), store)
    split = {rec.id: rec.splits.get("paper") for rec in store.episodes()}
    assert set(r.vae) == {i for i, p in split.items() if p is not None and p != "val"}
    r2 = resolve(recipe(store_path, val_parts=["val", "suboptimal"]), store)
    assert {split[i] for i in r2.vae} == {"expert", "action_free"}
    assert {split[i] for i in r2.val} == {"val", "suboptimal"}
    nosplit = resolve(recipe(store_path, split=None, planner={}, idm={}), store)
    assert nosplit.val == [] and len(nosplit.vae) == store.n_episodes
    assert sorted(nosplit.planner) == [rec.id for rec in store.episodes() if rec.optimal]


def test_bad_where_names_the_recipe_field(store: Store, store_path: Path) -> None:  # noqa: F811
    """Kills mutants that lose the field name from a bad query's error."""
    with pytest.raises(ConfigError, match=r"recipe t: idm\.where: "):
        resolve(recipe(store_path, idm={"where": "nosuchfield=1", "parts": ["expert", "suboptimal"]}), store)


def test_store_without_actions_cannot_train_the_idm(tmp_path: Path) -> None:
    """Kills the mutant that drops the 'no action stream' check."""
    path = tmp_path / "noact.zarr"
    with Store.create(path) as st, st.operation("test"):
        for i in range(2):
            st.append_episode(Episode(streams={"obs/pos": np.zeros((10, 3), np.float32)}, source_kind="test",
                                      source_uri="t", source_key=f"e{i}", optimal=True))
    r = Recipe.model_validate({"name": "n", "store": str(path), "data": {"image_key": None, "proprio_keys": ["obs/pos"]}})
    with Store.open(path) as st, pytest.raises(ConfigError, match="no action stream"):
        resolve(r, st)


def test_dp_recipe_accepts_episodes_shorter_than_the_window(store: Store, store_path: Path) -> None:  # noqa: F811
    """The window check applies to LDP only; kills mutants of its ``method`` condition."""
    r = resolve(recipe(store_path, method="dp", horizons={"window": 25, "action": 4}), store)
    assert len(r.planner) == 8


def test_window_may_equal_the_longest_planner_episode(tmp_path: Path) -> None:
    """An episode exactly one window long is enough (``longest < window`` is the error); kills the
    ``<=`` mutant of that check. Also pins the suboptimal-IDM message's wording (its case mutants)."""
    path = tmp_path / "w.zarr"
    with Store.create(path) as st, st.operation("test"):
        for i, (n, opt) in enumerate(((9, True), (5, True), (6, False))):
            st.append_episode(Episode(streams={"obs/pos": np.zeros((n, 2), np.float32),
                                               "action": np.zeros((n, 2), np.float32)},
                                      source_kind="test", source_uri="t", source_key=f"e{i}", optimal=opt))
    base = {"name": "w", "store": str(path), "data": {"image_key": None, "proprio_keys": ["obs/pos"]},
            "horizons": {"window": 9, "action": 4}}
    with Store.open(path) as st:
        assert resolve(Recipe.model_validate(base), st).planner == [0, 1]
        with pytest.raises(ConfigError, match="window: 13 is longer than every planner episode"):
            resolve(Recipe.model_validate({**base, "horizons": {"window": 13, "action": 4}}), st)
        with pytest.raises(ConfigError, match=r"the IDM selection has no suboptimal episodes with actions \(use 1\.0"):
            resolve(Recipe.model_validate({**base, "idm": {"where": "optimal=true"}}), st)


def test_empty_or_bad_selection_errors_name_their_role(store: Store, store_path: Path) -> None:  # noqa: F811
    """An empty VAE selection, an empty state-space planner selection, and a bad vae / planner
    query each fail with a message naming the field (kills ``resolve``'s role-label mutants,
    which turn these into an AttributeError or a wrong field name)."""
    with pytest.raises(ConfigError, match=r"recipe t: vae: the selection is empty \(where 'tag:nothing'"):
        resolve(recipe(store_path, vae={"where": "tag:nothing"}), store)
    with pytest.raises(ConfigError, match=r"recipe t: planner: the selection is empty"):
        resolve(recipe(store_path, data={"image_key": None, "proprio_keys": ["obs/pos"]},
                       planner={"where": "tag:nothing"}), store)
    with pytest.raises(ConfigError, match=r"recipe t: vae\.where: "):
        resolve(recipe(store_path, vae={"where": "nosuchfield=1"}), store)
    with pytest.raises(ConfigError, match=r"recipe t: planner\.where: "):
        resolve(recipe(store_path, planner={"where": "nosuchfield=1"}), store)


def test_override_creates_a_missing_section(tmp_path: Path) -> None:
    """``--set model.size=paper`` on a recipe without a ``model`` section creates it (kills
    ``_set_dotted_10``: ``setdefault(k)`` without the ``{}`` default, which reports 'not a mapping')."""
    p = _write(tmp_path / "r.yaml", {"name": "r", "store": "s"})
    assert Recipe.load(p, {"model.size": "paper", "eval.episodes": 7}).model.size == "paper"
