#!/usr/bin/env bash
cd /work/runs/s28/tpaths
while pgrep -f "tq.sh s4-circle:0" >/dev/null; do sleep 15; done
CORE=1 ./tq.sh s8-large:1 s8-circle:2 s8-fig8:2 s8-large:2 >> tq1.log 2>&1
