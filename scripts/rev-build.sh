# Sourced by the *-vs-rev.sh scripts: `rev_tree REV` makes (once) a worktree
# of REV under target/rev-<sha>/src with its own target dir
# target/rev-<sha>/target, and sets REV_SHA, REV_TREE and REV_TARGET.
rev_tree() {
    local root
    root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
    REV_SHA=$(git -C "$root" rev-parse --short "$1")
    REV_TREE="$root/target/rev-$REV_SHA/src"
    REV_TARGET="$root/target/rev-$REV_SHA/target"
    worktree_at "$REV_SHA" "$REV_TREE"
}

# `worktree_at SHA DIR`: a detached worktree of SHA at DIR (made once, moved
# to SHA if it is at another commit), with this checkout's MuJoCo.
worktree_at() {
    local root
    root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
    if [ ! -d "$2" ]; then
        git -C "$root" worktree add --detach "$2" "$1" >/dev/null
        cp -a "$root/.mujoco" "$2/.mujoco" 2>/dev/null || "$2/scripts/provision-mujoco.sh" >/dev/null
    elif [ "$(git -C "$2" rev-parse HEAD)" != "$(git -C "$root" rev-parse "$1")" ]; then
        git -C "$2" checkout --quiet --force --detach "$1"
    fi
}
