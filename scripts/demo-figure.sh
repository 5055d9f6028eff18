#!/usr/bin/env bash
# docs/demo-archive.png, the README's picture: the archive that `make demo`
# ends with (MAP-Elites on hopper_uni, seed 1), drawn by `ccqd report`.
# Runs the demo first unless runs/demo already holds its finished archive.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
scripts/provision-mujoco.sh >/dev/null
cargo build --workspace --bins
if [ ! -f runs/demo/archive.msgpack ]; then
  target/debug/ccqd demo --out runs/demo
fi
target/debug/ccqd report runs/demo
cp runs/demo/report/archive.png docs/demo-archive.png
echo "wrote docs/demo-archive.png (from runs/demo/report/archive.png)"
