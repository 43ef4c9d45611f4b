#!/bin/bash
# One decision run of a configuration over the decision sets (benchmarks/RESULTS.md, "Defaults of the tenth
# session"): `refpose bop diagnose` then `refpose bop eval` per set, one summary line per set.
#
# usage: [TREE=checkout] [CACHE=dir] [OUTD=dir] [SETS_DIR=/tmp] [BENCH=dir] [SHARED=dir] [PY=python]
#        benchmarks/decision_run.sh TAG "SETS" [--set FIELD=VALUE ...]
# SETS, space-separated: h7-b h7-m h8-b h8-m syn-b syn-m ycb-b ycb-m b20 b20-b (b = boxes only, m = GT masks), and
#   ycb-b5 ycb-m5: ycbv-mini's 12 targets at seeds 0-4 (`--set seed=S` last, so it overrides a given seed), one
#   directory per seed (TAG-ycb-b5/sS) and the mean AR in the summary line: on 12 targets one seed is not enough
#   (benchmarks/RESULTS.md, "Seed noise of ycbv-mini").
# Make the sets first (same seeds as every session since the seventh):
#   python benchmarks/decision_sets.py $SETS_DIR                                     # h7-photo, h8-clutter
#   refpose synth $SETS_DIR/h6-syn --procedural 2 --pybullet 4 --images 20 --seed 7 --distractors 2
#   refpose bench --out $BENCH --variants line2d                                    # the bench's data set
# Writes OUTD/TAG-SET/{diagnosis.md,diagnosis.json,results.csv,eval.json}; appends to OUTD/dec-summary.txt.
set -u
TAG=$1; SETS=$2; shift 2
TREE=${TREE:-$(cd "$(dirname "$0")/.." && pwd)}
CACHE=${CACHE:-/tmp/lead-cache}; OUTD=${OUTD:-/tmp/decision}; SETS_DIR=${SETS_DIR:-/tmp}
BENCH=${BENCH:-/work/bench_before}; SHARED=${SHARED:-$TREE/../shared}; PY=${PY:-python}
export OMP_NUM_THREADS=1 PYTHONPATH=$TREE
mkdir -p "$OUTD"
B20=$OUTD/bench20_targets.json
if [[ " $SETS " == *" b20"* && ! -f $B20 ]]; then  # the targets of the bench set's first 20 images
  "$PY" - "$BENCH/dataset/test_targets_bop19.json" "$B20" <<'PYEOF'
import json, sys
targets = json.load(open(sys.argv[1]))
first = set(sorted({(t["scene_id"], t["im_id"]) for t in targets})[:20])
json.dump([t for t in targets if (t["scene_id"], t["im_id"]) in first], open(sys.argv[2], "w"))
PYEOF
fi
cd "$TREE"
for S in $SETS; do
  EXTRA=(); TGT=(); SEEDS=("")
  case $S in
    h7-b) D=$SETS_DIR/h7-photo; EXTRA=(--no-masks);;
    h7-m) D=$SETS_DIR/h7-photo;;
    h8-b) D=$SETS_DIR/h8-clutter; EXTRA=(--no-masks);;
    h8-m) D=$SETS_DIR/h8-clutter;;
    syn-b) D=$SETS_DIR/h6-syn; EXTRA=(--no-masks);;
    syn-m) D=$SETS_DIR/h6-syn;;
    ycb-b) D=$SHARED/data/real/ycbv-mini; EXTRA=(--no-masks);;
    ycb-m) D=$SHARED/data/real/ycbv-mini;;
    ycb-b5) D=$SHARED/data/real/ycbv-mini; EXTRA=(--no-masks); SEEDS=(0 1 2 3 4);;
    ycb-m5) D=$SHARED/data/real/ycbv-mini; SEEDS=(0 1 2 3 4);;
    b20) D=$BENCH/dataset; EXTRA=(--max-images 20); TGT=(--targets "$B20");;
    b20-b) D=$BENCH/dataset; EXTRA=(--max-images 20 --no-masks); TGT=(--targets "$B20");;
    *) echo "unknown set '$S' (expected h7-b h7-m h8-b h8-m syn-b syn-m ycb-b ycb-m ycb-b5 ycb-m5 b20 b20-b)" >&2; exit 2;;
  esac
  t0=$(date +%s); ARS=()
  for SEED in "${SEEDS[@]}"; do
    O=$OUTD/$TAG-$S${SEED:+/s$SEED}; mkdir -p "$O"; SEEDARG=(); [[ -n $SEED ]] && SEEDARG=(--set "seed=$SEED")
    "$PY" -m cli bop diagnose "$D" --out "$O" --cache "$CACHE" --no-progress "${EXTRA[@]}" "$@" "${SEEDARG[@]}" \
        > "$O/diagnose.log" 2>&1 \
      || { echo "$TAG $S${SEED:+ seed $SEED}: bop diagnose failed, see $O/diagnose.log" | tee -a "$OUTD/dec-summary.txt"; continue 2; }
    "$PY" -m cli bop eval "$D" "$O/results.csv" "${TGT[@]}" --out "$O/eval.json" --no-progress > "$O/eval.log" 2>&1
    ARS+=("$("$PY" -c "import json; print(round(json.load(open('$O/eval.json'))['AR'], 4))" 2>/dev/null || echo "n/a")")
  done
  if [[ ${#ARS[@]} -gt 1 ]]; then
    AR="$("$PY" -c "import sys; v = [float(a) for a in sys.argv[1:]]; print(round(sum(v) / len(v), 4))" "${ARS[@]}" \
          2>/dev/null || echo "n/a") (seeds ${SEEDS[*]}: ${ARS[*]})"
  else
    AR=${ARS[0]}
  fi
  echo "$TAG $S AR=$AR wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUTD/dec-summary.txt"
done
