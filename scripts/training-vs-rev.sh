#!/usr/bin/env bash
# The training bench (`cargo bench -p ccqd-optimizer --bench training`) of
# this checkout beside the same bench built from an earlier commit, run
# alternately in one invocation (the machine's speed drifts): per training
# part and setting, the median training seconds of each and the ratio
# this checkout / REV (parts REV's bench lacks are left out).
# With CANDLE_FIRST_GRAD=1, a third bench runs beside them: this checkout's
# HEAD on a candle-core with the first-gradient fix (scripts/candle-first-grad.sh),
# with its ratios to both.
# Usage: [CANDLE_FIRST_GRAD=1] scripts/training-vs-rev.sh REV [ROUNDS (default 3)]
# REV's build goes to target/rev-<sha> (kept, so a second call is quick).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rev=${1:?usage: [CANDLE_FIRST_GRAD=1] scripts/training-vs-rev.sh REV [ROUNDS]}
rounds=${2:-3}
. "$root/scripts/rev-build.sh"
. "$root/scripts/training-alternate.sh"
rev_tree "$rev"
old=$(CARGO_TARGET_DIR="$REV_TARGET" training_bench "$REV_TREE")
new=$(training_bench "$root")
sides=("$REV_SHA" "$old" "this checkout" "$new")
if [ "${CANDLE_FIRST_GRAD:-0}" = 1 ]; then
    . "$root/scripts/candle-first-grad.sh"
    first_grad_tree
    fixed=$(CARGO_TARGET_DIR="$FG_TARGET" training_bench "$FG_TREE" --config "$FG_CARGO")
    sides+=("$FG_LABEL" "$fixed")
fi
alternate_training "$rounds" "${sides[@]}"
