#!/usr/bin/env bash
# Seconds per generation of PGA-ME and CCQD on hopper_uni at the cpu preset,
# this checkout beside an earlier commit, runs alternated in one invocation
# (the machine's speed drifts): the median over rounds of each run's median
# generation time (generations 2..N, as scripts/generation-times.sh), and
# the ratio ours / REV.
# Usage: scripts/generation-times-vs-rev.sh REV [ROUNDS (default 3)] [GENERATIONS (default 6)]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rev=${1:?usage: scripts/generation-times-vs-rev.sh REV [ROUNDS] [GENERATIONS]}
rounds=${2:-3}
gens=${3:-6}
. "$root/scripts/rev-build.sh"
rev_tree "$rev"
(cd "$REV_TREE" && CARGO_TARGET_DIR="$REV_TARGET" cargo build --release --workspace --bins --quiet)
(cd "$root" && cargo build --release --workspace --bins --quiet)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for algo in pga-me ccqd; do
    for r in $(seq "$rounds"); do
        for side in rev this; do
            bin="$root/target/release/ccqd"
            [ "$side" = rev ] && bin="$REV_TARGET/release/ccqd"
            # From a neutral directory: each binary starts its own env server beside it.
            (cd "$out" && RUST_LOG=warn "$bin" run --preset cpu --task hopper_uni --algo "$algo" --seed 1 \
                --budget 1e9 --set "max_generations=$gens" --out "$out/$algo-$side-$r" >/dev/null)
        done
    done
done
python3 - "$out" "$rounds" "$REV_SHA" <<'PY'
import csv, statistics, sys
out, rounds, sha = sys.argv[1], int(sys.argv[2]), sys.argv[3]
def per_gen(path):
    w = [float(r["wall_s"]) for r in csv.DictReader(open(path))]
    return statistics.median(b - a for a, b in zip(w, w[1:]))
print(f"| algo | preset | {sha}: s / generation | this checkout: s / generation | this / {sha} |")
print("|---|---|---|---|---|")
for algo in ["pga-me", "ccqd"]:
    o = statistics.median(per_gen(f"{out}/{algo}-rev-{r}/metrics.csv") for r in range(1, rounds + 1))
    n = statistics.median(per_gen(f"{out}/{algo}-this-{r}/metrics.csv") for r in range(1, rounds + 1))
    print(f"| {algo} | cpu | {o:.2f} | {n:.2f} | {n / o:.2f} |")
print(f"hopper_uni, seed 1; medians over {rounds} alternated runs of each side's median generation time (generations 2..N)")
PY
