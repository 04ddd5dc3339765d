#!/usr/bin/env bash
# One worker of the reproduction sweep, pinned to one core: takes the next line
# "GROUP CONFIG SEED" of runs/repro/jobs.txt (under a lock, so several workers share the queue),
# trains it on one thread (bf16 matmuls where the CPU has AMX, f32 where not) into
# runs/repro/GROUP/CONFIG/seed-SEED, and resumes a run that was killed (its directory holds a
# `latest` checkpoint) instead of starting it again. CSPR_BIN: the binary (a copy, so that
# rebuilding target/ does not change it between runs); REPRO_ROOT: another root than runs/repro.
#   (setsid nohup scripts/repro-worker.sh 0 >/dev/null 2>&1 &)
set -uo pipefail
core=${1:?usage: repro-worker.sh CORE}
cd "$(dirname "$0")/.."
bin=${CSPR_BIN:-target/release/cspr}
root=${REPRO_ROOT:-runs/repro}
queue=$root/jobs.txt
log=$root/queue.log
while :; do
  job=$(flock "$queue" sh -c 'head -n1 "$0"; sed -i 1d "$0"' "$queue")
  [ -n "$job" ] || break
  read -r group config seed <<<"$job"
  out=$root/$group/$config/seed-$seed
  if [ -e "$out/latest" ]; then
    args=(train --resume "$out")
  else
    # Killed before its first checkpoint: keep what it wrote aside, start it again.
    [ -e "$out" ] && mv "$out" "$out.incomplete-$(date +%s)"
    mkdir -p "$(dirname "$out")"
    args=(train --config "configs/$config.toml" --seed "$seed" --set sac.matmul=bf16 --out "$out")
  fi
  echo "$(date -u +%FT%TZ) core $core start $job ($("$bin" --version 2>/dev/null))" >>"$log"
  taskset -c "$core" "$bin" "${args[@]}" --threads 1 >"$root/$group-$config-seed-$seed.log" 2>&1
  echo "$(date -u +%FT%TZ) core $core end $job rc=$?" >>"$log"
done
