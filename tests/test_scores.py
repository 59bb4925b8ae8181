"""Episode scores (``ldp-data score``), score queries, the study hook and ``trim --idle``, on
small synthetic reaching stores generated per test (ldp_data.testing.reach)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from ldp_data.curation import LabelChange, label
from ldp_data.errors import ConfigError, QueryError
from ldp_data.scores import ScoreOptions, label_optimal_from_score, score_store, select
from ldp_data.scores.trim import trim_idle
from ldp_data.store import Store
from ldp_data.testing.reach import reach_episode, write_reach_store

from .helpers import assert_one_line_error, run_cli

NOISE = [{"noise": x} for x in (0.0, 0.2, 0.5, 1.0)]


def _levels(st: Store) -> np.ndarray:
    return np.array([int(next(t for t in r.tags if t.startswith("level:"))[6:]) for r in st.episodes()])


@pytest.fixture
def noisy(tmp_path: Path) -> Path:
    return write_reach_store(tmp_path / "noise.zarr", NOISE, 6)


def test_smoothness_and_mi_fall_with_action_noise(noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        res = score_store(st, "smoothness")
        assert res.scored == 24 and not res.unscorable
        score_store(st, "mi", options=ScoreOptions(state_keys=("obs/goal_rel",)))
        lv = _levels(st)
        recs = st.episodes()
        for col, bound in (("score.smoothness.jerk", -0.9), ("score.mi", -0.5)):
            v = np.array([r.scores[col] for r in recs])
            assert spearmanr(v, lv).statistic < bound, col
            assert v[lv == 0].mean() > v[lv == 3].mean(), col
        sparc = np.array([r.scores["score.smoothness"] for r in recs])
        assert (sparc <= 0).all() and sparc[lv == 0].mean() > sparc[lv == 3].mean()


def test_idle_head_tail_exact_and_trim_is_a_reversible_view(tmp_path: Path) -> None:
    path = tmp_path / "idle.zarr"
    with Store.create(path) as st, st.operation("t", {}):
        for i, (h, t) in enumerate([(0, 0), (7, 0), (0, 5), (12, 9)]):
            st.append_episode(reach_episode(i, head=h, tail=t, pauses=1 if i == 3 else 0))
    with Store.open(path, mode="a") as st:
        score_store(st, "idle")
        recs = st.episodes()
        assert [r.scores["score.idle.head"] for r in recs] == [0, 7, 0, 12]
        # the controller slows down as it arrives: the still tail is the steps added, plus at most
        # the last, slowest step of the reach
        tails = [r.scores["score.idle.tail"] for r in recs]
        assert tails[0] <= 1 and tails[1] <= 1 and tails[2] in (5, 6) and tails[3] in (9, 10)
        assert recs[3].scores["score.idle"] < recs[0].scores["score.idle"]
        raw = {r.id: st.read_episode(r.id) for r in recs}
        lengths = [r.length for r in recs]

        res = trim_idle(st)
        assert res.changed and res.steps_before == 0
        t = st.episode(3)
        head, tail = t.trim_head, t.trim_tail
        assert head == 12 and t.length == lengths[3] - head - tail and not t.terminal_obs
        view = st.read_episode(3)
        np.testing.assert_array_equal(view["obs/robot0_eef_pos"], raw[3]["obs/robot0_eef_pos"][head : lengths[3] - tail])
        e0 = st.episode(0)
        assert e0.terminal_obs == (e0.trim_tail == 0) and e0.length == lengths[0] - e0.trim_tail
        assert trim_idle(st).changed == []  # measured on the whole episode: idempotent
        st.append_episode(reach_episode(9, head=4))  # appended in the same session
        assert trim_idle(st, "id=4").changed == [4] and st.episode(4).trim_head == 4
    with Store.open(path, mode="a") as st:  # persisted
        assert st.episode(3).trim_head == 12
        assert st.provenance()[-1].command == "trim"
        assert trim_idle(st, undo=True).changed
        assert [r.length for r in st.episodes()][:4] == lengths
        np.testing.assert_array_equal(st.read_episode(3)["action"], raw[3]["action"])
        assert "trim.head" not in st.table.extra  # nothing trimmed: the columns are gone


def test_score_columns_persist_replace_and_query(noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        score_store(st, "smoothness")
    with Store.open(noisy) as st:
        assert st.score_names == ["score.smoothness", "score.smoothness.jerk"]
        info = st.column_info("score.smoothness")
        assert info["method"] == "smoothness" and info["higher_is_better"] is True
        assert st.provenance()[info["provenance"]].command == "score"
        low = st.episodes("score.smoothness.jerk < q25")
        assert len(low) == 6
        v = sorted(r.scores["score.smoothness.jerk"] for r in st.episodes())
        assert {r.id for r in low} == {r.id for r in st.episodes() if r.scores["score.smoothness.jerk"] < v[6]}
        assert len(st.episodes("score.smoothness.jerk >= q25 and tag:level:0")) == 6
        assert len(st.episodes("not score.smoothness.jerk < q25")) == 18
        assert st.episodes("score.smoothness=none") == []
        with pytest.raises(QueryError, match="no score 'score.mi'"):
            st.episodes("score.mi < 0.2")
        with pytest.raises(QueryError, match="needs a number"):
            st.episodes("score.smoothness < low")
    with Store.open(noisy, mode="a") as st:  # recomputing on a subset replaces the column
        score_store(st, "smoothness", "tag:level:0")
        assert len(st.episodes("score.smoothness=none")) == 18
        res = label(st, "score.smoothness != none", LabelChange(optimal=False))
        assert res.changed == 6
        st.append_episode(reach_episode(99, noise=0.3))  # appended after scoring: unscored
        assert "score.smoothness" not in st.episode(24).scores
    with Store.open(noisy) as st:
        assert len(st.episodes("score.smoothness=none")) == 19
        assert len([p for p in st.provenance() if p.command == "score"]) == 2
    with Store.open(noisy, mode="a") as st:  # a rolled-back episode takes its score with it
        snap = st.snapshot()
        st.append_episode(reach_episode(100, noise=0.3))
        score_store(st, "smoothness")
        assert "score.smoothness" in st.episode(25).scores
        st.rollback(snap)
        st.append_episode(reach_episode(101, noise=0.6))
        assert "score.smoothness" not in st.episode(25).scores


def test_half_written_column_reads_as_absent(noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        score_store(st, "idle")
        st._root["meta/episodes/score.idle"].attrs.update({"writing": True})  # as if killed mid-write
    with Store.open(noisy) as st:
        assert "score.idle" not in st.score_names and "score.idle.head" in st.score_names
        assert all("score.idle" not in r.scores for r in st.episodes())


@pytest.mark.slow
def test_success_classifier_cross_validates_and_scores_unknown(tmp_path: Path) -> None:
    path = tmp_path / "cls.zarr"
    with Store.create(path) as st, st.operation("t", {}):
        for i in range(24):  # successes reach to +x, failures to -x; the last 4 have no success flag
            ok = i % 2 == 0
            st.append_episode(reach_episode(i, success=ok if i < 20 else None, target_side=1.0 if ok else -1.0,
                                            length=20))
    with Store.open(path, mode="a") as st:
        res = score_store(st, "success-classifier", options=ScoreOptions(folds=4, epochs=40))
        assert res.stats["cv_accuracy"] >= 0.8 and res.stats["unknown_success_scored"] == 4
        recs = st.episodes()
        assert [r.scores["score.success-classifier.cv"] for r in recs] == [1.0] * 20 + [0.0] * 4
        unknown = [r.scores["score.success-classifier"] for r in recs[20:]]
        assert unknown[0] > 0.5 > unknown[1]  # ids 20 (+x) and 21 (-x)
        with pytest.raises(QueryError, match="both kinds"):
            score_store(st, "success-classifier", "success=true")


def test_study_hook_select(noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        score_store(st, "smoothness")
        v = {r.id: r.scores["score.smoothness.jerk"] for r in st.episodes()}
        best = sorted(v, key=lambda i: -v[i])
        assert select(st, "smoothness.jerk", "top-half") == sorted(best[:12])
        assert select(st, "score.smoothness.jerk", "top:3") == sorted(best[:3])
        assert select(st, "smoothness.jerk", "bottom:25%") == sorted(best[-6:])
        assert select(st, "smoothness.jerk", ">= q50") == sorted(best[:12])
        assert select(st, "smoothness.jerk", "top-half", where="tag:level:3") == sorted(
            [i for i in best if i >= 18][:3])
        with pytest.raises(QueryError, match="no score"):
            select(st, "mi", "top-half")
        with pytest.raises(ConfigError, match="score rule"):
            select(st, "smoothness", "best")
        out = label_optimal_from_score(st, "smoothness.jerk", "top-half")
        assert out["optimal"] == sorted(best[:12]) and out["changed"] == 12  # all were optimal
        assert [r.id for r in st.episodes("optimal=true")] == sorted(best[:12])
        assert st.provenance()[-1].command == "label"  # the first label changed nothing: no record


def test_mi_needs_actions(tmp_path: Path, noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        label(st, None, LabelChange(strip_actions=True))
        with pytest.raises(QueryError, match="needs actions"):
            score_store(st, "mi")
        assert score_store(st, "smoothness").scored == 24  # motion scores need no actions


@pytest.mark.slow
def test_score_cli_json_and_one_line_errors(noisy: Path, tmp_path: Path) -> None:
    out = run_cli("score", str(noisy), "--method", "idle", "--json", check=True)
    d = json.loads(out.stdout)
    assert d["scored"] == 24 and d["columns"][0] == "score.idle"
    assert_one_line_error(run_cli("score", str(noisy), "--method", "quality"), "unknown score method 'quality'")
    assert_one_line_error(run_cli("inspect", str(noisy), "--where", "score.mi < q25"), "no score 'score.mi'")
    bare = tmp_path / "bare.zarr"
    with Store.create(bare) as st, st.operation("t", {}):
        ep = reach_episode(0)
        del ep.streams["action"]
        st.append_episode(ep)
    assert_one_line_error(run_cli("score", str(bare), "--method", "mi"), "needs actions")
    assert_one_line_error(run_cli("trim", str(noisy)), "exactly one of --idle or --undo")
    dry = json.loads(run_cli("trim", str(noisy), "--idle", "--dry-run", "--json", check=True).stdout)
    assert dry["dry_run"] and dry["matched"] == 24


def test_scores_in_inspect_and_report(noisy: Path, tmp_path: Path) -> None:
    from ldp_data.inspect import summarize
    from ldp_data.report import build_report

    with Store.open(noisy, mode="a") as st:
        score_store(st, "smoothness")
        trim_idle(st, "tag:level:0")
        s = summarize(st)
    sm = s["scores"]["score.smoothness"]
    assert sm["scored"] == 24 and sm["method"] == "smoothness" and sm["min"] <= sm["median"] <= sm["max"]
    assert set(sm["median_by_role"]) == {"expert"}
    res = build_report(noisy, tmp_path / "rep")
    sc = res.numbers["sides"][0]["scores"]
    assert list(sc) == ["score.smoothness"]
    low = sc["score.smoothness"]["lowest"]
    assert len(low) == 5 and low == sorted(low, key=lambda x: x["value"])
    with Store.open(noisy) as st:
        assert low[0]["value"] == min(r.scores["score.smoothness"] for r in st.episodes())
    assert (tmp_path / "rep" / "scores.png").exists()
    assert "6. Scores" in res.html.read_text()


def test_mi_on_a_latent_stream(noisy: Path) -> None:
    with Store.open(noisy, mode="a") as st:
        with pytest.raises(ConfigError, match="no latent streams"):
            score_store(st, "mi", options=ScoreOptions(embedding="latent"))
        blocks = [(r.start, st.read_episode(r.id, streams=["obs/goal_rel"])["obs/goal_rel"]) for r in st.episodes()]
        st.write_derived_stream("latent/test", [3], "float32", {"test": "goal_rel copy"}, blocks)
        res = score_store(st, "mi", options=ScoreOptions(embedding="latent"))
        assert res.stats["state_keys"] == ["latent/test"] and res.scored == 24
        v = np.array([r.scores["score.mi"] for r in st.episodes()])
        assert spearmanr(v, _levels(st)).statistic < -0.5
