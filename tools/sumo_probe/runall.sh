#!/bin/bash
# exact commands for all runs
cd "$(dirname "$0")"
PY=${PYTHON:-python}
$PY build_net.py > results_net.txt
for s in 1 2 3; do
  $PY probe.py --seed $s --tag base > /dev/null
  $PY probe.py --seed $s --tag otr --overtake-right > /dev/null
  $PY probe.py --seed $s --tag coop0 --lccoop 0 > /dev/null
done
# context variant (not in brief): mainline+ramp insert only at the desired speed (32 m/s)
for s in 1 2 3; do $PY probe.py --seed $s --tag desired --depart-speed desired > /dev/null; done
$PY summarize.py base otr coop0 desired > summary.txt
$PY insertion_fit.py base 0.1 > insertion_fit.txt
