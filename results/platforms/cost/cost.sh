#!/usr/bin/env bash
# Elastic vs ideal cost on the cpu backend, beside the paper robot: three rounds, one cspr bench env per robot and action.
set -u
B=/work/runs/s29/cspr-85bd7d8
C=/work/main/configs
vmstat 2 3 > vmstat-before.txt
for round in 1 2 3; do
  for action in absolute pd_residual; do
    for cfg in paper-r3 platform-ipanema2 platform-ipanema2-elastic; do
      taskset -c 0 $B bench env --config $C/$cfg.toml --set task.action=$action --envs 4096 --steps 50 --backend cpu --json 2>/dev/null \
        | python3 -c "import sys,json
for l in sys.stdin:
    l=l.strip()
    if l.startswith('{'):
        d=json.loads(l); d.update(round=$round, robot='$cfg', action='$action'); print(json.dumps(d))" >> bench.jsonl
    done
  done
done
vmstat 2 3 > vmstat-after.txt
