#!/usr/bin/env bash
# Each seed's policy under the lab preset and at the nominal model (the 200 pairs of the evaluation
# seed; the preset's own seed 29: the same 200 true robots for every controller), beside the PD inside
# the residual (12/0.8) and the robust tuned PD (20/1.0) on the same pairs, by the same binary.
# Usage: eval.sh BINARY SEED...   (run from the repository root)
set -u
B=$1; shift; L=configs/randomize/lab.toml; R=runs/robust-apg
for s in "$@"; do
  $B eval --policy $R/seed-$s/policy.safetensors --episodes 200 --backend cpu --perturb $L --json --out $R/seed-$s/eval-lab > /dev/null
  $B eval --policy $R/seed-$s/policy.safetensors --episodes 200 --backend cpu --perturb none --json --out $R/seed-$s/eval-nominal > /dev/null
done
for w in 12:0.8 20:1.0; do
  $B eval --config configs/robust-apg.toml --controller pd --set control.omega_n=${w%:*} --set control.zeta=${w#*:} --episodes 200 --backend cpu --perturb $L --json --out $R/pd-${w%:*} > /dev/null
  $B eval --config configs/robust-apg.toml --controller pd --set control.omega_n=${w%:*} --set control.zeta=${w#*:} --episodes 200 --backend cpu --perturb none --json --out $R/pd-${w%:*}-nominal > /dev/null
done
