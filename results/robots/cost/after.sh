#!/usr/bin/env bash
# The cost aims of issues 27 and 28 after the cost branch: the base binary (main fba1da1) and the
# new one side by side, interleaved, three rounds, each round every (binary, robot, action) once,
# cpu backend, one thread, pinned to core 0. Writes after-<commit>.jsonl here and in
# results/platforms/cost (the same rows), with vmstat before and after.
#   results/robots/cost/after.sh BASE_BIN NEW_BIN COMMIT
set -u
BASE=$1; NEW=$2; COMMIT=$3
ROOT=$(cd "$(dirname "$0")/../../.." && pwd); C=$ROOT/configs
OUT=$ROOT/results/robots/cost/after-$COMMIT.jsonl
: > "$OUT"
vmstat 2 3 > "$ROOT/results/robots/cost/after-$COMMIT-vmstat-before.txt"
for round in 1 2 3; do
  for action in absolute pd_residual; do
    for robot in paper-r3 spatial-8cable platform-ipanema2 platform-ipanema2-elastic; do
      for bin in base new; do
        B=$BASE; [ $bin = new ] && B=$NEW
        taskset -c 0 "$B" bench env --config "$C/$robot.toml" --set task.action=$action --envs 4096 --steps 50 --backend cpu --json 2>/dev/null \
          | python3 -c "import sys,json
for l in sys.stdin:
    l=l.strip()
    if l.startswith('{'):
        d=json.loads(l); d.update(round=$round, robot='$robot', action='$action', binary='$bin'); print(json.dumps(d))" >> "$OUT"
      done
    done
  done
done
vmstat 2 3 > "$ROOT/results/robots/cost/after-$COMMIT-vmstat-after.txt"
cp "$OUT" "$ROOT/results/platforms/cost/after-$COMMIT.jsonl"
