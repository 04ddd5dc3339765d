#!/usr/bin/env bash
# Issue 30 aim 4: apg-pd-fast with the candle actor (the native actor's results: results/apg-fast/quiet), 3 seeds fixed in advance.
B=/work/runs/s30/cspr-b026096
for s in 0 1 2; do
  /usr/bin/time -v taskset -c 0 nice $B train --config /work/main/configs/apg-pd-fast.toml --set apg.actor_backend=candle --seed $s --threads 1 --out seed-$s > seed-$s.log 2>&1
done
