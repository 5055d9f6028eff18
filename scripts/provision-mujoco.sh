#!/usr/bin/env bash
# Provisions libmujoco 3.17.0 (the version mujoco-rs 7 binds) into .mujoco/ at
# the repo root. Debian has no package for it, so the library is taken from the
# PyPI wheel `mujoco==3.17.0`. Idempotent: does nothing when already present.
# Prints the absolute directory on stdout (for MUJOCO_DYNAMIC_LINK_DIR).
set -euo pipefail
version=3.17.0
root=$(cd "$(dirname "$0")/.." && pwd)
dir="$root/.mujoco"
lib="$dir/libmujoco.so.$version"
if [ -f "$lib" ] && [ -L "$dir/libmujoco.so" ]; then
  echo "$dir"
  exit 0
fi
pip_cmd=""
for p in "python3 -m pip" "pip3" "pip"; do
  if $p --version >/dev/null 2>&1; then pip_cmd=$p; break; fi
done
if [ -z "$pip_cmd" ]; then
  echo "provision-mujoco: no pip found (need python3 -m pip, pip3 or pip to fetch the mujoco==$version wheel)" >&2
  exit 1
fi
if ! command -v unzip >/dev/null 2>&1 && ! command -v python3 >/dev/null 2>&1; then
  echo "provision-mujoco: need unzip or python3 to unpack the wheel" >&2
  exit 1
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if ! $pip_cmd download --quiet --no-deps --only-binary=:all: "mujoco==$version" -d "$tmp" >"$tmp/pip.log" 2>&1; then
  echo "provision-mujoco: could not download mujoco==$version from PyPI ($(tail -n 1 "$tmp/pip.log"))" >&2
  exit 1
fi
wheel=$(ls "$tmp"/mujoco-"$version"-*.whl | head -n 1)
mkdir -p "$dir"
if command -v unzip >/dev/null 2>&1; then
  unzip -q -o -j "$wheel" "mujoco/libmujoco.so.$version" -d "$tmp/x"
else
  python3 -c 'import sys, zipfile; z = zipfile.ZipFile(sys.argv[1]); open(sys.argv[3], "wb").write(z.read(sys.argv[2]))' \
    "$wheel" "mujoco/libmujoco.so.$version" "$tmp/x.so" && mkdir -p "$tmp/x" && mv "$tmp/x.so" "$tmp/x/libmujoco.so.$version"
fi
mv "$tmp/x/libmujoco.so.$version" "$lib"
ln -sfn "libmujoco.so.$version" "$dir/libmujoco.so"
ln -sfn "libmujoco.so.$version" "$dir/libmujoco.so.3"
echo "provision-mujoco: installed $lib" >&2
echo "$dir"
