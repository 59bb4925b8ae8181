"""Mutation testing of the store, samplers, curation and recipes (outside CI; docs/testing.md).

Drives mutmut 3 one module at a time (settings: ``scripts/mutation.toml``), each in its own
scratch copy of the tree, ``.mutation/<module>/`` (git-ignored), whose pyproject.toml gets that
module's ``[tool.mutmut]`` table (the files to mutate, the tests that exercise them):

    python scripts/mutation.py list                      # generate the mutants, count them per module
    python scripts/mutation.py run samplers              # every mutant of one module
    python scripts/mutation.py run store --sample 150 --seed 18   # a seeded uniform sample of them
    python scripts/mutation.py run curation --baseline  # without tests/test_mutation_kills_*.py
    python scripts/mutation.py report [--json out.json]  # killed / total per module from the last runs
    python scripts/mutation.py survivors samplers        # the diff of each surviving mutant

``scripts/mutation`` is the shell wrapper that runs this under ``nice -n 19``; mutmut runs with
one worker, never more (the machine is shared). ``run`` copies the tree afresh each time (so new
tests are picked up; mutmut keeps results only for mutants it is not asked to rerun). A sample is
drawn with ``random.Random(seed).sample`` from the sorted mutant names of the module, so the same
seed on the same code draws the same mutants; the drawn names are written to
``.mutation/<module>/sample.txt`` and ``report`` counts exactly those.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / ".mutation"
CONFIG = tomllib.loads((ROOT / "scripts" / "mutation.toml").read_text())
MODULES = {name: m["only_mutate"] for name, m in CONFIG["modules"].items()}
COPY = ["ldp_data", "ldp_models", "tests", "recipes", "schemas"]  # what the tests read from the tree

# mutmut's exit-code classes (mutmut.stats.status_by_exit_code), folded into what the report counts
_STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
           36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout",
           -11: "segfault", -9: "segfault", None: "not checked"}


def _env() -> dict[str, str]:
    # the tests must import the mutated copy (mutants/), never this tree
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


# mutmut's run with two changes for a shared, loaded machine at nice 19:
# * no "clean tests" pass: every run here collects fresh test statistics first, which runs the
#   same tests unmutated and stops unless they all pass, so a second unmutated pass only doubles
#   the set-up cost;
# * its wall-clock limit per mutant ((test seconds + timeout_constant) x timeout_multiplier)
#   becomes 100 x that + 10 minutes: a starved process is not a hung one (at nice 19 a mutant
#   got 1-4 % of a core, and every mutant "timed out"). The CPU-time limit (RLIMIT_CPU,
#   2 x that product) still stops a mutant that loops.
_RUN = ("import sys; import mutmut.__main__ as m; from mutmut.workers import isolation as iso; "
        "iso.ForkRunner.run_clean_tests = iso.ForkServerRunner.run_clean_tests = lambda self, tests: 0; "
        "_reg = iso.register_timeout; "
        "iso.register_timeout = lambda pid, timeout_s: _reg(pid, timeout_s * 100 + 600); "
        "sys.argv = ['mutmut', *sys.argv[1:]]; m.cli()")


def _mutmut(module: str, *args: str) -> int:
    if args and args[0] == "run":
        return subprocess.call([sys.executable, "-c", _RUN, *args], cwd=WORK / module, env=_env())
    exe = Path(sys.executable).with_name("mutmut")
    return subprocess.call([str(exe), *args], cwd=WORK / module, env=_env())


def _toml_list(xs: list[str]) -> str:
    return "[" + ", ".join(json.dumps(x) for x in xs) + "]"


def prepare(module: str, baseline: bool = False) -> Path:
    """A fresh copy of the tree for ``module`` with its [tool.mutmut] table; mutmut's own
    mutants/ (its mutants and recorded results) is kept."""
    d = WORK / module
    d.mkdir(parents=True, exist_ok=True)
    for name in COPY:
        if (d / name).exists():
            shutil.rmtree(d / name)
        shutil.copytree(ROOT / name, d / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    m = CONFIG["modules"][module]
    tests = [t for t in m["tests"] if (ROOT / t).exists()]
    if baseline:  # the score before the tests written against the survivors
        tests = [t for t in tests if not Path(t).name.startswith("test_mutation_kills_")]
    common = CONFIG["common"]
    table = ["[tool.mutmut]", 'source_paths = ["ldp_data"]', f"only_mutate = {_toml_list(m['only_mutate'])}",
             'also_copy = ["ldp_models", "recipes", "schemas"]',
             f"pytest_add_cli_args_test_selection = {_toml_list(tests)}",
             f"pytest_add_cli_args = {_toml_list(common['pytest_add_cli_args'])}",
             f"timeout_multiplier = {common['timeout_multiplier']}", f"timeout_constant = {common['timeout_constant']}",
             f"process_isolation = {json.dumps(common['process_isolation'])}",
             f"use_git_change_detection = {str(common['use_git_change_detection']).lower()}"]
    text = (ROOT / "pyproject.toml").read_text()
    (d / "pyproject.toml").write_text(text + "\n# written by scripts/mutation.py for " + module + "\n"
                                      + "\n".join(table) + "\n")
    return d


def _meta_files(module: str) -> list[Path]:
    base = WORK / module / "mutants"
    return sorted(f for pat in MODULES[module] for f in base.glob(pat + ".meta"))


def mutant_results(module: str) -> dict[str, int | None]:
    """Every mutant of ``module`` -> its last exit code (None: not run yet)."""
    out: dict[str, int | None] = {}
    for meta in _meta_files(module):
        if meta.exists():
            out.update(json.loads(meta.read_text())["exit_code_by_key"])
    return out


def generate(module: str, baseline: bool = False) -> None:
    """Write mutants/ (mutmut's copy of the tree with every mutant in it) without running tests."""
    code = ("import sys, mutmut.__main__ as m; from pathlib import Path; Path('mutants').mkdir(exist_ok=True); "
            "m.set_mutant_under_test('mutant_generation'); m.copy_src_dir(); m.copy_also_copy_files(); "
            "m.setup_source_paths(); m.create_mutants(1)")
    prepare(module, baseline)
    subprocess.run([sys.executable, "-c", code], cwd=WORK / module, env=_env(), check=True,
                   stdout=subprocess.DEVNULL)


def chosen(module: str) -> list[str]:
    """The mutants the last ``run`` of ``module`` covered (its sample, or all of them)."""
    f = WORK / module / "sample.txt"
    names = sorted(mutant_results(module))
    if f.exists():
        picked = set(f.read_text().split())
        return [n for n in names if n in picked]
    return names


def cmd_list(a: argparse.Namespace) -> int:
    for module in a.modules or MODULES:
        generate(module)
        print(f"{module:10s} {len(mutant_results(module)):6d} mutants")
    return 0


def _selection(module: str) -> list[str] | None:
    """The test files the module's scratch pyproject.toml selects (those of its last run)."""
    f = WORK / module / "pyproject.toml"
    if not f.exists():
        return None
    return tomllib.loads(f.read_text()).get("tool", {}).get("mutmut", {}).get("pytest_add_cli_args_test_selection")


def _carry_stats(module: str, before: list[str] | None, now: list[str] | None) -> bool:
    """``--keep-stats`` after test files were added to the selection (e.g. the kill tests, after
    a ``--baseline`` run): mutmut throws its statistics away whenever the selection changes, and
    collecting them again costs a pass over every selected test. The statistics of the files
    kept are still right (the code and those files unchanged: the caller's promise), so the
    recorded selection is moved to the new one; mutmut then finds the added files' tests new and
    collects statistics for those only (its incremental mode). False: the selection lost a file."""
    stats = WORK / module / "mutants" / "mutmut-stats.json"
    if before == now or before is None or now is None or not stats.exists():
        return True
    if not set(before) <= set(now):
        return False
    data = json.loads(stats.read_text())
    fingerprint = data.get("config_fingerprint") or {}
    fingerprint["test_selection"] = hashlib.sha256(repr(tuple(now)).encode()).hexdigest()[:12]  # mutmut's hash
    data["config_fingerprint"] = fingerprint
    stats.write_text(json.dumps(data))
    print(f"{module}: kept the test statistics; mutmut collects them for the added "
          f"{', '.join(sorted(set(now) - set(before)))} only")
    return True


def cmd_run(a: argparse.Namespace) -> int:
    before = _selection(a.module)
    generate(a.module, a.baseline)
    if a.keep_stats and not _carry_stats(a.module, before, _selection(a.module)):
        print(f"{a.module}: --keep-stats: the test selection lost files since the last run; run without it",
              file=sys.stderr)
        return 1
    results = mutant_results(a.module)
    if not results:
        print(f"no mutants for {a.module}", file=sys.stderr)
        return 1
    if a.only:  # rerun part of the recorded set (e.g. its survivors, after new tests); the set stays
        wanted = set(a.only.split(","))
        names = [n for n in chosen(a.module) if n in wanted or _STATUS.get(results[n], "suspicious") in wanted]
        print(f"{a.module}: rerunning {len(names)} recorded mutants ({a.only})")
        if not names:
            return 0
    elif a.names:  # exactly a recorded set (e.g. an earlier run's sample.txt, after the code moved on)
        listed = Path(a.names).read_text().split()
        unknown = [n for n in listed if n not in results]
        if unknown:
            print(f"{a.names}: {len(unknown)} of its mutants are not in {a.module} now, e.g. {unknown[0]}",
                  file=sys.stderr)
            return 1
        names = sorted(set(listed))
        print(f"{a.module}: the {len(names)} mutants listed in {a.names}")
        (WORK / a.module / "sample.txt").write_text("\n".join(names) + "\n")
    else:
        names = sorted(results)
        if a.sample and a.sample < len(names):
            names = sorted(random.Random(a.seed).sample(names, a.sample))
            print(f"{a.module}: a seeded uniform sample of {len(names)} of {len(results)} mutants (seed {a.seed})")
        else:
            print(f"{a.module}: all {len(names)} mutants")
        (WORK / a.module / "sample.txt").write_text("\n".join(names) + "\n")
    if not a.keep_stats:  # fresh test statistics every run: the test selection may have changed
        (WORK / a.module / "mutants" / "mutmut-stats.json").unlink(missing_ok=True)
    return _mutmut(a.module, "run", "--max-children", "1", *names)


def summarize(module: str) -> dict[str, object]:
    res = mutant_results(module)
    names = chosen(module)
    counts = Counter(_STATUS.get(res[n], "suspicious") for n in names)
    tested = sum(v for k, v in counts.items() if k not in ("not checked", "skipped"))
    dead = counts["killed"] + counts["timeout"] + counts["segfault"]
    return {"module": module, "mutants_in_module": len(res), "counted": len(names), "tested": tested,
            "killed": counts["killed"], "timeout": counts["timeout"], "segfault": counts["segfault"],
            "survived": counts["survived"], "no_tests": counts["no tests"], "suspicious": counts["suspicious"],
            "not_checked": counts["not checked"],
            "score": round(100 * dead / tested, 1) if tested else None}


def cmd_report(a: argparse.Namespace) -> int:
    rows = [summarize(m) for m in MODULES if (WORK / m / "mutants").exists()]
    print(f"{'module':10s} {'in module':>9s} {'counted':>7s} {'killed':>6s} {'timeout':>7s} {'survived':>8s} "
          f"{'no tests':>8s} {'other':>5s} {'score':>6s}")
    for r in rows:
        other = r["segfault"] + r["suspicious"] + r["not_checked"]
        score = "-" if r["score"] is None else f"{r['score']}%"
        print(f"{r['module']:10s} {r['mutants_in_module']:9d} {r['counted']:7d} {r['killed']:6d} {r['timeout']:7d} "
              f"{r['survived']:8d} {r['no_tests']:8d} {other:5d} {score:>6s}")
    print("score = (killed + timeout + segfault) / (counted - not checked); a 'no tests' mutant counts as alive")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


def cmd_survivors(a: argparse.Namespace) -> int:
    res = mutant_results(a.module)
    for n in chosen(a.module):
        if _STATUS.get(res[n], "suspicious") in ("survived", "no tests", "suspicious"):
            print(f"# {n}: {_STATUS.get(res[n], 'suspicious')}")
            if a.diff:
                _mutmut(a.module, "show", n)
            else:
                print(n)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("list", help="generate mutants; count them per module")
    g.add_argument("modules", nargs="*", choices=[*sorted(MODULES), []])
    g.set_defaults(fn=cmd_list)
    r = sub.add_parser("run", help="mutation-test one module")
    r.add_argument("module", choices=sorted(MODULES))
    r.add_argument("--sample", type=int, default=0, help="test a seeded uniform sample of N mutants (0: all)")
    r.add_argument("--seed", type=int, default=18)
    r.add_argument("--names", default="", metavar="FILE",
                   help="test exactly the mutants named in FILE, one a line (e.g. a sample recorded "
                   "before the module changed, whose seed now draws other mutants)")
    r.add_argument("--only", default="", help="rerun only the recorded mutants with this status "
                   "(e.g. survived), or these comma-separated names")
    r.add_argument("--baseline", action="store_true",
                   help="leave out tests/test_mutation_kills_*.py (the score before them)")
    r.add_argument("--keep-stats", action="store_true",
                   help="reuse the last run's test statistics (only when the code and the tests then selected are "
                   "unchanged since; test files added to the selection get theirs collected alone)")
    r.set_defaults(fn=cmd_run)
    p = sub.add_parser("report", help="score per module from the recorded runs")
    p.add_argument("--json", default="")
    p.set_defaults(fn=cmd_report)
    s = sub.add_parser("survivors", help="list the live mutants of a module")
    s.add_argument("module", choices=sorted(MODULES))
    s.add_argument("--diff", action="store_true", help="show each one's diff")
    s.set_defaults(fn=cmd_survivors)
    a = ap.parse_args()
    return a.fn(a)


if __name__ == "__main__":
    raise SystemExit(main())
