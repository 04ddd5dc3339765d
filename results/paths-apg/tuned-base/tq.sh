#!/usr/bin/env bash
# Path-tracking APG on the path-tuned PD (the shipped tracking configs), 800 updates each, one
# thread on core $CORE; then each policy on its aim path (10 episodes, path.random=false).
# Family figures: the run's own final evaluation (100 paths, eval.seed).
set -u
cd /work/runs/s28/tpaths
B=/work/runs/s28/cspr-merged; C=/work/main/configs; CORE=${CORE:-1}
aim() { case $1 in *circle) echo "--set path.random=false --set path.radius=0.3 --set path.speed=0.5";;
  *fig8) echo "--set path.random=false --set path.size=0.3 --set path.speed=0.35355339";;
  *large) echo "--set path.random=false --set path.speed=0.5";; esac; }
cfg() { local n=${1:1:1}; case $1 in *circle) echo $C/apg-spatial-${n}cable-circle.toml;; *fig8) echo $C/apg-spatial-${n}cable-figure8.toml;; *large) echo $C/apg-spatial-${n}cable-circle-large.toml;; esac; }
for job in "$@"; do
  name=${job%:*}; s=${job#*:}; d=$name/seed-$s
  if [ ! -f $d/policy.safetensors ]; then
    [ -e $d ] && { echo "SKIP $d (exists, unfinished)"; continue; }
    taskset -c $CORE $B train --config $(cfg $name) --seed $s --threads 1 --set train.total_env_steps=15360000 \
      --set train.max_wall_s=0 --set train.eval_interval=1536000 --out $d > $name-seed-$s.log 2>&1 || { echo "FAIL $d"; continue; }
  fi
  [ -f $d/eval-aim/eval.json ] || taskset -c $CORE $B eval --policy $d/policy.safetensors --config $(cfg $name) --backend cpu --episodes 10 $(aim $name) --json --out $d/eval-aim > $d/eval-aim.log 2>&1
  echo "done $d $(date +%T)"
done
