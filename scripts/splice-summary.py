#!/usr/bin/env python3
"""Copy docs/figures/repro/summary.md (written by `cspr report`) into docs/REPRODUCTION.md's "## Every run"
section, between its heading and "## Against Stable-Baselines3", keeping the section's intro.
    python3 scripts/splice-summary.py
"""
import pathlib
import sys

doc = pathlib.Path("docs/REPRODUCTION.md")
summary = pathlib.Path("docs/figures/repro/summary.md").read_text()
text = doc.read_text()
start, end = "## Every run\n", "## Against Stable-Baselines3\n"
if start not in text or end not in text:
    sys.exit(f"{doc}: no '{start.strip()}' ... '{end.strip()}' section to replace")
head, rest = text.split(start, 1)
_, tail = rest.split(end, 1)
intro = (
    "\nFinal error on the evaluation set (100 pairs, seed 12345), wall time, and the training-reward curve\n"
    "statistics of every finished run: `docs/figures/repro/summary.md`, written by\n"
    "`cspr report results/repro/runs --spec configs/report/paper.toml --out docs/figures/repro`, copied here:\n\n"
)
doc.write_text(head + start + intro + summary.rstrip("\n") + "\n\n" + end + tail)
print(f"{doc}: '{start.strip()}' replaced from docs/figures/repro/summary.md")
