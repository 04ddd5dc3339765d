#!/usr/bin/env bash
# Each robust-sac seed under the lab preset and at the nominal model (200 pairs of the evaluation
# seed; the preset's own seed), beside the PD at 12/0.8 and the robust tuned PD (20/1.0) on the same.
set -u
cd /work/runs/s28/robust
B=/work/runs/s28/cspr-merged; C=/work/main/configs; L=$C/randomize/lab.toml
for s in "$@"; do
  $B eval --policy seed-$s/policy.safetensors --episodes 200 --backend cpu --perturb $L --json --out seed-$s/eval-lab > /dev/null 2>&1
  $B eval --policy seed-$s/policy.safetensors --episodes 200 --backend cpu --perturb none --json --out seed-$s/eval-nominal > /dev/null 2>&1
  echo "seed $s $(date +%T)"
done
for w in 12:0.8 20:1.0; do
  [ -f pd-${w%:*}/eval.json ] || $B eval --config $C/robust-sac.toml --controller pd --set control.omega_n=${w%:*} --set control.zeta=${w#*:} --episodes 200 --backend cpu --perturb $L --json --out pd-${w%:*} > /dev/null 2>&1
done
