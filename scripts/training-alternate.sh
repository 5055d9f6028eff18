# Sourced by the training-*.sh scripts.
#
# `bench_executable DIR BENCH [CARGO ARGS...]` builds the bench BENCH
# (`cargo bench -p ccqd-optimizer --bench BENCH`) of the checkout in DIR
# (with CARGO_TARGET_DIR as the caller sets it) and prints its executable;
# `training_bench DIR [CARGO ARGS...]` is the training bench's.
#
# `alternate_training ROUNDS LABEL_A EXE_A LABEL_B EXE_B [LABEL EXE ...]` runs
# the executables alternately, ROUNDS times each (the machine's speed drifts,
# so only runs side by side compare), and prints, per table of the bench
# (PGA-ME, QD-PG, PBT-ME: each titled "NAME's training part ...") and per
# setting, the median training seconds of each and the ratio of each later
# one to each earlier one (B / A; with a third, C / A and C / B).
bench_executable() {
    local dir=$1 bench=$2
    shift 2
    (cd "$dir" && cargo bench --no-run -p ccqd-optimizer --bench "$bench" --message-format=json "$@" 2>/dev/null) |
        python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == sys.argv[1] and m.get("executable"):
        print(m["executable"])' "$bench"
}

training_bench() {
    local dir=$1
    shift
    bench_executable "$dir" training "$@"
}

alternate_training() {
    local rounds=$1 out r i
    shift
    [ "$rounds" -ge 1 ] || { echo "alternate_training: ROUNDS must be at least 1" >&2; return 1; }
    [ $# -ge 4 ] && [ $(($# % 2)) = 0 ] || { echo "alternate_training: needs LABEL EXE pairs, at least two" >&2; return 1; }
    local -a labels=() exes=()
    while [ $# -gt 0 ]; do
        [ -x "$2" ] || { echo "alternate_training: the bench of '$1' did not build ('$2')" >&2; return 1; }
        labels+=("$1")
        exes+=("$2")
        shift 2
    done
    out=$(mktemp -d)
    trap "rm -rf '$out'" EXIT
    for r in $(seq "$rounds"); do
        for i in "${!exes[@]}"; do
            BENCH_REPS=1 "${exes[$i]}" >"$out/$i-$r.txt"
        done
    done
    python3 - "$out" "$rounds" "${labels[@]}" <<'PY'
import statistics, sys
out, rounds, labels = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
def tables(path):
    """{(table, setting): training seconds}: a table is named by the
    line before it ("NAME's training part ..."; benches before 68d2327 left
    the first, PGA-ME's, untitled), the column is the one headed
    "ours: training s" (or "ours s")."""
    got, name, col = {}, "PGA-ME", None
    for line in open(path):
        line = line.strip()
        if not line.startswith("|"):
            col = None  # a table ends at the first line outside it
            if "'s training part" in line:
                name = line.split("'s training part")[0]
        else:
            cells = [c.strip() for c in line.strip("|").split("|")]
            if col is None:
                col = next((i for i, c in enumerate(cells) if c in ("ours: training s", "ours s")), None)
            elif cells[0][:1].isdigit():
                got[(name, cells[0])] = float(cells[col])
    return got
runs = [[tables(f"{out}/{i}-{r}.txt") for r in range(1, rounds + 1)] for i in range(len(labels))]
pairs = [(j, i) for j in range(1, len(labels)) for i in range(j)]  # each later side / each earlier one
print("| training part | setting | " + " | ".join(f"{l}: s" for l in labels) + " | "
      + " | ".join(f"{labels[j]} / {labels[i]}" for j, i in pairs) + " |")
print("|---|---|" + "---|" * (len(labels) + len(pairs)))
for key in runs[0][0]:
    if all(key in t for side in runs for t in side):
        s = [statistics.median(t[key] for t in side) for side in runs]
        print(f"| {key[0]} | {key[1]} | " + " | ".join(f"{x:.2f}" for x in s) + " | "
              + " | ".join(f"{s[j] / s[i]:.2f}" for j, i in pairs) + " |")
print(f"medians of {rounds} alternated runs of each bench (one repetition each)")
PY
    rm -rf "$out"
    trap - EXIT
}
