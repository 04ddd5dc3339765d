#!/usr/bin/env bash
# The platforms' gpu kernel (lavapipe) beside the paper robot's: three rounds, one cspr bench env per robot and action, interleaved.
# Usage: cost.sh BINARY CONFIG_DIR  (writes bench.jsonl here)
set -u
B=${1:?binary}
C=${2:?config dir}
vmstat 2 3 > vmstat-before.txt
for round in 1 2 3; do
  for action in absolute pd_residual; do
    for cfg in paper-r3 platform-ipanema2 platform-ipanema2-elastic; do
      $B bench env --config $C/$cfg.toml --set task.action=$action --envs 4096 --steps 50 --backend gpu --json 2>/dev/null \
        | python3 -c "import sys,json
for l in sys.stdin:
    l=l.strip()
    if l.startswith('{'):
        d=json.loads(l); d.update(round=$round, robot='$cfg', action='$action'); print(json.dumps(d))" >> bench.jsonl
    done
  done
done
vmstat 2 3 > vmstat-after.txt
