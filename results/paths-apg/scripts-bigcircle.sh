#!/usr/bin/env bash
# Outside the training family: the circle policies and the PD on the aim's largest circle that
# fits each frame (4-cable: 0.5 m, normal (0, 1, 1); 8-cable: 0.45 m, normal (1, 1, 1)), 0.5 m/s.
set -u
cd /work/runs/s28
B=/work/runs/s28/cspr-merged; C=/work/main/configs
for robot in s4 s8; do
  if [ $robot = s4 ]; then f=$C/apg-spatial-4cable-circle.toml; big="--set path.radius=0.5 --set path.normal=[0.0,1.0,1.0]"; tuned=10
  else f=$C/apg-spatial-8cable-circle.toml; big="--set path.radius=0.45 --set path.normal=[1.0,1.0,1.0]"; tuned=32; fi
  common="--config $f --backend cpu --episodes 10 --set path.random=false --set path.speed=0.5 $big --json"
  for s in 0 1 2; do
    d=paths/$robot-circle/seed-$s
    [ -f $d/policy.safetensors ] && [ ! -f $d/eval-big/eval.json ] && taskset -c 1 $B eval --policy $d/policy.safetensors $common --out $d/eval-big > $d/eval-big.log 2>&1
  done
  for w in 12 $tuned; do
    [ -f pd/$robot-circle-w$w-big/eval.json ] || taskset -c 1 $B eval --controller pd $common --set control.omega_n=$w --set control.zeta=0.8 --out pd/$robot-circle-w$w-big > pd/$robot-circle-w$w-big.log 2>&1
  done
done
