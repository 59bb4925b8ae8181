"""Property-based tests (hypothesis) for the parts with the most edge cases: the query language,
splits, window / transition sampling at episode edges, and the episode table's growth across
the batched row copies and reopenings. Each property is checked against a plain reference."""

from __future__ import annotations

import fnmatch
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ldp_data.curation import LabelChange, label, split_fractions
from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.models import EpisodeRecord
from ldp_data.samplers import ObsLayout, TransitionSampler, WindowSampler, compute_stats
from ldp_data.store import Query, Store

STORE_SETTINGS = settings(max_examples=8, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# -- queries ------------------------------------------------------------------------------------

TAGS = ["a", "b", "ab", "x_train"]
tri = st.sampled_from([True, False, None])

records = st.lists(
    st.builds(
        lambda i, length, optimal, success, has, stripped, term, tags, quality, kind, split: EpisodeRecord(
            id=i, start=0, length=length, source_kind=kind, source_uri=f"file{i % 3}.hdf5", source_key=f"demo_{i}",
            content_hash=f"{i:04x}", task="Lift", optimal=optimal, success=success, has_actions=has and not stripped,
            actions_stripped=stripped, terminal_obs=term, tags=sorted(set(tags)), quality=quality,
            splits={"s": split} if split else {}, streams=[], ingest=0),
        st.just(0), st.integers(1, 12), tri, tri, st.booleans(), st.booleans(), st.booleans(),
        st.lists(st.sampled_from(TAGS), max_size=3), st.sampled_from([None, "good", "bad"]),
        st.sampled_from(["robomimic", "rollout"]), st.sampled_from([None, "train", "val"])),
    max_size=12,
).map(lambda rs: [r.model_copy(update={"id": i, "start": 100 * i}) for i, r in enumerate(rs)])

Clause = tuple[str, Callable[[EpisodeRecord], bool]]


def _num_clause(draw: st.DrawFn) -> Clause:
    fld = draw(st.sampled_from(["id", "length", "start"]))
    kind = draw(st.sampled_from(["op", "range", "list"]))
    if kind == "range":
        lo, hi = sorted(draw(st.lists(st.integers(-1, 12), min_size=2, max_size=2)))
        lo, hi = (100 * lo, 100 * hi) if fld == "start" else (lo, hi)
        return f"{fld} in {lo}..{hi}", lambda r: lo <= getattr(r, fld) <= hi
    if kind == "list":
        vals = draw(st.lists(st.integers(0, 12), max_size=4))
        return f"{fld} in [{','.join(map(str, vals))}]", lambda r: getattr(r, fld) in vals
    op = draw(st.sampled_from(["=", "!=", "<", "<=", ">", ">="]))
    v = draw(st.integers(-1, 12)) * (100 if fld == "start" else 1)  # near the values there are: edges matter
    ref = {"=": lambda a: a == v, "!=": lambda a: a != v, "<": lambda a: a < v, "<=": lambda a: a <= v,
           ">": lambda a: a > v, ">=": lambda a: a >= v}[op]
    return f"{fld}{draw(st.sampled_from(['', ' ']))}{op}{draw(st.sampled_from(['', ' ']))}{v}", lambda r: ref(getattr(r, fld))


@st.composite
def clause(draw: st.DrawFn) -> Clause:
    kind = draw(st.sampled_from(["num", "num", "num", "tri", "bool", "tag", "glob", "split", "str", "quality"]))
    if kind == "num":
        text, ref = _num_clause(draw)
    elif kind == "tri":
        fld = draw(st.sampled_from(["optimal", "success"]))
        v = draw(tri)
        op = draw(st.sampled_from(["=", "!="]))
        word = {True: draw(st.sampled_from(["true", "1", "yes", "TRUE"])), False: draw(st.sampled_from(["false", "0", "no"])),
                None: draw(st.sampled_from(["unknown", "none", "null"]))}[v]
        text, ref = f"{fld}{op}{word}", (lambda r: (getattr(r, fld) is v) != (op == "!="))
    elif kind == "bool":
        fld = draw(st.sampled_from(["has_actions", "actions_stripped", "terminal_obs"]))
        v = draw(st.booleans())
        text, ref = f"{fld}={str(v).lower()}", (lambda r: getattr(r, fld) is v)
    elif kind == "tag":
        t = draw(st.sampled_from(TAGS + ["zz"]))
        text, ref = f"tag:{t}", (lambda r: t in r.tags)
    elif kind == "glob":
        pat = draw(st.sampled_from(["a*", "*_train", "?b", "[ab]"]))
        text, ref = f"tag:{pat}", (lambda r: any(fnmatch.fnmatchcase(x, pat) for x in r.tags))
    elif kind == "split":
        part = draw(st.sampled_from([None, "train", "val", "test"]))
        if part is None:
            text, ref = "split:s", (lambda r: "s" in r.splits)
        else:
            text, ref = f"split:s={part}", (lambda r: r.splits.get("s") == part)
    elif kind == "str":
        fld, attr, pat = draw(st.sampled_from([("source", "source_kind", "robo*"), ("source", "source_kind", "rollout"),
                                               ("uri", "source_uri", "file1*"), ("key", "source_key", "demo_1*"),
                                               ("task", "task", "Lift")]))
        op = draw(st.sampled_from(["=", "!="]))
        text, ref = f"{fld}{op}{pat}", (lambda r: fnmatch.fnmatchcase(getattr(r, attr), pat) != (op == "!="))
    else:
        q = draw(st.sampled_from([None, "good", "bad"]))
        text, ref = f"quality={q or 'none'}", (lambda r: r.quality == q)
    if draw(st.booleans()):
        inner = ref
        text, ref = f"not {text}", (lambda r: not inner(r))
    return text, ref


@settings(max_examples=200, deadline=None, database=None)
@given(records, st.lists(clause(), max_size=4))
def test_query_matches_a_plain_reference(recs: list[EpisodeRecord], clauses: list[Clause]) -> None:
    text = " and ".join(t for t, _ in clauses)
    want = [r.id for r in recs if all(ref(r) for _, ref in clauses)]
    assert [r.id for r in Query.parse(text).filter(recs)] == want, text
    # conjunction is order-free, and `q1 & q2` is the same query as their texts joined by 'and'
    assert [r.id for r in Query.parse(" and ".join(t for t, _ in reversed(clauses))).filter(recs)] == want
    if len(clauses) >= 2:
        a, b = Query.parse(clauses[0][0]), Query.parse(" and ".join(t for t, _ in clauses[1:]))
        assert [r.id for r in (a & b).filter(recs)] == want


# -- stores built per example ---------------------------------------------------------------------

def _tiny(i: int, n: int, *, optimal: bool | None = True, actions: bool = True, key: str = "e") -> Episode:
    """``obs/pos`` = (episode, step, 0); actions (episode, step) / 100 with the last one missing."""
    t = np.arange(n, dtype=np.float32)
    streams = {"obs/pos": np.stack([np.full(n, i, np.float32), t, np.zeros(n, np.float32)], axis=1)}
    if actions:
        a = np.stack([np.full(n, i, np.float32), t], axis=1) / 100
        a[-1] = np.nan
        streams["action"] = a
    return Episode(streams=streams, source_kind="t", source_uri="t", source_key=f"{key}{i}", optimal=optimal,
                   terminal_obs=True)


class TmpDir:
    def __enter__(self) -> Path:
        self.path = Path(tempfile.mkdtemp(prefix="ldp_prop_"))
        return self.path

    def __exit__(self, *exc: object) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def _store(path: Path, eps: list[Episode]) -> Path:
    with Store.create(path) as s, s.operation("t"):
        for e in eps:
            s.append_episode(e)
    return path


# -- splits -----------------------------------------------------------------------------------------

flags = st.lists(st.tuples(st.sampled_from([True, False, None]), st.booleans()), min_size=1, max_size=14)


@STORE_SETTINGS
@given(flags, st.sampled_from([0.1, 0.25, 0.5]), st.sampled_from([0.0, 0.2]), st.integers(0, 3), st.randoms())
def test_split_covers_each_stratum_exactly(fl: list[tuple[bool | None, bool]], val: float, test: float, seed: int,
                                           rnd: object) -> None:
    eps = [_tiny(i, 3, optimal=o, actions=a) for i, (o, a) in enumerate(fl)]
    order = list(range(len(eps)))
    rnd.shuffle(order)  # type: ignore[attr-defined]
    with TmpDir() as d:
        results = []
        for name, sequence in (("a", eps), ("b", [eps[i] for i in order])):  # the same episodes, ingested shuffled
            with Store.open(_store(d / f"{name}.zarr", sequence), mode="a") as s:
                split_fractions(s, "p", val=val, test=test, seed=seed)
                recs = s.episodes()
                results.append({r.source_key: r.splits["p"] for r in recs})
                assert all(set(r.splits) == {"p"} for r in recs)  # every episode in exactly one part
                by_stratum: dict[tuple, Counter] = {}
                for r in recs:
                    by_stratum.setdefault((r.optimal, r.has_actions), Counter())[r.splits["p"]] += 1
                for c in by_stratum.values():
                    n = sum(c.values())
                    n_val = max(round(val * n), 1 if n >= 2 else 0)
                    assert c["val"] == n_val and c["test"] == round(test * n), (c, n)
                    assert c["train"] == n - n_val - round(test * n)
        assert results[0] == results[1]  # depends on the episodes' content, not on ingest order


# -- window / transition sampling at episode edges --------------------------------------------------

@STORE_SETTINGS
@given(st.lists(st.integers(1, 6), min_size=1, max_size=6), st.integers(2, 5), st.integers(0, 10_000))
def test_windows_and_transitions_respect_episode_edges(lengths: list[int], horizon: int, seed: int) -> None:
    layout = ObsLayout(latent_key=None, proprio_keys=["obs/pos"])
    with TmpDir() as d:
        path = _store(d / "s.zarr", [_tiny(i, n) for i, n in enumerate(lengths)])
        s = Store.open(path)
        ids = [r.id for r in s.episodes()]
        stats = compute_stats(s, layout, ids, ids, widen=0.0)
        lo, hi = stats.obs_min, stats.obs_max

        def unnorm(x: np.ndarray) -> np.ndarray:
            return np.rint((x + 1) / 2 * np.where(hi - lo > 1e-8, hi - lo, 1.0) + lo).astype(int)

        rng = np.random.default_rng(seed)
        w = WindowSampler(str(path), ids, layout, stats, horizon=horizon, batch_size=64, seed=seed).sample(rng)
        cur, fut, pad = unnorm(w["obs"].numpy()), unnorm(w["future"].numpy()), w["pad_mask"].numpy()
        for k in range(64):
            ep, t = cur[k, 0], cur[k, 1]
            n = lengths[ep]
            assert 0 <= t < n and int(w["episode"][k]) == ep
            steps = t + np.arange(1, horizon)
            assert (fut[k, :, 0] == ep).all()  # never a step of another episode
            assert fut[k, :, 1].tolist() == np.minimum(steps, n - 1).tolist()
            assert pad[k].tolist() == (steps > n - 1).tolist()
        n_pairs = sum(n - 1 for n in lengths)
        if n_pairs == 0:
            with pytest.raises(ConfigError, match="no action-labelled transitions"):
                TransitionSampler(str(path), ids, [], layout, stats, batch_size=8, optimal_fraction=1.0)
            return
        tr = TransitionSampler(str(path), ids, [], layout, stats, batch_size=64, optimal_fraction=1.0, seed=seed)
        assert tr.counts()["optimal"] == n_pairs
        b = tr.sample(rng)
        sp, nx = unnorm(b["s"].numpy()), unnorm(b["s_next"].numpy())
        act = np.rint(((b["action"].numpy() + 1) / 2 * (stats.action_max - stats.action_min) + stats.action_min) * 100)
        assert (sp[:, 0] == nx[:, 0]).all() and (nx[:, 1] == sp[:, 1] + 1).all()  # within one episode
        assert all(sp[k, 1] < lengths[sp[k, 0]] - 1 for k in range(64))  # never from the final observation
        assert (act[:, 0] == sp[:, 0]).all() and (act[:, 1] == sp[:, 1]).all()  # the action of step t


# -- the episode table's growth ----------------------------------------------------------------------

ops = st.lists(st.one_of(st.tuples(st.just("append"), st.integers(1, 70)), st.tuples(st.just("reopen"), st.just(0)),
                         st.tuples(st.just("label"), st.integers(0, 10_000))), min_size=1, max_size=6)


@settings(max_examples=6, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops)
def test_episode_table_growth_keeps_every_row(sequence: list[tuple[str, int]]) -> None:
    """Appends in bursts across the 64-row copies, reopenings and label edits: every row reads
    back as a plain model of the table says, live and after reopening."""
    model: list[dict] = []
    with TmpDir() as d:
        path = d / "s.zarr"
        s = Store.create(path)
        try:
            for op, arg in sequence:
                if op == "append":
                    with s.operation("t"):
                        for _ in range(arg):
                            i = len(model)
                            s.append_episode(_tiny(i, 1 + i % 3, optimal=i % 2 == 0))
                            model.append({"source_key": f"e{i}", "length": 1 + i % 3, "optimal": i % 2 == 0,
                                          "quality": None, "tags": []})
                elif op == "reopen":
                    s.close()
                    s = Store.open(path, mode="a")
                elif model:
                    i = arg % len(model)
                    label(s, f"id={i}", LabelChange(quality="q", add_tags=[f"t{arg}"]))
                    model[i]["quality"] = "q"
                    model[i]["tags"] = sorted({*model[i]["tags"], f"t{arg}"})
                got = [{k: getattr(r, k) for k in model[0]} for r in s.episodes()] if model else []
                assert got == model
                assert [r.start for r in s.episodes()] == list(np.cumsum([0] + [m["length"] for m in model])[:-1])
        finally:
            s.close()
        r = Store.open(path)
        assert [{k: getattr(x, k) for k in model[0]} for x in r.episodes()] == model if model else r.n_episodes == 0
        assert r.n_steps == sum(m["length"] for m in model)
