"""label / split behaviour the mutation run (docs/results/mutation-testing.md) found unchecked in
``ldp_data/curation.py``. Each test names the mutants it kills."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.curation import LabelChange, id_ranges, label, split_fractions, split_paper
from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.store import Store


def _ep(i: int, optimal: bool | None, actions: bool = True) -> Episode:
    streams = {"obs/pos": np.full((3, 2), i, dtype=np.float32)}
    if actions:
        streams["action"] = np.full((3, 2), i / 100, dtype=np.float32)
    return Episode(streams=streams, source_kind="test", source_uri="f", source_key=f"e{i}", optimal=optimal)


@pytest.fixture
def small(store_path: Path) -> Store:
    """ids 0-5 optimal with actions, 6-9 failures, 10-11 optimal action-free, 12 unknown."""
    with Store.create(store_path) as st, st.operation("test"):
        for i in range(6):
            st.append_episode(_ep(i, True))
        for i in range(6, 10):
            st.append_episode(_ep(i, False))
        for i in range(10, 12):
            st.append_episode(_ep(i, True, actions=False))
        st.append_episode(_ep(12, None))
    return Store.open(store_path, mode="a")


def test_id_ranges_edges() -> None:
    """Kills mutants of ``id_ranges``'s run detection (off-by-one, a wrong separator, unsorted)."""
    assert id_ranges([3]) == "3"
    assert id_ranges([4, 3]) == "3..4"
    assert id_ranges([1, 3, 5]) == "1,3,5"
    assert id_ranges([9, 0, 1, 2, 3]) == "0..3,9"


def test_label_change_describe_and_emptiness() -> None:
    """Kills mutants of ``LabelChange.is_empty`` / ``describe``: every field that is set shows, an
    explicit None / False counts as a change, nothing unset shows."""
    assert LabelChange().is_empty() and LabelChange().describe() == {}
    for change in (LabelChange(optimal=None), LabelChange(success=False), LabelChange(quality=None),
                   LabelChange(task="x"), LabelChange(add_tags=["a"]), LabelChange(remove_tags=["a"]),
                   LabelChange(strip_actions=False)):
        assert not change.is_empty(), change
    full = LabelChange(optimal=None, success=True, quality="good", task="Lift", add_tags=("a",),
                       remove_tags=("b",), strip_actions=True)
    assert full.describe() == {"optimal": None, "success": True, "quality": "good", "task": "Lift",
                               "add_tags": ["a"], "remove_tags": ["b"], "strip_actions": True}


def test_label_result_and_audit_record(small: Store) -> None:
    """Kills mutants of ``LabelResult.as_dict`` and of the provenance record ``label`` writes."""
    res = label(small, "id in 0..2", LabelChange(quality="good", strip_actions=True))
    assert res.as_dict() == {"matched": 3, "changed": 3, "dry_run": False,
                             "change": {"quality": "good", "strip_actions": True}, "ids": "0..2",
                             "skipped_no_actions": ""}
    rec = small.provenance()[-1]
    assert rec.command == "label" and rec.args == {"query": "id in 0..2", "quality": "good", "strip_actions": True}
    assert rec.summary["matched"] == 3 and rec.summary["changed"] == 3 and rec.summary["ids"] == "0..2"
    res = label(small, "id in 9..11", LabelChange(strip_actions=True))
    assert res.matched == 3 and res.changed == 1 and res.ids == [9] and res.skipped_no_actions == [10, 11]
    assert res.as_dict()["skipped_no_actions"] == "10..11"


def test_label_none_values_and_unknown_optimal(small: Store) -> None:
    """Kills mutants of ``put``'s None test: optimal True -> None is a change (None == False is not
    the same), quality None and "" are the same, and success / task land in their own columns."""
    res = label(small, "id=0", LabelChange(optimal=None))
    assert res.changed == 1 and small.episode(0).optimal is None
    assert label(small, "id=0", LabelChange(optimal=None)).changed == 0
    res = label(small, "id=6", LabelChange(optimal=None))  # False -> None
    assert res.changed == 1 and small.episode(6).optimal is None
    assert label(small, "id=1", LabelChange(quality=None)).changed == 0  # no quality is ""
    label(small, "id=1", LabelChange(success=True, task="Lift"))
    rec = small.episode(1)
    assert rec.success is True and rec.task == "Lift" and rec.optimal is True
    label(small, "id=1", LabelChange(quality="ok"))
    label(small, "id=1", LabelChange(quality=None))
    assert small.episode(1).quality in (None, "")
    assert small.episode(2).success is None and small.episode(2).task != "Lift"


