#!/usr/bin/env bash
# Builds the CUDA variant of the optimizer (`--features cuda`) on any x86-64
# Linux host, GPU or not: CUDA 13.0's compiler and libraries come from
# scripts/provision-cuda.sh, and the outputs go to target/cuda/, apart from
# the default build's. Then packs what scripts/check-cuda.sh runs on a GPU
# host into .cuda-check/ (CONTRIBUTING.md, "The CUDA path"):
#
#   optimizer-tests   the optimizer's unit tests (the CUDA ones are --ignored)
#   generation-bench  the generation bench (BENCH_DEVICE=cuda adds its table)
#
# (about 50 MB stripped). The `ccqd` binary itself is target/cuda/release/ccqd.
#
# CUDA_COMPUTE_CAP picks the kernels' target (default 90: the H100 and H200).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cuda=$("$root/scripts/provision-cuda.sh")
export CUDA_HOME="$cuda" PATH="$cuda/bin:$PATH"
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
export CARGO_TARGET_DIR="$root/target/cuda"
mkdir -p "$CARGO_TARGET_DIR"
cd "$root"
cargo build --release -p ccqd-optimizer --features cuda --bin ccqd --lib --tests \
  --bench generation --message-format=json-render-diagnostics >"$CARGO_TARGET_DIR/artifacts.json"
out="$root/.cuda-check"
rm -rf "$out"
mkdir -p "$out"
python3 - "$CARGO_TARGET_DIR/artifacts.json" "$out" <<'EOF'
import json, shutil, sys
# (kind, name, built as a test harness): the name packed.
names = {("lib", "ccqd_optimizer", True): "optimizer-tests",
         ("bench", "generation", True): "generation-bench"}
found = {}
for line in open(sys.argv[1]):
    m = json.loads(line)
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    key = (m["target"]["kind"][0], m["target"]["name"], m["profile"]["test"])
    if key in names:
        found[names[key]] = m["executable"]
missing = sorted(set(names.values()) - set(found))
if missing:
    sys.exit(f"build-cuda: no executable for {missing}")
for name, path in found.items():
    shutil.copy(path, f"{sys.argv[2]}/{name}")
EOF
strip "$out"/*
cp "$root/scripts/check-cuda.sh" "$out/"
du -sh "$out"/* >&2
echo "build-cuda: packed $out (carry it to a GPU host; scripts/check-cuda.sh runs it)" >&2
