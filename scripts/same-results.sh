#!/usr/bin/env bash
# Same seed, same results: trains every method of the report (and the f32 and camera paths) on
# the `tiny` preset and compares
# what the runs wrote (metrics.jsonl without its wall-clock fields, eval-frames.csv, eval.json's
# scores) between two builds. A refactor must leave every file byte-identical.
#
#   scripts/same-results.sh                 # HEAD's committed tree vs the working tree
#   scripts/same-results.sh REV             # revision REV vs the working tree
#   scripts/same-results.sh REV_A REV_B     # two revisions
#   scripts/same-results.sh --record DIR BIN   # only run BIN's runs into DIR
#   scripts/same-results.sh --against DIR      # the working tree vs runs recorded in DIR
#
# Revisions are built in throw-away worktrees under ${SAME_RESULTS_TMP:-/tmp/magail-same-results}
# (release profile; the first build of a revision takes a few minutes). Exit status 0 = identical.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
tmp=${SAME_RESULTS_TMP:-/tmp/magail-same-results}
seed=${SAME_RESULTS_SEED:-3}
# The report's nine methods, then two paths the nine do not take: the f32 update (InfoGAIL's
# MLP policy) and the camera observation.
methods=(sg mr bc gail-gru info-gail ma-gail ma-gail:--no-reward-aug ma-gail:--no-local-memory
  ma-gail:--no-global-memory info-gail:--config=@F32@ ma-gail:--obs=camera)

# record DIR BIN: the nine tiny runs of BIN, normalised for comparison.
record() {
  local out=$1 bin=$2
  rm -rf "$out"; mkdir -p "$out"
  printf '[learner]\nprecision = "f32"\n' >"$out/f32.toml"
  for m in "${methods[@]}"; do
    local algo=${m%%:*} flag="" name=${m//:/}
    [[ $m == *:* ]] && flag=${m#*:}
    name=${name//=@F32@/-f32}; name=${name//=/-}
    flag=${flag//@F32@/$out/f32.toml}
    local dir="$out/runs/$name"
    # shellcheck disable=SC2086
    "$bin" train --algo "$algo" $flag --preset tiny --seed "$seed" --run-dir "$dir" >"$out/$name.log" 2>&1 \
      || { echo "$name failed; see $out/$name.log" >&2; return 1; }
    [[ -f $dir/metrics.jsonl ]] && python3 - "$dir/metrics.jsonl" >"$out/$name.metrics" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    v = json.loads(line)
    print(json.dumps({k: x for k, x in v.items() if not k.endswith("_seconds")}, sort_keys=True))
PY
    cp "$dir/eval-frames.csv" "$out/$name.eval-frames.csv"
    python3 - "$dir/eval.json" >"$out/$name.scores" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
print(json.dumps({"eval": v["eval"], "experts": v["experts"], "iterations": v["iterations"]}, sort_keys=True))
PY
  done
}

# binary REV: builds REV (or the working tree for "WORKTREE") and prints the binary's path.
binary() {
  local rev=$1
  if [[ $rev == WORKTREE ]]; then
    (cd "$root" && cargo build --release --locked -q -p magail) >&2
    echo "$root/target/release/magail"; return
  fi
  local sha; sha=$(git -C "$root" rev-parse --verify "$rev^{commit}")
  local wt="$tmp/src-$sha"
  if [[ ! -x $wt/target/release/magail ]]; then
    rm -rf "$wt"; mkdir -p "$tmp"
    git -C "$root" worktree add --detach -f "$wt" "$sha" >&2
    (cd "$wt" && cargo build --release --locked -q -p magail) >&2
  fi
  echo "$wt/target/release/magail"
}

# compare DIR_A DIR_B: every recorded file of A against B's.
compare() {
  local status=0 f g
  for f in "$1"/*.metrics "$1"/*.eval-frames.csv "$1"/*.scores; do
    g="$2/$(basename "$f")"
    if cmp -s "$f" "$g"; then echo "same      $(basename "$f")"; else echo "DIFFERENT $(basename "$f")"; status=1; fi
  done
  [[ $status == 0 ]] && echo "identical: every metrics.jsonl, eval-frames.csv and score of the ${#methods[@]} runs"
  return $status
}

case ${1:-} in
  --record) record "$2" "$3"; exit 0 ;;
  --against)
    bin_b=$(binary WORKTREE)
    echo "== tiny runs (seed $seed) of the working tree"; record "$tmp/out-b" "$bin_b"
    compare "$2" "$tmp/out-b"; exit $? ;;
esac
a=${1:-HEAD}; b=${2:-WORKTREE}
bin_a=$(binary "$a"); bin_b=$(binary "$b")
echo "== tiny runs (seed $seed) of $a"; record "$tmp/out-a" "$bin_a"
echo "== tiny runs (seed $seed) of $b"; record "$tmp/out-b" "$bin_b"
compare "$tmp/out-a" "$tmp/out-b"
