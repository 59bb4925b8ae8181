"""Kill -9 a new store's first ingest at spread-out moments; check every store opens and reruns.

For each trial: start ``ldp-data ingest robomimic FILE --store NEW`` in a fresh process, SIGKILL
it after a delay drawn evenly over the first second after the store starts to be created (the
moment its directory, or its hidden build directory, appears: polled every millisecond; every
other trial within its first 60 ms, while the store's own files are being written), then
check that the path is either absent or a store that opens, and that rerunning the same ingest
succeeds and ends with exactly the file's episode count.

    python scripts/kill_first_ingest.py --trials 50
    python scripts/kill_first_ingest.py --trials 10 --code OTHER_CHECKOUT   # the same loop on other code

Prints one line per trial and a final JSON summary; exits 1 if any store failed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ldp_data", *args]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--demos", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=float, default=1.0, help="seconds after creation starts to kill within")
    ap.add_argument("--code", default=str(ROOT), help="checkout whose ldp_data runs the ingests (default: this one)")
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from ldp_data.errors import LdpError
    from ldp_data.store import Store
    from ldp_data.testing.synthetic import write_robomimic

    env = dict(os.environ, PYTHONPATH=a.code + os.pathsep + os.environ.get("PYTHONPATH", ""))
    os.chdir(a.code)  # `python -m ldp_data` imports from the working directory first
    rng = random.Random(a.seed)
    with tempfile.TemporaryDirectory() as tmp:
        src = write_robomimic(Path(tmp) / "demo.hdf5", n_demos=a.demos, length=30, image_size=84)
        ref = Path(tmp) / "ref.zarr"
        t0 = time.monotonic()
        proc = subprocess.Popen(_cli("ingest", "robomimic", str(src), "--store", str(ref)), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_create = None
        while proc.poll() is None:
            if t_create is None and (ref.exists() or any(Path(tmp).glob(".ref.zarr.ldp-new-*"))):
                t_create = time.monotonic() - t0
            time.sleep(0.002)
        full = time.monotonic() - t0
        if proc.returncode != 0:
            raise SystemExit("the reference ingest failed")
        t_create = t_create if t_create is not None else 0.0
        print(f"one uninterrupted ingest: {full:.2f} s; the store starts to be created at {t_create:.2f} s",
              flush=True)
        counts = {"absent": 0, "opened": 0, "completed": 0, "failed": 0}
        partial_eps = []
        for trial in range(a.trials):
            store = Path(tmp) / f"s{trial}.zarr"
            # every other trial lands in the first 60 ms, where the store's own files are written
            delay = rng.uniform(0.0, 0.06) if trial % 2 else rng.uniform(0.0, a.window)
            proc = subprocess.Popen(_cli("ingest", "robomimic", str(src), "--store", str(store)), env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            while proc.poll() is None and not (store.exists() or any(Path(tmp).glob(f".{store.name}.ldp-new-*"))):
                time.sleep(0.001)
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            rc = proc.wait()
            state, problem = "absent", ""
            if rc == 0:
                state = "completed"
            if store.exists():
                try:
                    with Store.open(store) as st:
                        partial_eps.append(st.n_episodes)
                    state = state if state == "completed" else "opened"
                except LdpError as exc:
                    state, problem = "failed", f"does not open: {exc}"
            if state != "failed":
                rerun = subprocess.run(_cli("ingest", "robomimic", str(src), "--store", str(store)),
                                       env=env, capture_output=True, text=True)
                if rerun.returncode != 0:
                    state, problem = "failed", f"rerun failed: {rerun.stderr.strip()[-300:]}"
                else:
                    with Store.open(store) as st:
                        if st.n_episodes != a.demos:
                            state, problem = "failed", f"rerun ended with {st.n_episodes} episodes, not {a.demos}"
            leftovers = [p.name for p in Path(tmp).glob(f".{store.name}.ldp-new-*")]
            counts[state] += 1
            print(f"trial {trial:3d}: kill {delay:5.3f} s after creation began -> {state}"
                  f"{' ' + problem if problem else ''}{' (build dirs: ' + str(leftovers) + ')' if leftovers else ''}",
                  flush=True)
        summary = {"trials": a.trials, "full_ingest_s": round(full, 2), "create_at_s": round(t_create, 2),
                   "window_s": a.window, **counts,
                   "episodes_seen_after_kill": sorted(set(partial_eps))}
        print(json.dumps(summary))
        return 1 if counts["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
