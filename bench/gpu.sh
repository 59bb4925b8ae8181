#!/usr/bin/env bash
# GPU readiness in one go, on a single-GPU machine with Python 3.12 + PyTorch (CUDA) and nothing
# else of this project's, without network: install the carried wheels (bench/.gpu-wheels, made
# by bench/gpu_wheels.sh) into a local target folder with `pip install --no-index`, then run
# bench/bench_gpu.py (paper-size VAE / planner / IDM training steps/s with and without bf16,
# TF32, channels-last and torch.compile; sampler throughput; LDP chunk latency DDPM-100 vs
# DDIM-10) under a time limit, printing the figures and writing JSON.
#
#   bash bench/gpu.sh                          # figures in bench/out/gpu.json
#   bash bench/gpu.sh --dry-run                # say what it would do, change nothing
#   bash bench/gpu.sh --install-only --target /tmp/t
#   bash bench/gpu.sh -- --device cpu --smoke  # arguments after -- go to bench_gpu.py
#
# Options: --wheels DIR (default bench/.gpu-wheels), --target DIR (default bench/.gpu-site),
# --python PY (default python3), --json OUT, --time-limit S (default 570), --install-only,
# --dry-run. Environment: the same options as GPU_WHEELS, GPU_TARGET, PYTHON.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
wheels="${GPU_WHEELS:-$here/.gpu-wheels}"
target="${GPU_TARGET:-$here/.gpu-site}"
py="${PYTHON:-python3}"
json="$here/out/gpu.json"
limit=570
dry=0
install_only=0
bench_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --wheels) wheels="$2"; shift 2 ;;
    --target) target="$2"; shift 2 ;;
    --python) py="$2"; shift 2 ;;
    --json) json="$2"; shift 2 ;;
    --time-limit) limit="$2"; shift 2 ;;
    --dry-run) dry=1; shift ;;
    --install-only) install_only=1; shift ;;
    --) shift; bench_args=("$@"); break ;;
    -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
    *) echo "gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
fail() { echo "gpu.sh: $*" >&2; exit 2; }
say() { echo "gpu.sh: $*"; }

command -v "$py" >/dev/null 2>&1 || fail "no Python interpreter '$py' (pass --python)"
pyver="$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
shopt -s nullglob
whl=("$wheels"/*.whl)
[ ${#whl[@]} -gt 0 ] || fail "no wheels in $wheels: run bench/gpu_wheels.sh where there is network, and carry the folder"
tags="$(printf '%s\n' "${whl[@]##*/}" | grep -o 'cp3[0-9]*' | sort -u | tr '\n' ' ')"
want="cp${pyver/./}"
if [ -n "$tags" ] && ! grep -qw "$want" <<<"$tags"; then
  fail "the wheels in $wheels are for ${tags% } but $py is Python $pyver (rerun bench/gpu_wheels.sh --python-version $pyver)"
fi
torch_line="$("$py" -c 'import torch; print(torch.__version__, "cuda" if torch.cuda.is_available() else "no-cuda")' 2>/dev/null)" \
  || fail "$py cannot import torch: this script expects a machine with PyTorch installed"
# keep the machine's numpy when it has one (its torch was built against it)
skip_numpy=0
"$py" -c 'import numpy' 2>/dev/null && skip_numpy=1
install=()
for w in "${whl[@]}"; do
  case "${w##*/}" in
    torch-*) continue ;;
    numpy-*) [ $skip_numpy = 1 ] && continue ;;
  esac
  install+=("$w")
done
stamp="$target/.installed-from"
sig="$(printf '%s\n' "${install[@]##*/}" | sort | tr '\n' ' ')"
say "python $pyver ($py), torch $torch_line; ${#install[@]} wheels from $wheels -> $target" \
    "$([ $skip_numpy = 1 ] && echo '(numpy: the machine'"'"'s own)')"
if [ $dry = 1 ]; then
  say "would run: $py -m pip install --no-index --no-deps --target $target <${#install[@]} wheels>"
  say "would run: PYTHONPATH=$root:$target timeout $limit $py bench/bench_gpu.py --json $json ${bench_args[*]:-}"
  exit 0
fi
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sig" ]; then
  say "already installed in $target"
else
  rm -rf "$target"
  mkdir -p "$target"
  if "$py" -m pip --version >/dev/null 2>&1; then
    # the wheel folder is the resolved closure (gpu_wheels.sh), so --no-deps installs it whole
    "$py" -m pip install --quiet --no-index --no-deps --disable-pip-version-check --target "$target" "${install[@]}"
  else
    say "no pip for $py: unpacking the wheels (they are zip files) into $target"
    "$py" - "$target" "${install[@]}" <<'PYEOF'
import sys, zipfile
for w in sys.argv[2:]:
    zipfile.ZipFile(w).extractall(sys.argv[1])
PYEOF
  fi
  echo "$sig" > "$stamp"
fi
PYTHONPATH="$root:$target${PYTHONPATH:+:$PYTHONPATH}" "$py" -c '
import ldp_data.samplers, ldp_data.store, ldp_models, numpy, zarr, pydantic
print("gpu.sh: imports ok (numpy", numpy.__version__ + ", zarr", zarr.__version__ + ", pydantic", pydantic.__version__ + ")")'
[ $install_only = 1 ] && exit 0
mkdir -p "$(dirname "$json")"
cd "$root"
set +e
PYTHONPATH="$root:$target${PYTHONPATH:+:$PYTHONPATH}" timeout "$limit" "$py" bench/bench_gpu.py --json "$json" "${bench_args[@]}"
rc=$?
set -e
[ $rc = 124 ] && fail "bench_gpu.py ran past --time-limit $limit s (the parts it finished are in $json)"
[ $rc = 0 ] && say "figures in $json"
exit $rc
