#!/usr/bin/env bash
# The training bench (`cargo bench -p ccqd-optimizer --bench training`) of
# this checkout beside the same bench built from an earlier commit, run
# alternately in one invocation (the machine's speed drifts): per training
# part and setting, the median training seconds of each and the ratio
# this checkout / REV (parts REV's bench lacks are left out).
# Usage: scripts/training-vs-rev.sh REV [ROUNDS (default 3)]
# REV's build goes to target/rev-<sha> (kept, so a second call is quick).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
rev=${1:?usage: scripts/training-vs-rev.sh REV [ROUNDS]}
rounds=${2:-3}
. "$root/scripts/rev-build.sh"
. "$root/scripts/training-alternate.sh"
rev_tree "$rev"
old=$(CARGO_TARGET_DIR="$REV_TARGET" training_bench "$REV_TREE")
new=$(training_bench "$root")
alternate_training "$rounds" "$REV_SHA" "$old" "this checkout" "$new"
