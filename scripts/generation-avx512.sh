#!/usr/bin/env bash
# What ccqd-optimizer's `avx512` feature (gemm's AVX-512 microkernels) buys
# on one generation's training part of PGA-ME and CCQD at the cpu preset:
# the generation bench (optimizer/benches/generation.rs) built without it
# (the default: AVX2 kernels, the same digits on every x86-64 machine with
# AVX2) and with it, run alternately ROUNDS times, one measured generation
# each (BENCH_GENERATIONS=1, the stacked table left out: BENCH_STACKED=0).
# Per algorithm: the median training seconds of each build, the ratio
# avx512 / default, and each build's training GFLOP/s over its own matmul
# ceiling (measured in the same run; the AVX-512 one is higher). On a CPU
# without AVX-512 both run the same kernels.
# Usage: scripts/generation-avx512.sh [ROUNDS (default 3)]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rounds=${1:-3}
[ "$rounds" -ge 1 ] || { echo "generation-avx512: ROUNDS must be at least 1" >&2; exit 1; }
. "$root/scripts/training-alternate.sh"
grep -qw avx512f /proc/cpuinfo || echo "note: this CPU has no AVX-512; both builds run gemm's AVX2 kernels" >&2
default=$(bench_executable "$root" generation)
avx512=$(bench_executable "$root" generation --features avx512)
for exe in "$default" "$avx512"; do
    [ -x "$exe" ] || { echo "generation-avx512: a generation bench did not build ('$exe')" >&2; exit 1; }
done
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for r in $(seq "$rounds"); do
    BENCH_GENERATIONS=1 BENCH_STACKED=0 "$default" >"$out/default-$r.txt"
    BENCH_GENERATIONS=1 BENCH_STACKED=0 "$avx512" >"$out/avx512-$r.txt"
done
python3 - "$out" "$rounds" <<'PY'
import re, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
def table(path):
    """{algo: (training s, / ceiling)} of the bench's first table, and the run's ceiling."""
    lines = [l.strip() for l in open(path)]
    head = next((i for i, l in enumerate(lines) if l.startswith("| algo |")), None)
    m = next((re.search(r"median (\d+) GFLOP/s", l) for l in lines if l.startswith("ceiling:")), None)
    if head is None or m is None:
        sys.exit(f"generation-avx512: no table in {path}")
    cells = lambda l: [c.strip() for c in l.strip("|").split("|")]
    s, c = cells(lines[head]).index("training s"), cells(lines[head]).index("/ ceiling")
    rows = {}
    for l in lines[head + 2:]:  # after the header and its rule
        if not l.startswith("|"):
            break
        r = cells(l)
        rows[r[0]] = (float(r[s]), float(r[c]))
    return rows, float(m.group(1))
runs = {b: [table(f"{out}/{b}-{r}.txt") for r in range(1, rounds + 1)] for b in ("default", "avx512")}
med = lambda xs: statistics.median(xs)
print("| algo | default: training s | avx512: training s | avx512 / default | default: / ceiling | avx512: / ceiling |")
print("|---|---|---|---|---|---|")
for algo in runs["default"][0][0]:
    d = med(t[algo][0] for t, _ in runs["default"])
    a = med(t[algo][0] for t, _ in runs["avx512"])
    dc = med(t[algo][1] for t, _ in runs["default"])
    ac = med(t[algo][1] for t, _ in runs["avx512"])
    print(f"| {algo} | {d:.2f} | {a:.2f} | {a / d:.2f} | {dc:.2f} | {ac:.2f} |")
print(f"medians of {rounds} alternated runs of each build (one generation each); "
      f"matmul ceiling: default {med(c for _, c in runs['default']):.0f}, avx512 {med(c for _, c in runs['avx512']):.0f} GFLOP/s")
PY
