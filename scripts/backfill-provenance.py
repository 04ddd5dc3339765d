#!/usr/bin/env python3
"""Add a "provenance" object (COORD.md's run.json contract) to the committed runs under results/ that
were made before cspr recorded one, from what docs/REPRODUCTION.md's "which binary made which run"
table, its stop notes and the README's machine marks (*, †, ‡, §) state; every fact not stated is null.

    python3 scripts/backfill-provenance.py            # rewrite run.json of every known run
    python3 scripts/backfill-provenance.py --check    # exit 1 if any run.json differs from what it would write

Idempotent: the provenance is rebuilt from the facts below and the run's own files (its config.toml
for the requested matmul, threads, backends and planned steps; its metrics.csv for the steps done
and the stop), so running it twice changes nothing. A run.json whose provenance says "recorded"
(written by cspr itself) is never touched. Run scripts/manifest.py afterwards (the sha256s change).
"""
import argparse
import csv
import json
import pathlib
import re
import sys

try:
    import tomllib
except ModuleNotFoundError:  # python < 3.11
    import tomli as tomllib

SOURCE_REPRO = "backfilled: docs/REPRODUCTION.md table"
SOURCE_README = "backfilled: README.md machine marks (Classical baseline)"

# The machines, as the documents describe them. cpu_features: the instruction sets the documents
# say the CPU has (what decides the matmul path), not a run-time detection.
SKYLAKE = ("Intel Xeon Skylake-SP, 2.0 GHz (KVM guest, 2 cores)", ["avx2", "fma", "avx512f"])
EPYC = ("AMD EPYC Zen 3 (KVM guest, 2 cores)", ["avx2", "fma"])
SPR = ("Intel Xeon Sapphire Rapids (KVM guest, 2 cores)", ["avx2", "fma", "avx512f", "amx-bf16"])

# The commits the table names (short hashes; written in full, from git, where the history has them).
COMMITS = ("6cbd3fd", "9f34502", "6e3d674", "fecd2e7", "61c10b6", "eedb3a2")

# docs/REPRODUCTION.md, "Which binary made which run": (model, config, seed) -> (commit, machine).
REPRO_TABLE = {}
for cfg in ("paper-r1", "paper-r2", "paper-r3"):
    REPRO_TABLE[("walls", cfg, 0)] = ("6cbd3fd", SKYLAKE)
for cfg in ("paper-euler-dt0.01", "paper-rk4-dt0.01"):
    for s in (0, 1, 2):
        REPRO_TABLE[("walls", cfg, s)] = ("6cbd3fd", SKYLAKE)
REPRO_TABLE[("free", "paper-free-r1", 0)] = ("9f34502", SKYLAKE)
REPRO_TABLE[("free", "paper-free-r3", 0)] = ("9f34502", SKYLAKE)
REPRO_TABLE[("free", "paper-free-r2", 0)] = ("6e3d674", SKYLAKE)
REPRO_TABLE[("walls", "paper-r3", 1)] = ("6e3d674", SKYLAKE)
for cfg in ("paper-free-r1", "paper-free-r2", "paper-free-r3"):
    REPRO_TABLE[("free", cfg, 1)] = ("fecd2e7", SKYLAKE)
REPRO_TABLE[("free", "paper-free-r1", 2)] = ("fecd2e7", SKYLAKE)
REPRO_TABLE[("walls", "paper-r3", 2)] = ("fecd2e7", SKYLAKE)
REPRO_TABLE[("free", "paper-free-r3", 2)] = ("61c10b6", EPYC)
REPRO_TABLE[("free", "paper-free-r2", 2)] = ("eedb3a2", SPR)
for cfg in ("paper-r1", "paper-r2"):
    for s in (1, 2):
        REPRO_TABLE[("walls", cfg, s)] = ("eedb3a2", SPR)


def full_commits(repo: pathlib.Path) -> dict:
    import subprocess
    out = {}
    for short in COMMITS:
        try:
            out[short] = subprocess.run(["git", "-C", str(repo), "rev-parse", short], check=True,
                                        capture_output=True, text=True).stdout.strip()
        except (subprocess.CalledProcessError, FileNotFoundError):
            out[short] = short  # a shallow clone: keep the short hash the table gives
    return out


def matmul_ran(requested: str, features) -> str:
    # bf16 products run only on AMX; elsewhere cspr falls back to f32 (with a note on stderr).
    if requested == "bf16" and features is not None and "amx-bf16" in features:
        return "bf16-amx"
    return "f32"


def last_metrics_row(run: pathlib.Path):
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    return rows[-1] if rows else None


def base(run: pathlib.Path, source: str, machine, commit, version="0.1.0", command_line=None,
         started=None, ended=None, cspr=True) -> dict:
    cfg = tomllib.loads((run / "config.toml").read_text())
    train = cfg["train"]
    requested = cfg["sac"]["matmul"]
    cpu_model, features = machine if machine else (None, None)
    last = last_metrics_row(run)
    done = int(float(last["env_steps"])) if last else None
    planned = int(train["total_env_steps"])
    stopped = None
    if done is not None and done >= planned:
        stopped = "steps"
    elif last is not None and train.get("max_wall_s", 0) > 0 and float(last["wall_s"]) >= float(train["max_wall_s"]):
        stopped = "max_wall_s"
    return {
        "source": source,
        "cspr_version": version if cspr else None,
        "git_commit": commit,
        "git_dirty": None,
        "cpu_model": cpu_model,
        "cpu_features": features,
        "matmul_requested": requested,
        "matmul_ran": matmul_ran(requested, features) if cspr else "f32",
        "threads": int(train["threads"]) if cspr else None,
        "env_backend": train["backend"] if cspr else "cpu",
        "adapter": None,
        "learner_device": train["device"] if cspr else "cpu",
        "command_line": command_line,
        "started_utc": started,
        "ended_utc": ended,
        "planned_env_steps": planned,
        "done_env_steps": done,
        "stopped_by": stopped,
    }


