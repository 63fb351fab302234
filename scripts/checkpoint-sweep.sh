#!/usr/bin/env bash
# Every Nth checkpoint of a run, scored twice with mean actions: on the protocol's episodes
# (`--seed S`, S the run's seed) and on validation episodes of other seeds (`--seed 100+S`);
# then which checkpoint the validation episodes choose by `[selection]`'s rule (the fewest
# off-road frames per trajectory among those driving ≥ FLOOR × the experts' validation
# distance — the longest if none does —, ties to the longer distance, then the earlier; the
# protocol's episodes are never used to choose). The run must keep its checkpoints: train it
# with `checkpoint_every = 1` and `keep_checkpoints = 30` in its config (checkpointing draws no
# random number).
#
#   scripts/checkpoint-sweep.sh RUN_DIR SEED [STEP]     # STEP: every STEP-th checkpoint (2)
#   VAL_EPISODES=120 FLOOR=0.9 scripts/checkpoint-sweep.sh RUN_DIR SEED   # another rule
#   HELD_OUT=technical scripts/checkpoint-sweep.sh RUN_DIR SEED    # + the held-out ceiling
#   VAL_START=anywhere scripts/checkpoint-sweep.sh RUN_DIR SEED     # as `[selection] start`
#
# Writes RUN_DIR/sweep/{protocol,validation-E}/K.json (E validation episodes: the first 40 are
# the run's own, more extend them) and prints one line per checkpoint and the choice. With
# HELD_OUT=SCENARIO every scored checkpoint also drives that scenario's protocol episodes
# (RUN_DIR/sweep/held-out-SCENARIO/K.json), and the last line says how far the best of them
# gets there against the chosen one: the most any choice among these iterates could reach (it
# looks at the held-out world, so it is a ceiling, never a rule).
# Environment: MAGAIL_BIN (default target/release/magail), JOBS (default 2), NICE (19),
# VAL_EPISODES (default 40, the quick preset's `selection.episodes`), FLOOR (default 0.85,
# `selection.min_distance`; 0 = no floor), HELD_OUT (unset: none), VAL_START (where the
# validation episodes start, `selection.start`; unset: before-merge, the protocol's).
set -euo pipefail
[ $# -ge 2 ] || { sed -n '2,27p' "$0" >&2; exit 2; }
run=$1 seed=$2 step=${3:-2}
val_episodes=${VAL_EPISODES:-40} floor=${FLOOR:-0.85}
bin=${MAGAIL_BIN:-target/release/magail}
[ -f "$run/config.json" ] || { echo "$run is not a run directory (no config.json)" >&2; exit 1; }
held_out=${HELD_OUT:-}
val_start=${VAL_START:-before-merge}
validation=validation-$val_episodes
[ "$val_start" = before-merge ] || validation=$validation-$val_start
mkdir -p "$run/sweep/protocol" "$run/sweep/$validation"
[ -z "$held_out" ] || mkdir -p "$run/sweep/held-out-$held_out"

one() { # checkpoint-file kind base episodes scenario start
    local k; k=$(basename "$1" .safetensors); k=$((10#${k#ckpt-}))
    local out=$run/sweep/$2/$k.json
    [ -f "$out" ] && return 0
    nice -n "${NICE:-19}" "$bin" eval --run "$run" --checkpoint "$1" --seed "$3" --episodes "$4" \
        --scenario "$5" --start "$6" --actions mean --json "$out" >"$out.log" 2>&1 || { echo "eval of $1 failed: $out.log" >&2; return 1; }
}
export -f one; export run bin
for f in "$run"/checkpoints/ckpt-*.safetensors; do
    k=$(basename "$f" .safetensors); k=$((10#${k#ckpt-}))
    (( k % step == 0 )) || continue
    echo "$f protocol $seed 20 default before-merge"
    echo "$f $validation $((100 + seed)) $val_episodes default $val_start"
    [ -z "$held_out" ] || echo "$f held-out-$held_out $seed 20 $held_out before-merge"
done | xargs -P "${JOBS:-2}" -L 1 bash -c 'one "$0" "$1" "$2" "$3" "$4" "$5"'

python3 - "$run/sweep" "$validation" "$floor" "$held_out" <<'PY'
import json, os, sys
sweep, kind, floor, held_out = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
def scores(kind):
    out, experts = {}, {}
    for name in os.listdir(f"{sweep}/{kind}"):
        if name.endswith(".json"):
            report = json.load(open(f"{sweep}/{kind}/{name}"))
            out[int(name[:-5])] = report["policy"]["emergent"]
            experts[int(name[:-5])] = report["experts"]["emergent"]["distance_km"]
    return out, experts
protocol, _ = scores("protocol")
validation, experts = scores(kind)
for k in sorted(protocol):
    p, v = protocol[k], validation[k]
    print(f"checkpoint {k:3}: protocol {p['distance_km']:.3f} km, {p['offroad_frames']:5.1f} off-road, "
          f"{p['collisions']:.2f} collisions | validation {v['distance_km']:.3f} km, "
          f"{v['offroad_frames']:5.1f} off-road")
far = [k for k in validation if validation[k]["distance_km"] >= floor * experts[k]]
if far:
    best = min(far, key=lambda k: (validation[k]["offroad_frames"], -validation[k]["distance_km"], k))
else:  # none reaches the floor: the longest, as `[selection]` does
    best = min(validation, key=lambda k: (-validation[k]["distance_km"], k))
last = max(protocol)
for name, k in [("chosen on validation", best), ("last", last)]:
    p = protocol[k]
    print(f"{name}: checkpoint {k}: protocol {p['distance_km']:.3f} km, {p['offroad_frames']:.1f} "
          f"off-road frames, {p['collisions']:.2f} collisions")
if held_out:
    scored, held_experts = scores(f"held-out-{held_out}")
    share = {k: 100 * scored[k]["distance_km"] / held_experts[k] for k in scored}
    print(f"{held_out} (% of the experts' distance): " + ", ".join(f"{k} {share[k]:.1f}" for k in sorted(share)))
    top = max(share, key=lambda k: (share[k], -k))
    print(f"{held_out} ceiling: checkpoint {top} {share[top]:.1f} %; chosen (checkpoint {best}) "
          f"{share[best]:.1f} %; last {share[last]:.1f} %")
PY
