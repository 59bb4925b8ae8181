"""A recipe's IDM optimal set derived from a score (``idm.optimal_from``), the study hook of the
scores: chosen by the rule within the IDM's selection, flags ignored, unscored episodes refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.curation import split_paper
from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.recipes import Recipe, resolve
from ldp_data.samplers import ObsLayout, TransitionSampler, compute_stats
from ldp_data.store import Store


def _episode(eid: int, optimal: bool) -> Episode:
    n = 10
    t = np.arange(n, dtype=np.float32)
    pos = np.stack([np.full(n, eid, np.float32), t], axis=1)
    action = pos[:, :1].repeat(2, axis=1) / 100.0
    action[-1] = np.nan
    return Episode(streams={"obs/pos": pos, "action": action}, source_kind="test", source_uri="t",
                   source_key=f"ep{eid}", optimal=optimal, terminal_obs=True)


@pytest.fixture
def scored(tmp_path: Path) -> Path:
    """ids 0-3 optimal, 4-11 failures, split 2 expert / 8 suboptimal / 2 val; score.q = a known
    ranking in which the best four are the failures 8-11, and the experts rank in the middle."""
    path = tmp_path / "s.zarr"
    with Store.create(path) as st, st.operation("test"):
        for i in range(12):
            st.append_episode(_episode(i, optimal=i < 4))
        split_paper(st, "paper", expert=2, action_free=0, suboptimal=8, val=2, seed=0, pick="first")
        q = np.array([5.0, 4.0, 9.0, 9.5, 0.0, 1.0, 2.0, 3.0, 10.0, 11.0, 12.0, 13.0])
        st.write_columns({"score.q": q}, {"score.q": {"method": "q", "higher_is_better": True}})
    return path


def _recipe(path: Path, **idm: object) -> Recipe:
    return Recipe.model_validate({"name": "t", "store": str(path), "split": "paper",
                                  "data": {"image_key": None, "proprio_keys": ["obs/pos"]},
                                  "idm": {"parts": ["expert", "suboptimal"], **idm}})


def test_optimal_half_comes_from_the_score_not_the_flags(scored: Path) -> None:
    with Store.open(scored) as st:
        by_flag = resolve(_recipe(scored), st)
        by_score = resolve(_recipe(scored, optimal_from={"score": "score.q", "rule": "top-half"}), st)
        top3 = resolve(_recipe(scored, optimal_from={"score": "q", "rule": "top:3"}), st)
        low = resolve(_recipe(scored, optimal_from={"score": "q", "rule": "< q25"}), st)
        split = {r.id: r.splits["paper"] for r in st.episodes()}
    pool = sorted(by_flag.idm_optimal + by_flag.idm_suboptimal)
    assert [split[i] for i in by_flag.idm_optimal] == ["expert", "expert"]
    # the same ten episodes either way; only the halves differ
    assert sorted(by_score.idm_optimal + by_score.idm_suboptimal) == pool
    scores = {0: 5.0, 1: 4.0, 2: 9.0, 3: 9.5, 4: 0.0, 5: 1.0, 6: 2.0, 7: 3.0, 8: 10.0, 9: 11.0, 10: 12.0, 11: 13.0}
    ranked = sorted(pool, key=lambda i: -scores[i])
    assert by_score.idm_optimal == sorted(ranked[:5]) and by_score.idm_suboptimal == sorted(ranked[5:])
    assert top3.idm_optimal == sorted(ranked[:3])
    assert set(by_score.idm_optimal).isdisjoint(by_score.idm_suboptimal)
    assert set(low.idm_optimal) == {i for i in pool if scores[i] < np.percentile([scores[j] for j in pool], 25)}


def test_score_labels_reach_the_idm_batches(scored: Path) -> None:
    with Store.open(scored) as st:
        r = resolve(_recipe(scored, optimal_from={"score": "q", "rule": "top:3"}), st)
        layout = ObsLayout(latent_key=None, proprio_keys=["obs/pos"])
        stats = compute_stats(st, layout, r.idm_optimal, r.idm_optimal + r.idm_suboptimal, widen=0.0)
    s = TransitionSampler(str(scored), r.idm_optimal, r.idm_suboptimal, layout, stats, batch_size=20,
                          optimal_fraction=0.5, seed=0)
    b = next(iter(s))
    lo, hi = stats.obs_min, stats.obs_max
    eps = np.rint((b["s"].numpy()[:, 0] + 1) / 2 * (hi[0] - lo[0]) + lo[0]).astype(int)
    opt = b["optimal"].numpy()
    assert int(opt.sum()) == 10
    assert set(eps[opt]) <= set(r.idm_optimal) and set(eps[~opt]) <= set(r.idm_suboptimal)
    assert set(r.idm_optimal) == {9, 10, 11}  # failures by their flag, optimal by the score


def test_bad_score_labels_are_one_line_errors(scored: Path) -> None:
    with Store.open(scored) as st:
        with pytest.raises(ConfigError, match=r"recipe t: idm.optimal_from.score: .*no score 'score.nope'"):
            resolve(_recipe(scored, optimal_from={"score": "nope"}), st)
        with pytest.raises(ConfigError, match=r"recipe t: idm.optimal_from.rule: score rule 'best'"):
            resolve(_recipe(scored, optimal_from={"score": "q", "rule": "best"}), st)
    with Store.open(scored, mode="a") as st:
        q = np.array(st.table.extra["score.q"], dtype=float)
        q[5] = np.nan
        st.write_columns({"score.q": q}, {"score.q": {"method": "q"}})
    with Store.open(scored) as st, pytest.raises(
            ConfigError, match=r"idm.optimal_from: 1 of the IDM's 10 episodes have no score.q \(e.g. episode 5\)"):
        resolve(_recipe(scored, optimal_from={"score": "q"}), st)
