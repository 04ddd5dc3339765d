#!/usr/bin/env bash
# Copy what `cspr report` reads from every run directory under SRC (config.toml, run.json,
# metrics.csv, eval.json, eval_steps.csv, eval_episodes.csv; no checkpoints, no policies) into the same layout under
# DST, so the figures can be redrawn from the repository:  scripts/collect-runs.sh runs/repro results/repro/runs
set -euo pipefail
src=${1:?usage: collect-runs.sh SRC DST}
dst=${2:?usage: collect-runs.sh SRC DST}
find "$src" -name metrics.csv -printf '%h\n' | sort | while read -r run; do
  rel=${run#"$src"/}
  # A run still going (or killed before its end) has no final evaluation: leave it out.
  if [ ! -f "$run/eval.json" ]; then
    echo "skipping $rel: not finished (no eval.json)" >&2
    continue
  fi
  mkdir -p "$dst/$rel"
  for f in config.toml run.json metrics.csv eval.json eval_steps.csv eval_episodes.csv; do
    [ -f "$run/$f" ] && cp "$run/$f" "$dst/$rel/$f"
  done
  echo "$rel"
done
