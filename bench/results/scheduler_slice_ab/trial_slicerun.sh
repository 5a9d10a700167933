#!/bin/bash
# usage: slicerun.sh OUTDIR SLICE_NS... (alternating, ROUNDS rounds)
out=$1; shift
mkdir -p $out
cd /work/main
for r in $(seq 1 ${ROUNDS:-2}); do
  for s in "$@"; do
    a=$(awk '/^cpu /{print $9}' /proc/stat)
    .venv/bin/python bench/realtime_quality.py --seconds ${SECS:-60} --echo-seconds 0 --ppm ${PPM:-600} --conditions churn \
      --env PYTHONPATH=/tmp/slicehook:${SRC:-/tmp/frozen/src} --env BEATUP_TRIAL_SLICE_NS=$s --out $out/s${s}_r$r > $out/s${s}_r$r.log 2>&1
    b=$(awk '/^cpu /{print $9}' /proc/stat)
    echo "s${s}_r$r steal_jiffies $((b-a))" >> $out/steal.txt
  done
done
echo done > $out/DONE
