#!/usr/bin/env bash
# Seconds per generation of ME, PGA-ME, CCQD and PBT-ME on hopper_uni at the cpu and
# paper presets (release build, embedded env server): the median over
# generations 2..N of each run's metrics.csv (generation 1 is the random
# initial batch). CCQD at the paper preset takes minutes per generation on
# 2 cores, so it runs only with CCQD_PAPER=1.
# Usage: [CCQD_PAPER=1] scripts/generation-times.sh [GENERATIONS (default 6)]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
gens=${1:-6}
cargo build --release --workspace --bins --quiet
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "| algo | preset | policies | critic | s / generation (median of generations 2..$gens) |"
echo "|---|---|---|---|---|"
combos="cpu:me cpu:pga-me cpu:ccqd cpu:pbt-me paper:me paper:pga-me"
if [ "${CCQD_PAPER:-0}" = 1 ]; then combos="$combos paper:ccqd"; fi
for combo in $combos; do
    preset=${combo%%:*}
    algo=${combo#*:}
    dir="$out/$algo-$preset"
    # A budget far beyond what $gens generations use; stopped by max_generations below.
    RUST_LOG=warn "$root/target/release/ccqd" run --preset "$preset" --task hopper_uni --algo "$algo" \
      --seed 1 --budget 1e9 --set "max_generations=$gens" --out "$dir" >/dev/null
    hidden=$(grep -A1 '^\[policy\]' "$dir/config.toml" | tail -n1 | sed 's/hidden = //')
    critic=$(grep '^critic_hidden' "$dir/config.toml" | sed 's/critic_hidden = //')
    med=$(python3 - "$dir/metrics.csv" <<'PY'
import csv, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
walls = [float(r["wall_s"]) for r in rows]
per = [b - a for a, b in zip(walls, walls[1:])]
print(f"{statistics.median(per):.2f}")
PY
)
    if [ "$algo" = me ]; then critic="-"; fi
    echo "| $algo | $preset | $hidden | $critic | $med |"
done
