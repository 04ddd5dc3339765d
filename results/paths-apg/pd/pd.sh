#!/usr/bin/env bash
# The computed-tension PD with the reference's acceleration as feed-forward on the same path
# families (100 episodes, the training configs' eval set) and aim paths (10 episodes) as the policies.
set -u
B=/work/runs/s28/cspr-merged; C=/work/main/configs
for robot in s4 s8; do
  n=$([ $robot = s4 ] && echo 4 || echo 8); tuned=$([ $robot = s4 ] && echo 10 || echo 32)
  for path in circle fig8; do
    f=$C/apg-spatial-${n}cable-$([ $path = circle ] && echo circle || echo figure8).toml
    aim=$([ $path = circle ] && echo "--set path.radius=0.3 --set path.speed=0.5" || echo "--set path.size=0.3 --set path.speed=0.35355339")
    for w in 12 $tuned; do
      taskset -c 1 $B eval --controller pd --config $f --backend cpu --set control.omega_n=$w --set control.zeta=0.8 --out $robot-$path-w$w-family > $robot-$path-w$w-family.log 2>&1
      taskset -c 1 $B eval --controller pd --config $f --backend cpu --set control.omega_n=$w --set control.zeta=0.8 --episodes 10 --set path.random=false $aim --out $robot-$path-w$w-aim > $robot-$path-w$w-aim.log 2>&1
      echo "$robot $path w$w done"
    done
  done
done
