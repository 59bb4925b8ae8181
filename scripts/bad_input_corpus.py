"""Run every command a user would on a corpus of bad inputs; count how each ends.

Each case damages one good file (written here with the real libraries: h5py, the mcap and
rosbags writers, pyarrow/datasets, YAML) in one way, runs the real ``ldp-data`` command in a
fresh process against a copy of a store that already holds good data, and classifies the end:

* ``error``    exit 1, one line, no traceback, names the file (and field) — store unchanged;
* ``warning``  exit 0, a ``warning:`` line naming the problem — for inputs that ingest on purpose;
* ``traceback`` a Python traceback, or an exit code other than 0/1/2;
* ``silent``   exit 0 and no warning for an input that is bad;
* ``unclean``  an error of several lines, one that does not name the file, or a changed store.

    python scripts/bad_input_corpus.py            # all families
    python scripts/bad_input_corpus.py --only robomimic,mcap --json

Exits 1 when any case is a traceback, silent or unclean.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@dataclass
class Case:
    family: str
    name: str
    expect: str  # "error" | "warning"
    make: Callable[[Path], tuple[list[str], str]]  # tmp -> (CLI args without --store, text the line must name)
    store: str | None  # which base store to run against (None: the command takes no store)


def _cli(args: list[str]) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), COLUMNS="200")
    return subprocess.run([sys.executable, "-m", "ldp_data", *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)


# -- good inputs ---------------------------------------------------------------------------------

def good_robomimic(path: Path, **kw: Any) -> Path:
    from ldp_data.testing.synthetic import write_robomimic

    kw.setdefault("n_demos", 3)
    kw.setdefault("length", 10)
    kw.setdefault("image_size", 64)
    return write_robomimic(path, **kw)


def good_aloha(path: Path) -> Path:
    from ldp_data.testing.aloha import write_act_episode_file

    write_act_episode_file(path, length=10, size=(24, 32))
    return path


def _h5(path: Path, fn: Callable[[Any], None]) -> Path:
    import h5py

    with h5py.File(path, "r+") as f:
        fn(f)
    return path


def _replace(g: Any, name: str, data: Any = None, **kw: Any) -> None:
    if name in g:
        del g[name]
    if data is None:
        g.create_dataset(name, **kw)
    else:
        g.create_dataset(name, data=data)


def _truncate(p: Path, frac: float = 0.5) -> Path:
    b = p.read_bytes()
    p.write_bytes(b[: int(len(b) * frac)])
    return p


# -- the corpus ----------------------------------------------------------------------------------

def robomimic_cases() -> list[Case]:
    import numpy as np

    def rm(name: str, damage: Callable[[Any], None] | None, needle: str, expect: str = "error",
           extra: tuple[str, ...] = (), raw: Callable[[Path], None] | None = None) -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            p = good_robomimic(tmp / f"{name}.hdf5", masks={"train": [0, 1]})
            if damage is not None:
                _h5(p, damage)
            if raw is not None:
                raw(p)
            return ["ingest", "robomimic", str(p), *extra], needle
        return Case("robomimic", name, expect, make, "robomimic")

    d1 = "data/demo_1"
    return [
        rm("not-hdf5", None, "not an HDF5 file", raw=lambda p: p.write_text("hello\n")),
        rm("empty-file", None, "empty file", raw=lambda p: p.write_bytes(b"")),
        rm("truncated", None, "HDF5", raw=lambda p: _truncate(p, 0.3)),
        rm("no-data-group", lambda f: f.__delitem__("data"), "no 'data' group"),
        rm("no-demos", lambda f: [f["data"].__delitem__(k) for k in list(f["data"])], "no data/demo_*"),
        rm("demo-is-dataset", lambda f: (f["data"].__delitem__("demo_1"), f["data"].create_dataset("demo_1", data=[1])),
           "demo_1"),
        rm("no-actions", lambda f: f[d1].__delitem__("actions"), "actions"),
        rm("actions-1d", lambda f: _replace(f[d1], "actions", np.zeros(10)), "actions"),
        rm("actions-strings", lambda f: _replace(f[d1], "actions", np.array([[b"a"] * 7] * 10)), "actions"),
        rm("actions-zero-steps", lambda f: _replace(f[d1], "actions", np.zeros((0, 7))), "actions"),
        rm("actions-nan", lambda f: f[d1]["actions"].__setitem__((3, 2), np.nan), "actions"),
        rm("actions-impossible-length", lambda f: _replace(f[d1], "actions", shape=(10**12, 7), dtype="f4",
                                                           chunks=(4096, 7)), "actions"),
        rm("obs-impossible-length", lambda f: _replace(f[d1]["obs"], "object", shape=(10**12, 10), dtype="f8"),
           "obs/object"),
        rm("obs-length-mismatch", lambda f: _replace(f[d1]["obs"], "object", f[d1]["obs/object"][:-2]), "obs/object"),
        rm("obs-nan", lambda f: f[d1]["obs/robot0_eef_pos"].__setitem__((4, 1), np.nan), "obs/robot0_eef_pos"),
        rm("obs-inf", lambda f: f[d1]["obs/object"].__setitem__((0, 0), np.inf), "obs/object"),
        rm("obs-missing-key", lambda f: f[d1]["obs"].__delitem__("object"), "obs/object"),
        rm("obs-not-group", lambda f: (f[d1].__delitem__("obs"), f[d1].create_dataset("obs", data=[1])), "obs"),
        rm("image-float", lambda f: _replace(f[d1]["obs"], "agentview_image",
                                              f[d1]["obs/agentview_image"][()].astype("f4")), "agentview_image"),
        rm("image-3d", lambda f: _replace(f[d1]["obs"], "agentview_image", f[d1]["obs/agentview_image"][:, :, :, 0]),
           "agentview_image"),
        rm("next-obs-shape", lambda f: _replace(f[d1]["next_obs"], "object", np.zeros((10, 3))), "next_obs/object"),
        rm("rewards-length", lambda f: _replace(f[d1], "rewards", np.zeros(3)), "rewards"),
        rm("states-length", lambda f: _replace(f[d1], "states", np.zeros((4, 20))), "states"),
        rm("nested-states-length", lambda f: (f[d1].__delitem__("states"),
                                              f[d1].create_dataset("states/robot/qpos", data=np.zeros((3, 9)))),
           "states/robot/qpos"),
        rm("num-samples", lambda f: f[d1].attrs.__setitem__("num_samples", 99), "num_samples"),
        rm("env-args-not-json", lambda f: f["data"].attrs.__setitem__("env_args", "{'env_name': 'Lift'"), "env_args"),
        rm("env-args-list", lambda f: f["data"].attrs.__setitem__("env_args", "[1, 2]"), "env_args"),
        rm("state-only", lambda f: [f["data"][k].__delitem__(g) for k in f["data"] for g in ("obs", "next_obs")],
           "ingest render", extra=("--image-size", "16")),
        rm("mask-names-missing-demo", lambda f: _replace(f["mask"], "train", np.array([b"demo_0", b"demo_9"])),
           "mask/train", expect="warning"),
        rm("env-args-not-json-with-task", lambda f: f["data"].attrs.__setitem__("env_args", "not json"), "env_args",
           expect="warning", extra=("--task", "Lift")),
        rm("from-success-without-record", None, "success", extra=("--optimality", "from-success")),
    ]


def render_cases() -> list[Case]:
    import numpy as np

    def rd(name: str, damage: Callable[[Any], None] | None, needle: str, raw: Callable[[Path], None] | None = None,
           extra: tuple[str, ...] = ()) -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            p = good_robomimic(tmp / f"{name}.hdf5", n_demos=1)
            _h5(p, lambda f: [f["data/demo_0"].__delitem__(g) for g in ("obs", "next_obs")])
            if damage is not None:
                _h5(p, damage)
            if raw is not None:
                raw(p)
            return ["ingest", "render", str(p), "--cameras", "none", *extra], needle
        return Case("render", name, "error", make, "robomimic")

    return [
        rd("not-hdf5", None, "not an HDF5 file", raw=lambda p: p.write_text("x")),
        rd("no-env-metadata", lambda f: f["data"].attrs.__delitem__("env_args"), "env_args"),
        rd("env-args-not-json", lambda f: f["data"].attrs.__setitem__("env_args", "{oops"), "env_args"),
        rd("env-args-not-robosuite", lambda f: f["data"].attrs.__setitem__(
            "env_args", json.dumps({"env_name": "Lift", "type": 2})), "env_args"),
        rd("unknown-env", lambda f: f["data"].attrs.__setitem__(
            "env_args", json.dumps({"env_name": "NoSuchEnv", "type": 1})), "unknown-env.hdf5"),
        rd("no-states", lambda f: f["data/demo_0"].__delitem__("states"), "states"),
        rd("actions-length", lambda f: _replace(f["data/demo_0"], "actions", np.zeros((3, 7))), "actions"),
        rd("states-do-not-fit-model", lambda f: _replace(f["data/demo_0"], "states", np.zeros((10, 5))), "states"),
        rd("unknown-camera", None, "nosuchcam", extra=("--cameras", "nosuchcam")),
    ]


def aloha_cases() -> list[Case]:
    import numpy as np

    def al(name: str, damage: Callable[[Any], None] | None, needle: str, raw: Callable[[Path], None] | None = None,
           ) -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            p = good_aloha(tmp / f"episode_{name}.hdf5")
            if damage is not None:
                _h5(p, damage)
            if raw is not None:
                raw(p)
            return ["ingest", "aloha", str(p)], needle
        return Case("aloha", name, "error", make, "aloha")

    return [
        al("not-hdf5", None, "not an HDF5 file", raw=lambda p: p.write_text("x")),
        al("truncated", None, "HDF5", raw=lambda p: _truncate(p, 0.3)),
        al("no-observations", lambda f: f.__delitem__("observations"), "/observations"),
        al("no-action", lambda f: f.__delitem__("action"), "/action"),
        al("action-nan", lambda f: f["action"].__setitem__((2, 3), np.nan), "/action"),
        al("action-impossible-length", lambda f: _replace(f, "action", shape=(10**12, 14), dtype="f4",
                                                          chunks=(1024, 14)), "/action"),
        al("qpos-length", lambda f: _replace(f["observations"], "qpos", np.zeros((4, 14))), "qpos"),
        al("qpos-nan", lambda f: f["observations/qpos"].__setitem__((1, 1), np.nan), "qpos"),
        al("no-cameras", lambda f: f["observations"].__delitem__("images"), "images"),
        al("image-float", lambda f: _replace(f["observations/images"], "top",
                                             f["observations/images/top"][()].astype("f4")), "top"),
        al("image-frames-length", lambda f: _replace(f["observations/images"], "top",
                                                     f["observations/images/top"][:3]), "top"),
    ]


def teleop_cases() -> list[Case]:
    import yaml

    from tests import teleop_fixtures as tf

    def mapping(tmp: Path, **over: Any) -> Path:
        p = tmp / "mapping.yaml"
        m = tf.base_mapping(**over)
        p.write_text(yaml.safe_dump(m))
        return p

    def mc(name: str, build: Callable[[Path], tuple[Path, Path]], needle: str, expect: str = "error",
           kind: str = "mcap") -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            rec, mp = build(tmp)
            return ["ingest", kind, str(rec), "--mapping", str(mp)], needle
        return Case(kind if kind != "rosbag" else "rosbag", name, expect, make, "teleop")

    spec = tf.TeleopSpec(duration_s=2.0)

    def good(tmp: Path) -> Path:
        return tf.write_mcap(tmp / "rec.mcap", spec)

    def damaged_mapping(text: str) -> Callable[[Path], tuple[Path, Path]]:
        def build(tmp: Path) -> tuple[Path, Path]:
            p = tmp / "bad_mapping.yaml"
            p.write_text(text)
            return good(tmp), p
        return build

    def with_stream(tmp: Path, **fields: Any) -> Path:
        m = tf.base_mapping()
        m["streams"]["obs/joint_pos"].update(fields)
        p = tmp / "mapping.yaml"
        p.write_text(yaml.safe_dump(m))
        return p

    def schema_enc(tmp: Path) -> tuple[Path, Path]:
        from mcap.writer import Writer

        ts = tf._typestore()
        p = tmp / "proto.mcap"
        with open(p, "wb") as f:
            w = Writer(f)
            w.start(profile="ros2", library="corpus")
            ch: dict[str, int] = {}
            for topic, mt, lg, pb, m in tf.teleop_messages(spec):
                if topic not in ch:
                    sid = w.register_schema(mt, "protobuf" if topic == "/joint_states" else "ros2msg",
                                            tf.msgdef(mt).encode())
                    ch[topic] = w.register_channel(topic, "cdr", sid)
                w.add_message(ch[topic], lg, bytes(ts.serialize_cdr(tf.to_rosbags(ts, mt, m), mt)), pb)
            w.finish()
        return p, mapping(tmp)

    def rosbag2_bad_meta(tmp: Path) -> tuple[Path, Path]:
        d = tf.write_rosbag2(tmp / "bag2", spec)
        (d / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
        return d, mapping(tmp)

    def rosbag2_missing_file(tmp: Path) -> tuple[Path, Path]:
        d = tf.write_rosbag2(tmp / "bag2m", spec)
        for f in d.glob("*.mcap"):
            f.unlink()
        return d, mapping(tmp)

    def rosbag1_trunc(tmp: Path) -> tuple[Path, Path]:
        p = tf.write_rosbag1(tmp / "rec.bag", spec)
        _truncate(p, 0.4)
        return p, mapping(tmp)

    def rosbag1_garbage(tmp: Path) -> tuple[Path, Path]:
        p = tmp / "rec.bag"
        p.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 300)
        return p, mapping(tmp)

    return [
        mc("not-mcap", lambda t: (_write(t / "x.mcap", b"hello"), mapping(t)), "x.mcap"),
        mc("empty-mcap", lambda t: (_write(t / "e.mcap", b""), mapping(t)), "e.mcap"),
        mc("truncated-mcap", lambda t: (_truncate(good(t), 0.5), mapping(t)), "rec.mcap"),
        mc("schema-encoding-not-decoded-one", schema_enc, "protobuf"),
        mc("mapped-topic-absent", lambda t: (good(t), with_stream(t, topic="/nope")), "/nope"),
        mc("type-mismatch", lambda t: (good(t), with_stream(t, type="geometry_msgs/msg/PoseStamped")), "JointState"),
        mc("field-absent", lambda t: (good(t), with_stream(t, field="nosuchfield", joints=None)), "nosuchfield"),
        mc("joint-absent", lambda t: (good(t), with_stream(t, joints=["nope_joint"])), "nope_joint"),
        mc("header-on-another-clock",
           lambda t: (tf.write_mcap(t / "clk.mcap", tf.TeleopSpec(duration_s=2.0, header_offset_s=-5000.0)),
                      mapping(t)), "another clock", expect="warning"),
        mc("grid-faster-than-topics", lambda t: (tf.write_mcap(t / "slow.mcap", tf.TeleopSpec(duration_s=3.0, pose_hz=7.7)),
                                                 _tight(t, tf)), "grid steps", expect="warning"),
        mc("mapping-not-yaml", damaged_mapping("streams: [unclosed\n"), "bad_mapping.yaml"),
        mc("mapping-empty", damaged_mapping(""), "bad_mapping.yaml"),
        mc("mapping-a-list", damaged_mapping("- a\n- b\n"), "bad_mapping.yaml"),
        mc("mapping-unknown-key", damaged_mapping("rate_hz: 20\nstreems: {}\n"), "streems"),
        mc("mapping-rate-not-number", damaged_mapping("rate_hz: fast\nstreams: {obs/x: {topic: /joint_states}}\n"),
           "rate_hz"),
        mc("mapping-negative-max-age", lambda t: (good(t), with_stream(t, max_age_s=-1)), "max_age_s"),
        mc("mapping-missing-file", lambda t: (good(t), t / "nowhere.yaml"), "nowhere.yaml"),
        mc("rosbag2-bad-metadata", rosbag2_bad_meta, "bag2", kind="rosbag"),
        mc("rosbag2-missing-storage", rosbag2_missing_file, "bag2m", kind="rosbag"),
        mc("rosbag1-truncated", rosbag1_trunc, "rec.bag", kind="rosbag"),
        mc("rosbag1-garbage", rosbag1_garbage, "rec.bag", kind="rosbag"),
    ]


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def _tight(tmp: Path, tf: Any) -> Path:
    """30 Hz grid, max_age 0.05 s on every topic: what the old starter proposed for a 7.7 Hz pose."""
    import yaml

    m = tf.base_mapping(rate_hz=30)
    for s in m["streams"].values():
        s["max_age_s"] = 0.05
    p = tmp / "tight.yaml"
    p.write_text(yaml.safe_dump(m))
    return p


def interop_cases(exports: dict[str, Path]) -> list[Case]:
    def ic(name: str, how: str, base: str, damage: Callable[[Path], None], needle: str) -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            d = tmp / name
            shutil.copytree(exports[base], d)
            damage(d)
            return ["ingest", how, str(d)], needle
        return Case(how, name, "error", make, "interop")

    def arrow(d: Path) -> Path:
        return sorted(d.glob("*.arrow"))[0]

    def zero(p: Path, a: int, b: int) -> None:
        data = bytearray(p.read_bytes())
        data[a:b] = b"\0" * (b - a)
        p.write_bytes(bytes(data))

    def edit_json(rel: str, fn: Callable[[Any], None]) -> Callable[[Path], None]:
        def go(d: Path) -> None:
            doc = json.loads((d / rel).read_text())
            fn(doc)
            (d / rel).write_text(json.dumps(doc))
        return go

    lr_data = "data/chunk-000/file-000.parquet"
    return [
        ic("hf-empty-folder", "hf", "hf", lambda d: [p.unlink() for p in d.iterdir()], "save_to_disk"),
        ic("hf-truncated-arrow", "hf", "hf", lambda d: _truncate(arrow(d)), ".arrow"),
        ic("hf-corrupt-arrow", "hf", "hf", lambda d: zero(arrow(d), 200, 400), ".arrow"),
        ic("hf-not-arrow", "hf", "hf", lambda d: arrow(d).write_bytes(b"nope" * 50), ".arrow"),
        ic("hf-state-json", "hf", "hf", lambda d: (d / "state.json").write_text("{"), "state.json"),
        ic("hf-sidecar-not-json", "hf", "hf", lambda d: (d / "ldp_data.json").write_text("{"), "ldp_data.json"),
        ic("hf-sidecar-bad-field", "hf", "hf", edit_json("ldp_data.json", lambda s: s["episodes"][0].__setitem__(
            "optimal", "maybe")), "optimal"),
        ic("hf-sidecar-length", "hf", "hf", edit_json("ldp_data.json", lambda s: s["episodes"][1].__setitem__(
            "length", 999)), "length"),
        ic("lerobot-no-info", "lerobot", "lr", lambda d: (d / "meta/info.json").unlink(), "info.json"),
        ic("lerobot-info-not-json", "lerobot", "lr", lambda d: (d / "meta/info.json").write_text("{"), "info.json"),
        ic("lerobot-info-no-features", "lerobot", "lr", edit_json("meta/info.json", lambda i: i.pop("features")),
           "features"),
        ic("lerobot-bad-version", "lerobot", "lr", edit_json("meta/info.json", lambda i: i.__setitem__(
            "codebase_version", "v1.6")), "v1.6"),
        ic("lerobot-total-episodes", "lerobot", "lr", edit_json("meta/info.json", lambda i: i.__setitem__(
            "total_episodes", 99)), "99"),
        ic("lerobot-feature-absent", "lerobot", "lr", edit_json("meta/info.json", lambda i: i["features"].__setitem__(
            "observation.extra", {"dtype": "float32", "shape": [3], "names": None})), "observation.extra"),
        ic("lerobot-feature-absent-foreign", "lerobot", "lr_foreign", edit_json(
            "meta/info.json", lambda i: i["features"].__setitem__(
                "observation.extra", {"dtype": "float32", "shape": [3], "names": None})), "observation.extra"),
        ic("lerobot-missing-parquet", "lerobot", "lr", lambda d: (d / lr_data).unlink(), "file-000.parquet"),
        ic("lerobot-truncated-parquet", "lerobot", "lr", lambda d: _truncate(d / lr_data), "file-000.parquet"),
        ic("lerobot-truncated-parquet-foreign", "lerobot", "lr_foreign", lambda d: _truncate(d / lr_data),
           "file-000.parquet"),
        ic("lerobot-truncated-episodes", "lerobot", "lr",
           lambda d: _truncate(d / "meta/episodes/chunk-000/file-000.parquet", 0.2), "episodes"),
        ic("lerobot-sidecar-bad", "lerobot", "lr", lambda d: (d / "meta/ldp_data.json").write_text("[]"),
           "ldp_data.json"),
    ]


def recipe_cases() -> list[Case]:
    def rc(name: str, text: str | None, needle: str, sets: tuple[str, ...] = ()) -> Case:
        def make(tmp: Path) -> tuple[list[str], str]:
            p = tmp / f"{name}.yaml"
            if text is not None:
                p.write_text(text)
            return ["train", str(p), "--check", *(a for s in sets for a in ("--set", s))], needle
        return Case("recipe", name, "error", make, "recipe")

    base = str(ROOT / "recipes/lift/tiny/ldp.yaml")
    return [
        rc("missing-file", None, "missing-file.yaml"),
        rc("not-yaml", "name: [unclosed\n", "not-yaml.yaml"),
        rc("a-list", "- 1\n- 2\n", "a-list.yaml"),
        rc("unknown-field", f"extends: [{base}]\nnmae: x\n", "nmae"),
        rc("extends-missing", "extends: [nowhere.yaml]\n", "nowhere.yaml"),
        rc("extends-itself", "extends: [extends-itself.yaml]\n", "extends"),
        rc("bad-horizons", f"extends: [{base}]\nhorizons: {{window: 10, action: 20}}\n", "horizons"),
        rc("wrong-type", f"extends: [{base}]\nhorizons: {{window: many}}\n", "window"),
        rc("where-bad-query", f"extends: [{base}]\nsplit: default\nplanner: {{where: 'optimal ~ 3'}}\n", "where"),
        rc("missing-split", f"extends: [{base}]\nsplit: nosuchsplit\n", "nosuchsplit"),
        rc("image-key-absent", f"extends: [{base}]\nsplit: default\ndata: {{image_key: obs/nope_image}}\n",
           "obs/nope_image"),
        rc("bad-override", f"extends: [{base}]\n", "horizons", sets=("horizons=3",)),
    ]


# -- running -------------------------------------------------------------------------------------

def build_bases(tmp: Path, families: set[str]) -> tuple[dict[str, Path], dict[str, Path]]:
    bases: dict[str, Path] = {}
    exports: dict[str, Path] = {}
    if families & {"robomimic", "render", "recipe"}:
        good = good_robomimic(tmp / "good.hdf5", n_demos=4, image_size=64)
        bases["robomimic"] = tmp / "base_robomimic.zarr"
        _ok(_cli(["ingest", "robomimic", str(good), "--store", str(bases["robomimic"])]))
        _ok(_cli(["split", str(bases["robomimic"]), "--val", "0.25"]), allow=True)
        bases["recipe"] = bases["robomimic"]
    if "aloha" in families:
        bases["aloha"] = tmp / "base_aloha.zarr"
        _ok(_cli(["ingest", "aloha", str(good_aloha(tmp / "episode_good.hdf5")), "--store", str(bases["aloha"])]))
    if families & {"mcap", "rosbag"}:
        from tests import teleop_fixtures as tf

        rec = tf.write_mcap(tmp / "good.mcap", tf.TeleopSpec(duration_s=2.0))
        mp = tmp / "good_mapping.yaml"
        import yaml

        mp.write_text(yaml.safe_dump(tf.base_mapping()))
        bases["teleop"] = tmp / "base_teleop.zarr"
        _ok(_cli(["ingest", "mcap", str(rec), "--mapping", str(mp), "--store", str(bases["teleop"])]))
    if families & {"hf", "lerobot"}:
        from ldp_data.interop.hf import export_hf
        from ldp_data.interop.lerobot import export_lerobot
        from ldp_data.store import Store
        from tests.interop_fixtures import build_store

        src = build_store(tmp / "interop_src.zarr", action_free=())
        with Store.open(src) as st:
            export_hf(st, tmp / "hf")
            export_lerobot(st, tmp / "lr")
        shutil.copytree(tmp / "lr", tmp / "lr_foreign")
        (tmp / "lr_foreign/meta/ldp_data.json").unlink()
        (tmp / "lr_foreign/meta/ldp_episodes.parquet").unlink()
        exports = {"hf": tmp / "hf", "lr": tmp / "lr", "lr_foreign": tmp / "lr_foreign"}
        bases["interop"] = build_store(tmp / "base_interop.zarr", n=1)
    return bases, exports


def _ok(proc: subprocess.CompletedProcess[str], allow: bool = False) -> None:
    if proc.returncode != 0 and not allow:
        raise SystemExit(f"building a good input failed: {proc.stderr[-2000:]}")


def classify(case: Case, proc: subprocess.CompletedProcess[str], needle: str, changed: bool) -> tuple[str, str]:
    err = proc.stderr.strip()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if "Traceback" in err or proc.returncode not in (0, 1, 2):
        return "traceback", err.splitlines()[-1] if err else f"exit {proc.returncode}"
    if changed:
        return "unclean", "the store changed"
    if proc.returncode == 0:
        warns = [ln for ln in lines if ln.startswith("warning:")]
        if warns and any(needle in w for w in warns):
            return ("warning" if case.expect == "warning" else "warning-not-error"), warns[0]
        return "silent", (lines[-1] if lines else "(no output)")
    if len(lines) != 1:
        return "unclean", " | ".join(lines[:3])
    if needle not in lines[0]:
        return "unclean", f"does not name {needle!r}: {lines[0]}"
    return "error", lines[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated families (robomimic, render, aloha, mcap, rosbag, "
                                                "hf, lerobot, recipe)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from tests.helpers import store_fingerprint

    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        wanted = {f for f in a.only.split(",") if f} or {"robomimic", "render", "aloha", "mcap", "rosbag", "hf",
                                                         "lerobot", "recipe"}
        bases, exports = build_bases(tmp, wanted)
        cases = []
        if "robomimic" in wanted:
            cases += robomimic_cases()
        if "render" in wanted:
            cases += render_cases()
        if "aloha" in wanted:
            cases += aloha_cases()
        if wanted & {"mcap", "rosbag"}:
            cases += [c for c in teleop_cases() if c.family in wanted]
        if wanted & {"hf", "lerobot"}:
            cases += [c for c in interop_cases(exports) if c.family in wanted]
        if "recipe" in wanted:
            cases += recipe_cases()
        prints = {k: store_fingerprint(v) for k, v in bases.items()}
        results = []
        for i, case in enumerate(cases):
            work = tmp / f"case{i}"
            work.mkdir()
            args, needle = case.make(work)
            store = None
            if case.store is not None:
                store = work / "store.zarr"
                shutil.copytree(bases[case.store], store)
                args = [*args, "--store", str(store)]
            t0 = time.monotonic()
            proc = _cli(args)
            changed = case.expect == "error" and store is not None and store_fingerprint(store) != prints[case.store]
            outcome, line = classify(case, proc, needle, changed)
            results.append({"family": case.family, "case": case.name, "expect": case.expect, "outcome": outcome,
                            "line": line.replace(str(work) + "/", "").replace(str(tmp) + "/", "")[:300],
                            "seconds": round(time.monotonic() - t0, 1)})
            if not a.json:
                print(f"{case.family:9s} {case.name:36s} {outcome:10s} {results[-1]['line'][:150]}", flush=True)
            shutil.rmtree(work, ignore_errors=True)
    counts: dict[str, int] = {}
    for r in results:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    families = sorted({r["family"] for r in results})
    summary = {"cases": len(results), "families": families, "counts": counts,
               "clean_errors": counts.get("error", 0), "named_warnings": counts.get("warning", 0),
               "tracebacks": counts.get("traceback", 0), "silent": counts.get("silent", 0),
               "unclean": counts.get("unclean", 0) + counts.get("warning-not-error", 0)}
    if a.json:
        print(json.dumps({"summary": summary, "results": results}, indent=1))
    else:
        print(json.dumps(summary))
    return 1 if summary["tracebacks"] or summary["silent"] or summary["unclean"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
