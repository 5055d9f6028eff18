#!/usr/bin/env bash
# The training bench (`cargo bench -p ccqd-optimizer --bench training`) of
# this checkout beside the same bench built from an earlier commit, run
# alternately in one invocation (the machine's speed drifts): per setting,
# the median training seconds of each and the ratio ours / REV.
# Usage: scripts/training-vs-rev.sh REV [ROUNDS (default 3)]
# REV's build goes to target/rev-<sha> (kept, so a second call is quick).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rev=${1:?usage: scripts/training-vs-rev.sh REV [ROUNDS]}
rounds=${2:-3}
. "$root/scripts/rev-build.sh"
rev_tree "$rev"
sha=$REV_SHA
bench_of() { # cargo's JSON messages -> the bench executable
    python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "training" and m.get("executable"):
        print(m["executable"])'
}
old=$(cd "$REV_TREE" && CARGO_TARGET_DIR="$REV_TARGET" cargo bench --no-run -p ccqd-optimizer --bench training --message-format=json 2>/dev/null | bench_of)
new=$(cd "$root" && cargo bench --no-run -p ccqd-optimizer --bench training --message-format=json 2>/dev/null | bench_of)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for r in $(seq "$rounds"); do
    BENCH_REPS=1 "$old" >"$out/old-$r.txt"
    BENCH_REPS=1 "$new" >"$out/new-$r.txt"
done
python3 - "$out" "$rounds" "$sha" <<'PY'
import statistics, sys
out, rounds, sha = sys.argv[1], int(sys.argv[2]), sys.argv[3]
def rows(path):
    got = {}
    for line in open(path):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and "/" in cells[0] and cells[0][0].isdigit():
            got[cells[0]] = float(cells[3])
    return got
old = [rows(f"{out}/old-{r}.txt") for r in range(1, rounds + 1)]
new = [rows(f"{out}/new-{r}.txt") for r in range(1, rounds + 1)]
print(f"| critic / PG steps | {sha}: training s | this checkout: training s | this / {sha} |")
print("|---|---|---|---|")
for setting in old[0]:
    o = statistics.median(r[setting] for r in old)
    n = statistics.median(r[setting] for r in new)
    print(f"| {setting} | {o:.2f} | {n:.2f} | {n / o:.2f} |")
print(f"medians of {rounds} alternated runs of each bench (one repetition each)")
PY
