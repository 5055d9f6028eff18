# Sourced by the *-vs-rev.sh scripts: `rev_tree REV` makes (once) a worktree
# of REV under target/rev-<sha>/src with its own target dir
# target/rev-<sha>/target, and sets REV_SHA, REV_TREE and REV_TARGET.
rev_tree() {
    local root
    root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
    REV_SHA=$(git -C "$root" rev-parse --short "$1")
    REV_TREE="$root/target/rev-$REV_SHA/src"
    REV_TARGET="$root/target/rev-$REV_SHA/target"
    if [ ! -d "$REV_TREE" ]; then
        git -C "$root" worktree add --detach "$REV_TREE" "$REV_SHA" >/dev/null
        cp -a "$root/.mujoco" "$REV_TREE/.mujoco" 2>/dev/null || "$REV_TREE/scripts/provision-mujoco.sh" >/dev/null
    fi
}
