#!/usr/bin/env bash
# What ccqd-optimizer's `avx512` feature (gemm's AVX-512 microkernels) buys
# on this machine: the training bench built without it (the default: AVX2
# kernels, the same digits on every x86-64 machine with AVX2) and with it,
# run alternately in one invocation; per training part and setting, the
# median training seconds of each and the ratio avx512 / default. On a CPU
# without AVX-512 both run the same kernels.
# Usage: scripts/training-avx512.sh [ROUNDS (default 3)]
# Both builds share target/ (cargo keeps each feature set's artifacts apart).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rounds=${1:-3}
. "$root/scripts/training-alternate.sh"
grep -qw avx512f /proc/cpuinfo || echo "note: this CPU has no AVX-512; both builds run gemm's AVX2 kernels" >&2
default=$(training_bench "$root")
avx512=$(training_bench "$root" --features avx512)
alternate_training "$rounds" "default" "$default" "avx512" "$avx512"