def queue_times(log: pathlib.Path) -> dict:
    """scripts/repro-worker.sh's queue.log: (config, seed) -> (start, end) in UTC."""
    starts, ends = {}, {}
    for line in log.read_text().splitlines():
        m = re.match(r"(\S+) core \d+ (start|end) (\w+) (\S+) (\d+)", line)
        if m:
            when, what, _model, cfg, seed = m.groups()
            (starts if what == "start" else ends)[(cfg, int(seed))] = when
    return {k: (starts.get(k), ends.get(k)) for k in starts}


def plan(root: pathlib.Path, commits: dict) -> dict:
    """run directory -> provenance, for every run whose facts the documents state."""
    out = {}
    for (model, cfg, seed), (short, machine) in REPRO_TABLE.items():
        run = root / "results/repro/runs" / model / cfg / f"seed-{seed}"
        out[run] = base(run, SOURCE_REPRO, machine, commits[short])
    # The walls sweep in one go: commit eedb3a2 on the Sapphire Rapids VM, two repro-worker.sh workers.
    times = queue_times(root / "results/sweep-amx/queue.log")
    for run in sorted((root / "results/sweep-amx/runs/walls").glob("*/seed-*")):
        cfg, seed = run.parent.name, int(run.name.split("-")[1])
        start, end = times.get((cfg, seed), (None, None))
        cmd = ["cspr", "train", "--config", f"configs/{cfg}.toml", "--seed", str(seed), "--set",
               "sac.matmul=bf16", "--out", f"runs/sweep15/walls/{cfg}/seed-{seed}", "--threads", "1"]
        out[run] = base(run, SOURCE_REPRO, SPR, commits["eedb3a2"], command_line=cmd, started=start, ended=end)
    # Seven seeds a side on walls r3: cspr seeds 3-6 and SB3 seeds 3-6 on the AMD EPYC VM, f32.
    for seed in (3, 4, 5, 6):
        run = root / f"results/vs-sb3/extra-seeds/paper-r3/seed-{seed}"
        cmd = ["cspr", "train", "--config", "configs/paper-r3.toml", "--seeds", str(seed), "--jobs", "1",
               "--threads", "1", "--out", "runs/repro/walls/paper-r3"]
        out[run] = base(run, SOURCE_REPRO, EPYC, None, command_line=cmd)
        run = root / f"results/vs-sb3/extra-seeds/sb3/walls-r3-seed-{seed}"
        cmd = ["scripts/sb3-peer.py", "--config", "configs/paper-r3.toml", "--seed", str(seed), "--steps", "200000"]
        out[run] = base(run, SOURCE_REPRO, EPYC, None, command_line=cmd, cspr=False)
    # SB3 seeds 0-2 (REPRODUCTION.md's SB3 section): the AMD EPYC VM, but walls r1 seed 2 (machine not stated).
    for run in sorted((root / "results/vs-sb3/sb3").glob("*-seed-*")):
        machine = None if run.name == "walls-r1-seed-2" else EPYC
        out[run] = base(run, SOURCE_REPRO, machine, None, cspr=False)
    # Classical baseline (README): residual-pd.toml seeds 0-2 (‡ Sapphire Rapids, bf16 on AMX), the same
    # on the AMD EPYC VM (§, f32), apg-pd.toml seeds 0-2 (†, AMD EPYC, f32, one thread).
    for seed in (0, 1, 2):
        out[root / f"results/residual-pd/seed-{seed}"] = base(
            root / f"results/residual-pd/seed-{seed}", SOURCE_README, SPR, None)
        for variant in ("shipped", "critic-128"):
            run = root / f"results/residual-pd/amd-epyc/{variant}/seed-{seed}"
            out[run] = base(run, SOURCE_README, EPYC, None)
        run = root / f"results/apg-pd/seed-{seed}"
        out[run] = base(run, SOURCE_README, EPYC, None)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--root", type=pathlib.Path, default=pathlib.Path("."))
    args = ap.parse_args()
    root = args.root
    differ = 0
    for run, prov in plan(root, full_commits(root)).items():
        path = run / "run.json"
        if not path.is_file():
            print(f"{path}: missing", file=sys.stderr)
            return 2
        old = path.read_text()
        rj = json.loads(old)
        if rj.get("provenance", {}).get("source") == "recorded":
            continue
        new_rj = {"group": rj["group"], "seed": rj["seed"], "provenance": prov}
        new_rj.update({k: v for k, v in rj.items() if k not in new_rj})
        new = json.dumps(new_rj, indent=2, ensure_ascii=False) + "\n"
        if new != old:
            differ += 1
            if not args.check:
                path.write_text(new)
    print(f"{differ} run.json {'differ' if args.check else 'written'}")
    return 1 if args.check and differ else 0


if __name__ == "__main__":
    sys.exit(main())
