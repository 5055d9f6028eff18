# Sourced by the training-*.sh scripts.
#
# `training_bench DIR [CARGO ARGS...]` builds the training bench
# (`cargo bench -p ccqd-optimizer --bench training`) of the checkout in DIR
# (with CARGO_TARGET_DIR as the caller sets it) and prints its executable.
#
# `alternate_training ROUNDS LABEL_A EXE_A LABEL_B EXE_B` runs the two
# executables alternately, ROUNDS times each (the machine's speed drifts, so
# only runs side by side compare), and prints, per table of the bench
# (PGA-ME, QD-PG, PBT-ME: each titled "NAME's training part ...") and per
# setting, the median training seconds of each and the ratio B / A.
training_bench() {
    local dir=$1
    shift
    (cd "$dir" && cargo bench --no-run -p ccqd-optimizer --bench training --message-format=json "$@" 2>/dev/null) |
        python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "training" and m.get("executable"):
        print(m["executable"])'
}

alternate_training() {
    local rounds=$1 label_a=$2 exe_a=$3 label_b=$4 exe_b=$5 out r
    [ "$rounds" -ge 1 ] || { echo "alternate_training: ROUNDS must be at least 1" >&2; return 1; }
    [ -x "$exe_a" ] && [ -x "$exe_b" ] || { echo "alternate_training: a bench did not build ('$exe_a', '$exe_b')" >&2; return 1; }
    out=$(mktemp -d)
    trap "rm -rf '$out'" EXIT
    for r in $(seq "$rounds"); do
        BENCH_REPS=1 "$exe_a" >"$out/a-$r.txt"
        BENCH_REPS=1 "$exe_b" >"$out/b-$r.txt"
    done
    python3 - "$out" "$rounds" "$label_a" "$label_b" <<'PY'
import statistics, sys
out, rounds, label_a, label_b = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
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
a = [tables(f"{out}/a-{r}.txt") for r in range(1, rounds + 1)]
b = [tables(f"{out}/b-{r}.txt") for r in range(1, rounds + 1)]
print(f"| training part | setting | {label_a}: s | {label_b}: s | {label_b} / {label_a} |")
print("|---|---|---|---|---|")
for key in a[0]:
    if all(key in r for r in b):
        ta = statistics.median(r[key] for r in a)
        tb = statistics.median(r[key] for r in b)
        print(f"| {key[0]} | {key[1]} | {ta:.2f} | {tb:.2f} | {tb / ta:.2f} |")
print(f"medians of {rounds} alternated runs of each bench (one repetition each)")
PY
    rm -rf "$out"
    trap - EXIT
}
