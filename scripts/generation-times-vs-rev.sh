#!/usr/bin/env bash
# Seconds per generation of PGA-ME and CCQD on hopper_uni at the cpu preset,
# this checkout beside an earlier commit, runs alternated in one invocation
# (the machine's speed drifts): the median over rounds of each run's median
# generation time (generations 2..N, as scripts/generation-times.sh), and
# the ratio ours / REV.
# With CANDLE_FIRST_GRAD=1, a third side runs beside them: this checkout's
# HEAD on a candle-core with the first-gradient fix (scripts/candle-first-grad.sh),
# with its ratios to both.
# Usage: [CANDLE_FIRST_GRAD=1] scripts/generation-times-vs-rev.sh REV [ROUNDS (default 3)] [GENERATIONS (default 6)]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rev=${1:?usage: [CANDLE_FIRST_GRAD=1] scripts/generation-times-vs-rev.sh REV [ROUNDS] [GENERATIONS]}
rounds=${2:-3}
gens=${3:-6}
. "$root/scripts/rev-build.sh"
rev_tree "$rev"
(cd "$REV_TREE" && CARGO_TARGET_DIR="$REV_TARGET" cargo build --release --workspace --bins --quiet)
(cd "$root" && cargo build --release --workspace --bins --quiet)
labels=("$REV_SHA" "this checkout")
bins=("$REV_TARGET/release/ccqd" "$root/target/release/ccqd")
if [ "${CANDLE_FIRST_GRAD:-0}" = 1 ]; then
    . "$root/scripts/candle-first-grad.sh"
    first_grad_tree
    (cd "$FG_TREE" && CARGO_TARGET_DIR="$FG_TARGET" cargo build --release --workspace --bins --quiet --config "$FG_CARGO")
    labels+=("$FG_LABEL")
    bins+=("$FG_TARGET/release/ccqd")
fi
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for algo in pga-me ccqd; do
    for r in $(seq "$rounds"); do
        for i in "${!bins[@]}"; do
            # From a neutral directory: each binary starts its own env server beside it.
            (cd "$out" && RUST_LOG=warn "${bins[$i]}" run --preset cpu --task hopper_uni --algo "$algo" --seed 1 \
                --budget 1e9 --set "max_generations=$gens" --out "$out/$algo-$i-$r" >/dev/null)
        done
    done
done
python3 - "$out" "$rounds" "${labels[@]}" <<'PY'
import csv, statistics, sys
out, rounds, labels = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
def per_gen(path):
    w = [float(r["wall_s"]) for r in csv.DictReader(open(path))]
    return statistics.median(b - a for a, b in zip(w, w[1:]))
pairs = [(j, i) for j in range(1, len(labels)) for i in range(j)]  # each later side / each earlier one
print("| algo | preset | " + " | ".join(f"{l}: s / generation" for l in labels) + " | "
      + " | ".join(f"{labels[j]} / {labels[i]}" for j, i in pairs) + " |")
print("|---|---|" + "---|" * (len(labels) + len(pairs)))
for algo in ["pga-me", "ccqd"]:
    s = [statistics.median(per_gen(f"{out}/{algo}-{i}-{r}/metrics.csv") for r in range(1, rounds + 1))
         for i in range(len(labels))]
    print(f"| {algo} | cpu | " + " | ".join(f"{x:.2f}" for x in s) + " | "
          + " | ".join(f"{s[j] / s[i]:.2f}" for j, i in pairs) + " |")
print(f"hopper_uni, seed 1; medians over {rounds} alternated runs of each side's median generation time (generations 2..N)")
PY
