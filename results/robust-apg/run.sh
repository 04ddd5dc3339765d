#!/usr/bin/env bash
# Issue 29 item 3: configs/robust-apg.toml on its step budget (4000 steps of 32 pairs x 300 env steps),
# 3 seeds fixed before the runs, one thread each, pinned to a core and niced (the machine is shared).
# Usage: run.sh SEED CORE [BINARY]   (run from the repository root; writes runs/robust-apg/seed-SEED)
set -u
s=$1; core=$2; B=${3:-target/release/cspr}
nice taskset -c $core $B train --config configs/robust-apg.toml --seed $s --threads 1 --set train.max_wall_s=0 \
  --out runs/robust-apg/seed-$s > runs/robust-apg/seed-$s.log 2>&1
echo "done seed-$s $(date +%T)"
