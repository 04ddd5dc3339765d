#!/usr/bin/env python3
"""Copy docs/figures/repro/summary.md (written by `cspr report`) into docs/REPRODUCTION.md's
"## Every run" section: the section's own prose (up to its first table line) is kept, the tables
after it replaced, up to the next "## " heading.
    python3 scripts/splice-summary.py
"""
import pathlib
import sys

doc = pathlib.Path("docs/REPRODUCTION.md")
summary = pathlib.Path("docs/figures/repro/summary.md").read_text()
text = doc.read_text()
start = "## Every run\n"
if start not in text:
    sys.exit(f"{doc}: no '{start.strip()}' section to replace")
head, rest = text.split(start, 1)
cut = rest.find("\n## ")
body, tail = (rest, "") if cut < 0 else (rest[:cut + 1], rest[cut + 1:])
lines = body.splitlines(keepends=True)
first_table = next((i for i, ln in enumerate(lines) if ln.startswith("|")), len(lines))
intro = "".join(lines[:first_table])
doc.write_text(head + start + intro + summary.rstrip("\n") + "\n\n" + tail)
print(f"{doc}: '{start.strip()}' tables replaced from docs/figures/repro/summary.md")
