#!/usr/bin/env bash
# Where a stacked CCQD training step's candle ops go: per phase of the step
# (the actors', critics' and PeVFAs' losses and backward passes, each
# family's Adam step and soft update), its candle ops as the generation
# bench counts them (optimizer/src/nn/count.rs), how many of them are views
# (no kernel on a GPU), and how many zeros candle's backward pass made for
# a first gradient (each with an add after it; huggingface/candle#3578 and
# #3822 would drop both). One tell of 6 steps in the unit tests' small
# config (the counts do not depend on the sizes, only on the layers), on
# the CPU.
#
# It builds this checkout's HEAD in a worktree under target/op-census/src
# (debug, its own target dir target/op-census/target) against a copy of the
# candle-core that Cargo.lock names, both rewritten by
# scripts/stacked-op-census.py to count; this checkout is untouched.
# Usage: scripts/stacked-op-census.sh
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
. "$root/scripts/rev-build.sh"
dir="$root/target/op-census"
worktree_at "$(git -C "$root" rev-parse HEAD)" "$dir/src"
# The probes are rewritten onto a clean tree each time.
git -C "$dir/src" checkout --quiet --force -- .
src=$(cd "$root" && cargo metadata --format-version 1 --locked \
    --filter-platform "$(rustc -vV | sed -n 's/^host: //p')" | python3 -c 'import json, os, sys
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == "candle-core"))')
# A fresh rewritten copy only when Cargo.lock names another candle-core (a
# new copy makes cargo rebuild candle and everything above it).
if [ "$(cat "$dir/candle-core/.copied-from" 2>/dev/null)" != "$src" ]; then
    rm -rf "$dir/candle-core"
    cp -r "$src" "$dir/candle-core"
    chmod -R u+w "$dir/candle-core"
    python3 "$root/scripts/stacked-op-census.py" candle "$dir/candle-core"
    echo "$src" >"$dir/candle-core/.copied-from"
fi
python3 "$root/scripts/stacked-op-census.py" probes "$dir/src"
cd "$dir/src"
CARGO_TARGET_DIR="$dir/target" cargo test --quiet -p ccqd-optimizer --lib \
    --config "patch.crates-io.candle-core.path=\"$dir/candle-core\"" \
    census_probe -- --nocapture --test-threads=1 | grep -E '^\||^whole tell'