def test_tags_add_and_remove_in_one_change(small: Store) -> None:
    """Kills mutants of the tag set arithmetic (union / difference swapped) and of sorting."""
    label(small, "id in 0..1", LabelChange(add_tags=["z", "a"]))
    assert small.episode(0).tags == ["a", "z"]
    res = label(small, "id in 0..1", LabelChange(add_tags=["m"], remove_tags=["z"]))
    assert res.changed == 2 and small.episode(1).tags == ["a", "m"]
    assert label(small, "id in 0..1", LabelChange(remove_tags=["absent"])).changed == 0


def test_restoring_actions_on_a_source_action_free_episode_is_not_a_change(small: Store) -> None:
    """Kills mutants of the strip / restore rule: restoring (False) on an episode that never had
    actions changes nothing and is not reported as skipped."""
    res = label(small, "id in 10..11", LabelChange(strip_actions=False))
    assert res.changed == 0 and res.skipped_no_actions == []
    label(small, "id=3", LabelChange(strip_actions=True))
    assert small.episode(3).actions_stripped and not small.episode(3).has_actions
    res = label(small, "id=3", LabelChange(strip_actions=True))  # stripped already: still has a source
    assert res.changed == 0 and res.skipped_no_actions == []


def test_split_fraction_bounds_and_test_part(small: Store) -> None:
    """Kills mutants of ``split_fractions``'s checks and its test part: val + test must stay < 1,
    an unknown stratify field is an error, and test episodes are drawn per stratum."""
    for val, test in ((1.0, 0.0), (0.5, 0.5), (-0.1, 0.0), (0.0, 1.0)):
        with pytest.raises(ConfigError, match="split fractions"):
            split_fractions(small, "s", val=val, test=test)
    with pytest.raises(ConfigError, match="--stratify: unknown field 'colour'"):
        split_fractions(small, "s", val=0.2, stratify=["colour"])
    res = split_fractions(small, "s", val=0.25, test=0.5, seed=1, stratify=["optimal"])
    # strata: optimal True (8: 2 val, 4 test, 2 train), False (4: 1, 2, 1), None (1: 0, 0 -- under two, 1 train)
    assert res.strata == {"optimal=False": {"val": 1, "test": 2, "train": 1},
                          "optimal=None": {"train": 1},
                          "optimal=True": {"val": 2, "test": 4, "train": 2}}
    assert res.counts() == {"test": 6, "train": 4, "val": 3}
    assert {r.id for r in small.episodes("split:s=test")} == set(res.parts["test"])


def test_every_stratum_of_two_gets_a_val_episode(small: Store) -> None:
    """Kills mutants of the 'two or more episodes -> at least one in val' rule."""
    res = split_fractions(small, "s", val=0.1, seed=0, query="id in [6, 7, 12]", stratify=["optimal"])
    assert res.strata["optimal=False"] == {"val": 1, "train": 1}  # round(0.1 * 2) = 0, raised to 1
    assert res.strata["optimal=None"] == {"train": 1}  # one episode: never raised
    none = split_fractions(small, "t", val=0.0, seed=0, query="id in 6..7", stratify=["optimal"], dry_run=True)
    assert none.counts() == {"train": 2}  # val 0: nothing raised


def test_split_record_and_result_dict(small: Store) -> None:
    """Kills mutants of ``SplitResult.as_dict`` and of the arguments ``split_fractions`` records."""
    res = split_fractions(small, "s", val=0.5, seed=2, query="id in 0..3", stratify=["optimal"])
    d = res.as_dict()
    assert d["name"] == "s" and d["dry_run"] is False and d["counts"] == res.counts()
    assert d["ids"] == {p: id_ranges(v) for p, v in res.parts.items()} and d["strata"] == res.strata
    rec = small.provenance()[-1]
    assert rec.command == "split"
    assert rec.args == {"name": "s", "val": 0.5, "test": 0.0, "seed": 2, "query": "id in 0..3", "stratify": ["optimal"]}
    assert rec.summary["counts"] == {"train": 2, "val": 2}
    # the rest of the store carries no part of this split
    assert {r.id for r in small.episodes("split:s")} == {0, 1, 2, 3}


