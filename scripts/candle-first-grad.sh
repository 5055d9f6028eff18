# Sourced by the *-vs-rev.sh scripts when CANDLE_FIRST_GRAD=1, to measure
# what a candle release with the first-gradient fix (huggingface/candle#3578,
# #3822) would buy. `first_grad_tree` makes a worktree of this checkout's
# HEAD under target/candle-first-grad/src, with its own target dir
# target/candle-first-grad/target, whose candle-core is the one Cargo.lock
# names with src/backprop.rs rewritten by scripts/candle-first-grad.py (a
# copy under target/candle-first-grad/candle-core); sets FG_TREE, FG_TARGET,
# FG_LABEL and FG_CARGO (the `--config` that patches candle-core in). This
# checkout's own build and Cargo.lock are untouched.
first_grad_tree() {
    local root src dst
    root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
    . "$root/scripts/rev-build.sh"
    FG_TREE="$root/target/candle-first-grad/src"
    FG_TARGET="$root/target/candle-first-grad/target"
    FG_LABEL="this checkout, candle first-grad"
    worktree_at "$(git -C "$root" rev-parse HEAD)" "$FG_TREE"
    src=$(cd "$root" && cargo metadata --format-version 1 --locked \
        --filter-platform "$(rustc -vV | sed -n 's/^host: //p')" | python3 -c 'import json, os, sys
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == "candle-core"))')
    dst="$root/target/candle-first-grad/candle-core"
    # A fresh copy only when Cargo.lock names another candle-core, and
    # backprop.rs rewritten only when the rewrite changed: either would make
    # cargo rebuild candle and everything above it.
    if [ "$(cat "$dst/.copied-from" 2>/dev/null)" != "$src" ]; then
        rm -rf "$dst"
        cp -r "$src" "$dst"
        chmod -R u+w "$dst"
        echo "$src" >"$dst/.copied-from"
    fi
    python3 "$root/scripts/candle-first-grad.py" "$src/src/backprop.rs" "$dst/src/backprop.rs.new"
    if cmp -s "$dst/src/backprop.rs.new" "$dst/src/backprop.rs"; then
        rm "$dst/src/backprop.rs.new"
    else
        mv "$dst/src/backprop.rs.new" "$dst/src/backprop.rs"
    fi
    FG_CARGO="patch.crates-io.candle-core.path=\"$dst\""
}
