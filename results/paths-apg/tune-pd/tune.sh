#!/usr/bin/env bash
# The PD with feed-forward tuned on each path family itself (selection set 50 paths, evaluation set 100):
# mean distance to the reference over the episode, step reference (the path is the reference).
set -u
B=/work/runs/s28/cspr-merged; C=/work/main/configs
for c in apg-spatial-4cable-circle apg-spatial-4cable-figure8 apg-spatial-4cable-circle-large apg-spatial-8cable-circle apg-spatial-8cable-figure8 apg-spatial-8cable-circle-large; do
  [ -f $c/best.json ] || taskset -c 0 $B tune-pd --config $C/$c.toml --omega-n 8,12,16,24,32,48,64 --zeta 0.6,0.8,1.0 --reference step --episodes 50 --eval-episodes 100 --threads 1 --out $c > $c.log 2>&1
  echo "$c $(date +%T)"
done
