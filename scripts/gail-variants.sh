#!/usr/bin/env bash
# GAIL variants from shared BC starts, over seeds: the cheap way to choose a GAIL default by
# evidence. Behavioural cloning is most of a quick MA-GAIL run and does not depend on the
# [gail] table, so each seed's BC start is trained once (`starts`) and every variant resumes
# from a copy of it (`run`): the same demos, the same BC policy, the same held-out seeds; only
# the adversarial stage differs. `table` prints per-seed results and mean [min, max].
#
#   scripts/gail-variants.sh starts OUT "0 1 2 3 4"            # BC starts (iteration 0), evaluated
#   scripts/gail-variants.sh run OUT NAME FILE.toml "0 1 2 3 4" # 20 GAIL iterations from each start
#   scripts/gail-variants.sh table OUT NAME...                  # start, NAME... side by side
# (a start's eval-mean.json, from `magail eval --run DIR --actions mean --json`, is read in place
# of its eval.json: a start trained before the variants chose their action mode)
#
# Environment: MAGAIL_BIN (default target/release/magail), PRESET (default quick), ALGO
# (default ma-gail), JOBS (parallel runs, default 2), ITERATIONS (default: the preset's).
# NICE (niceness of the runs, default 19).
# Runs are niced; a finished (method, seed) with an eval.json is not run again.
set -euo pipefail
bin=${MAGAIL_BIN:-target/release/magail}
preset=${PRESET:-quick}
algo=${ALGO:-ma-gail}
jobs=${JOBS:-2}

usage() { sed -n '2,15p' "$0" >&2; exit 2; }
[ $# -ge 2 ] || usage
cmd=$1 out=$2
shift 2

one_start() { # seed
    local dir=$out/start/seed-$1
    [ -f "$dir/eval.json" ] && return 0
    nice -n "${NICE:-19}" "$bin" train --algo "$algo" --preset "$preset" --seed "$1" --iterations 0 \
        --run-dir "$dir" >"$dir.log" 2>&1 || { echo "start seed $1 failed: $dir.log" >&2; return 1; }
}

one_run() { # name toml seed
    local start=$out/start/seed-$3 dir=$out/$1/seed-$3
    [ -f "$dir/eval.json" ] && return 0
    [ -f "$start/checkpoints/ckpt-000000.safetensors" ] || { echo "no BC start for seed $3" >&2; return 1; }
    rm -rf "$dir" && mkdir -p "$dir"
    cp -r "$start/checkpoints" "$start/demos.bin" "$start/bc.json" "$dir/"
    local iters=()
    [ -n "${ITERATIONS:-}" ] && iters=(--iterations "$ITERATIONS")
    nice -n "${NICE:-19}" "$bin" train --algo "$algo" --preset "$preset" --config "$2" --seed "$3" \
        "${iters[@]}" --run-dir "$dir" --resume >"$dir.log" 2>&1 \
        || { echo "$1 seed $3 failed: $dir.log" >&2; return 1; }
}

case $cmd in
starts)
    [ $# -eq 1 ] || usage
    mkdir -p "$out/start"
    export -f one_start; export bin preset algo out
    printf '%s\n' $1 | xargs -P "$jobs" -I{} bash -c 'one_start {}'
    ;;
run)
    [ $# -eq 3 ] || usage
    name=$1 toml=$(realpath "$2")
    mkdir -p "$out/$name"
    cp "$toml" "$out/$name/variant.toml"
    export -f one_run; export bin preset algo out name toml ITERATIONS
    printf '%s\n' $3 | xargs -P "$jobs" -I{} bash -c 'one_run "$name" "$toml" {}'
    ;;
table)
    python3 - "$out" start "$@" <<'EOF'
import json, sys, pathlib, statistics
out, names = pathlib.Path(sys.argv[1]), sys.argv[2:]
cols = [("distance_km", "km", 3), ("offroad_frames", "off-road", 1), ("collisions", "collisions", 2),
        ("lane_changes", "lane chg", 2), ("hard_brakes", "hard brk", 1)]
kls = ["speed", "accel", "turn_rate", "jerk", "ittc"]
experts = None
print(f"{'variant':<14}{'seeds':>6}" + "".join(f"{c[1]:>22}" for c in cols) + f"{'mean KL':>20}")
for name in names:
    runs = sorted((out / name).glob("seed-*/eval.json"))
    if not runs:
        print(f"{name:<14} (no finished runs)"); continue
    def load(p):
        # A start re-evaluated in another action mode (`magail eval --json`) is read instead.
        alt = p.parent / "eval-mean.json"
        if name == "start" and alt.exists():
            j = json.loads(alt.read_text())
            return {"eval": j["policy"], "experts": j["experts"]}
        return json.loads(p.read_text())
    rows = [load(p) for p in runs]
    # The experts drive each seed's own evaluation seeds: their row is the mean over seeds.
    experts = experts or {k: statistics.mean(r["experts"]["emergent"][k] for r in rows)
                          for k, _, _ in cols}
    cells = []
    for key, _, prec in cols:
        v = [r["eval"]["emergent"][key] for r in rows]
        cells.append(f"{statistics.mean(v):.{prec}f} [{min(v):.{prec}f}, {max(v):.{prec}f}]")
    kl = [statistics.mean(r["eval"]["kl"][k] for k in kls) for r in rows]
    print(f"{name:<14}{len(rows):>6}" + "".join(f"{c:>22}" for c in cells)
          + f"{statistics.mean(kl):>9.3f} [{min(kl):.2f}, {max(kl):.2f}]")
    for p, r in zip(runs, rows):
        e = r["eval"]["emergent"]
        print(f"  {p.parent.name:<12}" + "".join(f"{e[k]:>22.{pr}f}" for k, _, pr in cols)
              + f"{statistics.mean(r['eval']['kl'][k] for k in kls):>20.3f}")
if experts:
    print(f"{'experts (mean)':<20}" + "".join(f"{experts[k]:>22.{pr}f}" for k, _, pr in cols))
EOF
    ;;
*) usage ;;
esac