def test_split_names_are_checked(small: Store) -> None:
    """Kills mutants of ``_check_name`` (each forbidden character, the empty name)."""
    for bad in ("", "a b", "a=b", "a:b", "a,b"):
        with pytest.raises(ConfigError, match="must be non-empty without spaces"):
            split_paper(small, bad, expert=1)
    split_paper(small, "ok-name_1", expert=1, dry_run=True)


def test_paper_split_first_pick_and_argument_checks(small: Store) -> None:
    """Kills mutants of ``split_paper``'s ``pick='first'`` order (experts, then val, action-free,
    suboptimal by lowest id), of its pick / negative-count checks, and of what it records."""
    res = split_paper(small, "p", expert=2, action_free=3, suboptimal=2, val=1, pick="first")
    assert res.parts == {"expert": [0, 1], "val": [2], "action_free": [3, 4, 5], "suboptimal": [6, 7]}
    rec = small.provenance()[-1]
    assert rec.args == {"name": "p", "protocol": "paper", "expert": 2, "action_free": 3, "suboptimal": 2,
                        "val": 1, "seed": 0, "pick": "first", "query": ""}
    with pytest.raises(ConfigError, match="--pick: expected random or first, got 'last'"):
        split_paper(small, "p", expert=1, pick="last")
    for kw, flag in (({"expert": -1}, "--expert"), ({"expert": 0, "action_free": -1}, "--action-free"),
                     ({"expert": 0, "suboptimal": -2}, "--suboptimal"), ({"expert": 0, "val": -1}, "--val")):
        with pytest.raises(ConfigError, match=f"{flag} must be >= 0"):
            split_paper(small, "p", **kw)


def test_paper_split_action_free_pool_includes_source_action_free(small: Store) -> None:
    """Kills mutants that draw the action-free part from optimal episodes *with actions* only, or
    that let it overlap the val part; and the message that counts what remains."""
    res = split_paper(small, "p", expert=3, val=3, action_free=2, pick="first")
    assert res.parts["action_free"] == [10, 11] and res.parts["val"] == [3, 4, 5]
    with pytest.raises(Exception, match="disjoint from the 3 expert and 3 val ones, but only 2 optimal episodes "
                                        r"remain \(8 optimal in all\)"):
        split_paper(small, "p", expert=3, val=3, action_free=3)
    with pytest.raises(Exception, match=r"asked for 5 expert \+ 2 val = 7 optimal episodes with actions, the store has 6"):
        split_paper(small, "p", expert=5, val=2)


def test_rerunning_a_split_removes_episodes_it_no_longer_selects(small: Store) -> None:
    """Kills mutants of ``_write_split``'s replace rule (a part left behind, or other splits lost)."""
    split_paper(small, "keep", expert=1, pick="first")
    split_paper(small, "p", expert=4, pick="first")
    split_paper(small, "p", expert=1, suboptimal=1, pick="first")
    assert {r.id: r.splits.get("p") for r in small.episodes("split:p")} == {0: "expert", 6: "suboptimal"}
    assert small.episode(0).splits == {"keep": "expert", "p": "expert"}
    n = len(small.provenance())
    split_paper(small, "p", expert=1, suboptimal=1, pick="first")  # same split again: a record, no change
    assert len(small.provenance()) == n + 1 and small.episode(6).splits == {"p": "suboptimal"}


def test_split_fractions_default_is_ten_percent_val(small: Store) -> None:
    """Kills the mutant of ``split_fractions``'s default ``val=0.1`` (e.g. 1.1: every call
    without --val would fail), stratified by (optimal, has_actions) by default."""
    res = split_fractions(small, "d", dry_run=True)
    # strata: (True, True) 6 -> round(0.6) = 1; (False, True) 4 -> 0, raised to 1; (True, False) 2 -> raised
    # to 1; (None, True) 1 -> 0
    assert res.counts() == {"train": 10, "val": 3}
    assert set(res.strata) == {"optimal=True,has_actions=True", "optimal=False,has_actions=True",
                               "optimal=True,has_actions=False", "optimal=None,has_actions=True"}
