#!/usr/bin/env bash
# Issue 27's cost aim: env steps per second of the spatial 8-cable robot against the paper robot's,
# same backend and action, side by side: three rounds, each every case once, one thread / lavapipe.
set -u
cd /work/runs/s28/cost
B=/work/runs/s28/cspr-merged; C=/work/main/configs
: > bench.jsonl
for round in 1 2 3; do
  for robot in paper-r3 spatial-8cable; do
    for a in absolute pd_residual; do
      $B bench env --config $C/$robot.toml --set task.action=$a --envs 4096 --steps 100 --backend cpu,gpu --json 2>/dev/null \
        | python3 -c "import json,sys
for l in sys.stdin:
    l=l.strip()
    if l.startswith('{'): d=json.loads(l); d.update(round=$round, robot='$robot', action='$a'); print(json.dumps(d))" >> bench.jsonl
    done
  done
done
vmstat 1 2 | tail -1 > vmstat-after.txt
