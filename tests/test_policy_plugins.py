"""Policies plug in from above (issue 12): ldp_data never imports ldp_models; ``run:DIR`` and
other schemes come from a registry that ldp_models (or any package) fills, found again in
spawned worker processes."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ldp_data.errors import ConfigError
from ldp_data.sim.policy import PLUGIN_ENV, make_policy, register_policy_scheme

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if k != PLUGIN_ENV}
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *(p for p in [e.get("PYTHONPATH")] if p)])
    e.update(env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=e,
                          cwd=ROOT, timeout=120)


def test_no_module_of_the_data_package_imports_the_models_package() -> None:
    offenders = []
    for f in sorted((ROOT / "ldp_data").rglob("*.py")):
        if f.parent.name == "cli":
            continue  # the command line composes both packages (train / eval commands)
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{f.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] == "ldp_models"]
    assert offenders == []


def test_importing_the_data_package_and_its_cli_loads_no_model_code() -> None:
    proc = _python("""
        import sys
        import ldp_data, ldp_data.sim, ldp_data.sim.rollout, ldp_data.sim.policy, ldp_data.cli
        bad = sorted(m for m in sys.modules if m.split('.')[0] == 'ldp_models')
        print(bad)
        assert not bad, bad
    """)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_run_scheme_comes_from_the_models_plugin(tmp_path: Path) -> None:
    code = f"""
        from ldp_data.errors import ConfigError
        from ldp_data.sim.policy import make_policy
        try:
            make_policy('run:{tmp_path}', 'Lift')
        except ConfigError as exc:
            print('ConfigError:', exc)
    """
    found = _python(code, **{PLUGIN_ENV: "ldp_models.evaluation"})
    assert f"{tmp_path}: not a training run directory" in found.stdout, found.stdout + found.stderr
    missing = _python(code)  # no plugin named, and this environment has no entry point for it
    if "not a training run directory" not in missing.stdout:  # an installed entry point would find it
        assert "no policy scheme 'run' is registered" in missing.stdout and PLUGIN_ENV in missing.stdout


def test_cli_names_the_models_plugin_for_run_policies(tmp_path: Path) -> None:
    from tests.helpers import run_cli

    proc = run_cli("rollout", "--env", "Lift", "--policy", f"run:{tmp_path}", "--episodes", "1", "--horizon", "5",
                   "--store", str(tmp_path / "s.zarr"))
    assert proc.returncode == 1
    assert "not a training run directory" in proc.stderr and "Traceback" not in proc.stderr


PLUGIN = """
from ldp_data.sim.policy import register_policy_scheme


class ConstPolicy:
    def __init__(self, value):
        self.value = value

    def reset(self):
        pass

    def act(self, obs):
        return [[self.value] * 7]


register_policy_scheme("const", lambda arg, spec: ConstPolicy(float(arg)))
"""


def test_plugin_module_scheme_and_spawned_workers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "const_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(PLUGIN_ENV, "const_plugin")
    assert make_policy("const:0.25", "Lift").act({}) == [[0.25] * 7]  # imported through the variable
    # a spawned process (as rollout workers are) finds the scheme the same way
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_act_in_child, ("const:0.5",)) == [[0.5] * 7]
    with pytest.raises(ConfigError, match="no policy scheme 'nosuch' is registered"):
        make_policy("nosuch:1", "Lift")


def test_register_records_the_module_for_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PLUGIN_ENV, raising=False)
    register_policy_scheme("const2", _const2)
    assert os.environ[PLUGIN_ENV] == __name__
    assert make_policy("const2:x", "Lift") == ("x", None)


def _const2(arg: str, spec: object) -> tuple[str, object]:
    return (arg, spec)


def _act_in_child(name: str) -> list[list[float]]:
    from ldp_data.sim.policy import _SCHEMES

    assert "const" not in _SCHEMES  # nothing inherited: found through the environment
    return make_policy(name, "Lift").act({})
