#!/usr/bin/env bash
# Download the wheels bench/gpu.sh installs offline: bench/gpu-requirements.txt and their
# dependencies, for CPython 3.12 on manylinux x86_64, binary wheels only, torch excluded (the GPU
# machine has its own). Run it here (with network); bench/.gpu-wheels is git-ignored, carry it
# to the GPU machine with the checkout.
#
#   bash bench/gpu_wheels.sh                   # into bench/.gpu-wheels
#   bash bench/gpu_wheels.sh --dest DIR --python-version 3.12
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
dest="$here/.gpu-wheels"
pyver="3.12"
pip=(python3 -m pip)
[ -x "$root/.venv/bin/python" ] && pip=("$root/.venv/bin/python" -m pip)
while [ $# -gt 0 ]; do
  case "$1" in
    --dest) dest="$2"; shift 2 ;;
    --python-version) pyver="$2"; shift 2 ;;
    -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
    *) echo "gpu_wheels.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
mkdir -p "$dest"
# manylinux2014 (= manylinux_2_17) and manylinux_2_28: the tags current wheels use on x86_64
"${pip[@]}" download --only-binary=:all: --python-version "$pyver" --implementation cp \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
  -c "$root/constraints.txt" -r "$here/gpu-requirements.txt" -d "$dest"
if ls "$dest" | grep -qi '^torch-'; then
  echo "gpu_wheels.sh: a torch wheel was pulled in; the GPU machine must use its own torch" >&2
  exit 1
fi
echo "gpu_wheels.sh: $(ls "$dest"/*.whl | wc -l) wheels, $(du -sh "$dest" | cut -f1), in $dest"
