#!/usr/bin/env bash
# Stage Ray for `gpu_session.sh scale` as one tarball of < 64 MiB: .device/ray/ray-site.tar.xz
# (ray's wheel alone is ~80 MB). It holds ray, without the libraries the render does not use
# (jars, rllib, serve, llm, tune, train, workflow), and the packages ray needs that the GPU
# machine's image lacks (jsonschema and its three dependencies; device/KINDS.md lists the rest).
# Usage, from the project root, on this (GPU-less) machine:  bash benchmarks/stage_ray.sh
# Then, on the device, in a call after warp is installed (gpu_session.sh scale unpacks it):
#   carry [".device/ray"]:  export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh scale
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
ver=${RAY_VERSION:-2.61.0}
out=.device/ray
if [ -f "$out/VERSION" ] && [ "$(cat "$out/VERSION")" = "$ver" ]; then echo "already staged: ray $ver"; exit 0; fi
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$tmp/whl" "ray==$ver" jsonschema jsonschema-specifications referencing rpds-py 2>&1 | grep -v WARNING || true
mkdir -p "$tmp/site"
for w in "$tmp"/whl/*.whl; do python3 -m zipfile -e "$w" "$tmp/site"; done
rm -rf "$tmp"/site/ray/{jars,rllib,serve,llm,tune,train,workflow}
# a wheel unpacked by zipfile loses its modes: Ray starts gcs_server and raylet as programs
find "$tmp/site/ray/core" -type f \( -name '*.so' -o ! -name '*.*' \) -exec chmod +x {} +
mkdir -p "$out"
tar -C "$tmp/site" -c . | xz -T0 -9 > "$out/ray-site.tar.xz"
echo "$ver" > "$out/VERSION"
du -sh "$out"
