#!/usr/bin/env bash
# Wall time of `refpose bop estimate` on 20 synthetic images: one process, then 1 and 2 Dask workers, then one
# process again; prints each run's 1-minute load average before and after, and a hash of its rows (time
# column left out), which must be the same for all four.
# Usage: benchmarks/dask_speedup.sh [WORKDIR]   (PYTHON=... to choose the interpreter; needs the dask extra)
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-python}
D=${1:-/tmp/refpose-dask-speedup}
rm -rf "$D"; mkdir -p "$D"
"$PY" -m cli synth "$D/ds" --procedural 2 --images 20 --objects-per-image 2 --width 320 --height 240 --seed 21 \
  >/dev/null 2>&1
OPTS=(--templates 32 --hypotheses 1 --cache "$D/cache")
"$PY" -m cli bop estimate "$D/ds" --out "$D/warm.csv" "${OPTS[@]}" --max-images 1 >/dev/null 2>&1  # build templates
run() {
  local name=$1; shift
  local l0 t0 t1 l1
  l0=$(cut -d' ' -f1 /proc/loadavg); t0=$(date +%s.%N)
  "$PY" -m cli bop estimate "$D/ds" --out "$D/$name.csv" "${OPTS[@]}" "$@" >/dev/null 2>"$D/$name.err"
  t1=$(date +%s.%N); l1=$(cut -d' ' -f1 /proc/loadavg)
  printf '%-14s wall %6.1f s  load1 %s -> %s  rows %d  rows-md5 %s\n' "$name" "$(echo "$t1 - $t0" | bc)" "$l0" "$l1" \
    "$(($(wc -l < "$D/$name.csv") - 1))" "$(cut -d, -f1-6 "$D/$name.csv" | md5sum | cut -c1-8)"
}
run serial
run dask1 --scheduler local --workers 1
run dask2 --scheduler local --workers 2
run serial_again
