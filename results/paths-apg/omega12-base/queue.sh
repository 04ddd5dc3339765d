#!/usr/bin/env bash
# Path-tracking APG runs (issue 27), 800 updates each, one thread pinned to core 1, then each
# policy on its aim path (10 episodes, path.random=false). Family figures: the run's final eval.
set -u
cd /work/runs/s28/paths
B=/work/runs/s28/cspr-merged
C=/work/main/configs
aim() { # name -> the aim path's --set flags
  case $1 in
    *circle) echo "--set path.random=false --set path.radius=0.3 --set path.speed=0.5" ;;
    *fig8) echo "--set path.random=false --set path.size=0.3 --set path.speed=0.35355339" ;;
  esac
}
cfg() { case $1 in s4-circle) echo $C/apg-spatial-4cable-circle.toml;; s4-fig8) echo $C/apg-spatial-4cable-figure8.toml;; s8-circle) echo $C/apg-spatial-8cable-circle.toml;; s8-fig8) echo $C/apg-spatial-8cable-figure8.toml;; esac; }
for job in "$@"; do
  name=${job%:*}; s=${job#*:}
  d=$name/seed-$s
  if [ ! -f $d/policy.safetensors ]; then
    taskset -c 1 $B train --config $(cfg $name) --seed $s --threads 1 --set train.total_env_steps=15360000 \
      --set train.max_wall_s=0 --set train.eval_interval=1536000 --out $d > $name-seed-$s.log 2>&1 || { echo "FAIL $d"; continue; }
  fi
  taskset -c 1 $B eval --policy $d/policy.safetensors --config $(cfg $name) --backend cpu --episodes 10 $(aim $name) --json --out $d/eval-aim > $d/eval-aim.log 2>&1
  echo "done $d $(date +%T)"
done
