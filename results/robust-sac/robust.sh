#!/usr/bin/env bash
# Issue 29: configs/robust-sac.toml on its step budget (1.2M env steps, the 540 s cap off), 3 seeds
# fixed before the runs, one thread each, niced so that CI and tests on the same cores come first.
set -u
cd /work/runs/s28/robust
B=/work/runs/s28/cspr-merged
run() { local s=$1 core=$2
  [ -f seed-$s/policy.safetensors ] || nice -n 19 taskset -c $core $B train --config /work/main/configs/robust-sac.toml --set train.max_wall_s=0 --seed $s --threads 1 --out seed-$s > seed-$s.log 2>&1
  echo "done seed-$s $(date +%T)"; }
run 0 0 & run 1 1 & wait
run 2 0
