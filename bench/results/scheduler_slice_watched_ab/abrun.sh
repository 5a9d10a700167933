#!/bin/bash
# usage: abrun.sh OUTDIR COND PPM SECS ROUNDS: alternating default slice (300 us) and scheduler_slice=0
out=$1; cond=$2; ppm=$3; secs=$4; rounds=$5
mkdir -p $out; cd /work/main
for r in $(seq 1 $rounds); do
  for v in slice0 slice300; do
    extra=""; [ $v = slice0 ] && extra="--set scheduler_slice=0 --loom-set scheduler_slice=0"
    a=$(awk '/^cpu /{print $9}' /proc/stat)
    .venv/bin/python bench/realtime_quality.py --seconds $secs --echo-seconds 0 --ppm $ppm --conditions $cond \
      --env PYTHONPATH=/tmp/mx/src $extra --out $out/${v}_r$r > $out/${v}_r$r.log 2>&1
    b=$(awk '/^cpu /{print $9}' /proc/stat)
    echo "${v}_r$r steal_jiffies $((b-a))" >> $out/steal.txt
  done
done
echo done > $out/DONE
