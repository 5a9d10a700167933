cd /work/main
for rep in 1 2; do
 for cond in quiet churn; do
  for tree in old new new40; do
   case $tree in
    old) src=/tmp/xold/src; extra="";;
    new) src=/tmp/xlc/src; extra="";;
    new40) src=/tmp/xlc/src; extra="--set command_horizon=40";;
   esac
   .venv/bin/python bench/realtime_quality.py --ppm 600 --seconds 120 --echo-seconds 0 --conditions $cond $extra --env PYTHONPATH=$src --keep /tmp/iab/keep_${tree}_${cond}_$rep --out /tmp/iab/${tree}_${cond}_$rep
  done
 done
done
