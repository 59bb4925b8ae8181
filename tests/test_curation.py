"""label, split, queries and inspect on a store with known contents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.curation import LabelChange, id_ranges, label, split_fractions, split_paper
from ldp_data.episode import Episode
from ldp_data.errors import ConfigError, QueryError
from ldp_data.inspect import summarize
from ldp_data.store import Query, Store


def _ep(i: int, optimal: bool | None, actions: bool = True, n: int = 6, tags: tuple[str, ...] = ()) -> Episode:
    rng = np.random.default_rng(i)
    streams = {"obs/agentview_image": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
               "obs/robot0_eef_pos": rng.standard_normal((n, 3)).astype(np.float32)}
    if actions:
        streams["action"] = np.full((n, 2), i / 100, dtype=np.float32)
    return Episode(streams=streams, source_kind="rollout" if optimal is False else "robomimic",
                   source_uri="f.hdf5", source_key=f"data/demo_{i}", optimal=optimal, tags=list(tags),
                   success=None if optimal is None else optimal)


@pytest.fixture
def store(store_path: Path) -> Store:
    """20 expert demos (ids 0-19), 30 failures (20-49), 5 action-free optimal (50-54), 3 unknown (55-57)."""
    with Store.create(store_path) as st, st.operation("test"):
        for i in range(20):
            st.append_episode(_ep(i, True, tags=("better",) if i < 5 else ()))
        for i in range(20, 50):
            st.append_episode(_ep(i, False, n=4 + i % 3))
        for i in range(50, 55):
            st.append_episode(_ep(i, True, actions=False))
        for i in range(55, 58):
            st.append_episode(_ep(i, None))
    return Store.open(store_path, mode="a")


def test_queries(store: Store) -> None:
    def ids(q: str) -> list[int]:
        return [r.id for r in store.episodes(q)]

    assert ids("optimal=true and has_actions=false") == list(range(50, 55))
    assert ids("optimal=unknown") == [55, 56, 57]
    assert ids("tag:better") == list(range(5))
    assert ids("not tag:better and id in 0..7") == [5, 6, 7]
    assert ids("source=rollout and length>5") == [r for r in range(20, 50) if 4 + r % 3 > 5]
    assert ids("id in [3, 9]") == [3, 9]
    assert ids("success!=true and optimal!=unknown") == list(range(20, 50))
    assert len(store.episodes("")) == 58
    for bad in ("optimal=maybe", "colour=red", "length>=x", "id in 3-4", "tag:", "nonsense"):
        with pytest.raises(QueryError):
            Query.parse(bad)


def test_label_dry_run_then_apply_with_audit(store: Store) -> None:
    res = label(store, "id in 20..24", LabelChange(optimal=True, add_tags=["relabelled"]), dry_run=True)
    assert res.matched == 5 and res.changed == 5 and res.dry_run
    assert all(r.optimal is False for r in store.episodes("id in 20..24"))
    res = label(store, "id in 20..24", LabelChange(optimal=True, add_tags=["relabelled"]))
    assert all(r.optimal is True and "relabelled" in r.tags for r in store.episodes("id in 20..24"))
    rec = store.provenance()[-1]
    assert rec.command == "label" and rec.summary["ids"] == "20..24" and rec.args["optimal"] is True
    # re-applying changes nothing and writes no record
    n = len(store.provenance())
    assert label(store, "id in 20..24", LabelChange(optimal=True)).changed == 0
    assert len(store.provenance()) == n
    label(store, "tag:relabelled", LabelChange(remove_tags=["relabelled"], quality="worse"))
    assert store.episodes("tag:relabelled") == [] and len(store.episodes("quality=worse")) == 5
    with pytest.raises(ConfigError):
        label(store, "", LabelChange())


def test_strip_actions_is_reversible(store: Store) -> None:
    before = store.read_episode(3, include_stripped=True)["action"].copy()
    res = label(store, "id in 0..4", LabelChange(strip_actions=True))
    assert res.changed == 5
    assert [r.id for r in store.episodes("has_actions=false and optimal=true")] == [0, 1, 2, 3, 4, *range(50, 55)]
    got = store.read_episode(3)
    assert np.isnan(got["action"]).all() and not got["action_valid"].any()
    # action-free at the source: nothing to strip, reported, not counted as changed
    res = label(store, "id in 50..51", LabelChange(strip_actions=True))
    assert res.changed == 0 and res.skipped_no_actions == [50, 51]
    label(store, "id in 0..4", LabelChange(strip_actions=False))
    np.testing.assert_array_equal(store.read_episode(3)["action"], before)
    assert store.episode(3).has_actions


def test_label_survives_reopen(store: Store, store_path: Path) -> None:
    label(store, "id=7", LabelChange(success=False, task="Lift"))
    store.close()
    rec = Store.open(store_path).episode(7)
    assert rec.success is False and rec.task == "Lift"


def test_fraction_split_is_seeded_stratified_and_reproducible(store: Store) -> None:
    a = split_fractions(store, "default", val=0.2, seed=3)
    ids_a = {p: set(v) for p, v in a.parts.items()}
    assert sum(len(v) for v in ids_a.values()) == 58
    # stratified: each (optimal, has_actions) group has ~20 % in val
    val = store.episodes("split:default=val")
    assert sum(r.optimal is True and r.has_actions for r in val) == 4
    assert sum(r.optimal is False for r in val) == 6
    assert sum(r.optimal is True and not r.has_actions for r in val) == 1
    assert sum(r.optimal is None for r in val) == 1
    b = split_fractions(store, "again", val=0.2, seed=3, dry_run=True)
    assert {p: set(v) for p, v in b.parts.items()} == ids_a
    c = split_fractions(store, "other", val=0.2, seed=4, dry_run=True)
    assert set(c.parts["val"]) != ids_a["val"]
    with pytest.raises(ConfigError):
        split_fractions(store, "bad name", val=0.1)
    with pytest.raises(QueryError, match="selects no episodes"):
        split_fractions(store, "x", val=0.1, query="tag:nothing")


def test_split_rerun_replaces_it(store: Store) -> None:
    split_fractions(store, "s", val=0.5, seed=0, query="id in 0..9")
    split_fractions(store, "s", val=0.5, seed=0, query="id in 10..19")
    assert {r.id for r in store.episodes("split:s")} == set(range(10, 20))


def test_paper_split_counts_disjoint_and_refusals(store: Store) -> None:
    res = split_paper(store, "paper", expert=3, action_free=10, suboptimal=25, val=2, seed=0)
    assert res.counts() == {"expert": 3, "action_free": 10, "suboptimal": 25, "val": 2}
    ex, af, sub = (set(res.parts[p]) for p in ("expert", "action_free", "suboptimal"))
    assert not ex & af and not ex & set(res.parts["val"])
    assert all(store.episode(i).optimal is True and store.episode(i).has_actions for i in ex)
    assert all(store.episode(i).optimal is True for i in af)
    assert all(store.episode(i).optimal is False and store.episode(i).has_actions for i in sub)
    again = split_paper(store, "paper2", expert=3, action_free=10, suboptimal=25, val=2, seed=0, dry_run=True)
    assert again.parts == res.parts
    with pytest.raises(QueryError, match="asked for 30 expert .* the store has 20"):
        split_paper(store, "p", expert=30)
    with pytest.raises(QueryError, match="only 22 optimal episodes remain"):
        split_paper(store, "p", expert=3, action_free=100)
    with pytest.raises(QueryError, match="asked for 500 suboptimal episodes with actions, the store has 30"):
        split_paper(store, "p", expert=3, suboptimal=500)


def test_inspect_numbers(store: Store) -> None:
    label(store, "id in 0..1", LabelChange(strip_actions=True))
    s = summarize(store)
    assert s["episodes"] == 58 and s["frames"] == 20 * 6 + sum(4 + i % 3 for i in range(20, 50)) + 5 * 6 + 3 * 6
    assert s["by_role"]["expert"]["episodes"] == 18 and s["by_role"]["action-free"]["episodes"] == 7
    assert s["by_role"]["suboptimal"]["episodes"] == 30 and s["by_role"]["unknown-with-actions"]["episodes"] == 3
    a = s["actions"]
    # valid, non-stripped rows only: experts 2..19, failures 20..49, unknown 55..57
    assert a["min"][0] == pytest.approx(0.02) and a["max"][0] == pytest.approx(0.57)
    assert a["valid_steps"] == 18 * 6 + sum(4 + i % 3 for i in range(20, 50)) + 18
    assert s["tags"] == {"better": 5} and s["stripped_episodes"] == 2
    names = {x["name"] for x in s["streams"]}
    assert {"obs/agentview_image", "obs/robot0_eef_pos", "action", "action_valid"} <= names
    sub = summarize(store, "source=rollout")
    assert sub["episodes"] == 30 and list(sub["by_role"]) == ["suboptimal"]


def test_id_ranges() -> None:
    assert id_ranges([5, 0, 1, 2, 7, 8]) == "0..2,5,7..8"
    assert id_ranges([]) == ""
