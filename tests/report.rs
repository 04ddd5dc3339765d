//! `cspr report`: runs found under a folder and grouped by their run.json, figures drawn from a
//! spec, a summary with each group's mean and spread; a run directory that cannot be read is named
//! and left out, and the rest are still drawn.
use std::path::Path;

/// A run directory as the trainer leaves it (the files the report reads), with a reward curve
/// of `rows` rows, an evaluation at every second row (row i: `final_error` + 0.1 / (i + 1) m,
/// carried over to the next row as the trainer does) and a final error of `final_error` m.
fn fake_run(dir: &Path, group: &str, seed: u64, final_error: f64, rows: usize) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("run.json"), serde_json::json!({ "group": group, "seed": seed }).to_string()).unwrap();
    let mut w = csv::Writer::from_writer(vec![]);
    for i in 0..rows {
        let row = cspr::metrics::MetricsRow {
            env_steps: 4000 * (i as u64 + 1),
            updates: 4000 * i as u64,
            wall_s: 10.0 * (i + 1) as f64,
            reward_mean: -1.0 + i as f64 / rows as f64 + 0.01 * seed as f64,
            eval_final_error: (i >= 1).then(|| final_error + 0.1 / (((i - 1) | 1) + 1) as f64),
            time_eval_s: (i as u64).div_ceil(2) as f64,
            ..Default::default()
        };
        w.serialize(&row).unwrap();
    }
    std::fs::write(dir.join("metrics.csv"), w.into_inner().unwrap()).unwrap();
    let sub = serde_json::json!({ "final_error": final_error, "final_error_median": final_error, "mean_error": 2.0 * final_error, "success_rate": 0.5 });
    let eval = serde_json::json!({ "all": sub, "holdable": sub, "env_steps": 4000 * rows, "updates": 4000 * rows, "wall_s": 100.0 });
    std::fs::write(dir.join("eval.json"), eval.to_string()).unwrap();
    let mut steps = String::from("step,time,mean_error\n");
    for k in 1..=100 {
        steps.push_str(&format!("{k},{},{}\n", k as f64 * 0.005, final_error + 0.3 / k as f64));
    }
    std::fs::write(dir.join("eval_steps.csv"), steps).unwrap();
}

#[test]
fn report_groups_runs_draws_the_spec_and_skips_what_it_cannot_read() {
    let root = tempfile::tempdir().unwrap();
    let runs = root.path().join("runs");
    for (s, e) in [(0, 0.10), (1, 0.20), (2, 0.30)] {
        fake_run(&runs.join(format!("a/seed-{s}")), "paper-a", s, e, 10);
    }
    fake_run(&runs.join("b/seed-0"), "paper-b", 0, 0.05, 8);
    // A run still going (no final evaluation): named, left out.
    let broken = runs.join("b/seed-1");
    fake_run(&broken, "paper-b", 1, 0.05, 8);
    std::fs::remove_file(broken.join("eval.json")).unwrap();
    let spec = root.path().join("spec.toml");
    std::fs::write(
        &spec,
        "[curves]\nsmooth = 1\nat = [8000, 1000000]\ntail_steps = 20000\n\n[[figure]]\nname = \"fig-reward\"\nkind = \"reward\"\ntitle = \"reward\"\ngroups = [\"paper-a\", \"paper-b\", \"paper-missing\"]\nsmooth = 3\n\n\
         [[figure]]\nname = \"fig-error\"\nkind = \"error\"\ntitle = \"error\"\ngroups = [\"paper-a\"]\n\n\
         [[figure]]\nname = \"fig-empty\"\nkind = \"error\"\ntitle = \"nothing yet\"\ngroups = [\"paper-missing\"]\n",
    )
    .unwrap();
    let out = root.path().join("out");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .arg("report")
        .arg(&runs)
        .arg("--spec")
        .arg(&spec)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("b/seed-1") && err.contains("skipping"), "the unreadable run is named: {err}");
    assert!(err.contains("paper-missing"), "a group without runs is named: {err}");
    for f in ["fig-reward.png", "fig-reward.svg", "fig-error.png", "fig-error.svg", "summary.md", "summary.json"] {
        let m = std::fs::metadata(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(m.len() > 100, "{f} is empty");
    }
    // A figure none of whose groups has a run yet is named and not drawn (no empty axes).
    assert!(err.contains("fig-empty") && !out.join("fig-empty.png").exists(), "{err}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let groups = s["groups"].as_array().unwrap();
    let a = groups.iter().find(|g| g["group"] == "paper-a").unwrap();
    assert_eq!(a["runs"], 3);
    assert!((a["final_error_mean"].as_f64().unwrap() - 0.20).abs() < 1e-12);
    let want_std = (((0.1f64 - 0.2).powi(2) + (0.3f64 - 0.2).powi(2)) / 3.0).sqrt();
    assert!((a["final_error_std"].as_f64().unwrap() - want_std).abs() < 1e-12);
    let b = groups.iter().find(|g| g["group"] == "paper-b").unwrap();
    assert_eq!(b["runs"], 1, "the unreadable run is not counted");
    assert_eq!(s["runs"].as_array().unwrap().len(), 4);
    // Curve statistics of the ramps -1 + i / 10 + 0.01 seed (env steps 4000 (i + 1)): 90% of the
    // way from first to last is first reached at i = 9; the reward at 8k steps is row i = 1.
    let c = &a["curve"];
    assert_eq!(c["converged_at"][0].as_f64(), Some(40000.0));
    assert_eq!(c["max_drop"][0].as_f64(), Some(0.0));
    assert!((c["at"][0][1].as_f64().unwrap() - (-0.9 + 0.01)).abs() < 1e-12);
    assert!((c["at"][0][2].as_f64().unwrap() - 0.01 * (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
    assert_eq!(c["at"][1][3], 0, "no run reaches 1M steps");
    // Evaluations at rows 1, 3, 5, 7, 9 (8k, 16k, ..., 40k steps); the last 20k steps hold rows 5,
    // 7 and 9, so each run's tail is its final error + 0.1 (1/6 + 1/8 + 1/10) / 3.
    let tail = 0.1 * (1.0 / 6.0 + 1.0 / 8.0 + 1.0 / 10.0) / 3.0;
    assert!((a["tail_final_error_mean"].as_f64().unwrap() - (0.20 + tail)).abs() < 1e-12);
    assert!((a["tail_final_error_std"].as_f64().unwrap() - want_std).abs() < 1e-12);
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("reward at 8k") && md.contains("converged at"), "{md}");
    assert!(md.contains("final error over the last 20k steps") && md.contains(&format!("{:.1} ±", 1e3 * (0.20 + tail))), "{md}");
}

#[test]
fn smoothing_is_a_trailing_mean() {
    let c: Vec<(f64, f64)> = (0..6).map(|i| (i as f64, i as f64)).collect();
    let s = cspr::report::smooth(&c, 3);
    let want = [0.0, 0.5, 1.0, 2.0, 3.0, 4.0];
    for ((x, y), (i, w)) in s.iter().zip(want.iter().enumerate()) {
        assert_eq!(*x, i as f64);
        assert!((y - w).abs() < 1e-12, "{y} vs {w}");
    }
}

/// metrics.csv as scripts/sb3-peer.py writes it: cspr's core columns, not its learner's.
const PEER_HEADER: &str = "env_steps,updates,wall_s,env_steps_per_s,updates_per_s,reward_mean,episode_return,train_error,\
critic_loss,actor_loss,alpha,ent_coef_loss,eval_mean_error,eval_final_error,eval_success,eval_holdable_final_error,\
eval_holdable_success,invalid_actions,time_eval_s";

#[test]
fn a_peers_run_with_fewer_metrics_columns_is_read_and_drawn_beside_cspr_runs() {
    let root = tempfile::tempdir().unwrap();
    let runs = root.path().join("runs");
    fake_run(&runs.join("cspr/seed-0"), "paper-a", 0, 0.10, 10);
    let peer = runs.join("sb3/seed-1");
    fake_run(&peer, "sb3-paper-a", 1, 0.30, 10);
    let mut csv = format!("{PEER_HEADER}\n");
    for i in 0..10 {
        csv.push_str(&format!("{},{},{},1.0,1.0,{},,0.5,0.1,-1.0,0.2,-0.3,,,,,,0,0.0\n", 4000 * (i + 1), 4000 * i, 10 * (i + 1), -1.0 + 0.05 * i as f64));
    }
    std::fs::write(peer.join("metrics.csv"), csv).unwrap();
    let rows = cspr::metrics::read_metrics(&peer.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 10);
    assert_eq!((rows[9].env_steps, rows[9].reward_mean, rows[9].entropy), (40000, -1.0 + 0.45, None));
    let spec = root.path().join("spec.toml");
    std::fs::write(&spec, "[[figure]]\nname = \"vs\"\nkind = \"reward\"\ntitle = \"cspr against a peer\"\ngroups = [\"paper-a\", \"sb3-paper-a\"]\n").unwrap();
    let out = root.path().join("out");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["report".as_ref(), runs.as_os_str(), "--spec".as_ref(), spec.as_os_str(), "--out".as_ref(), out.as_os_str()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("skipping"), "{err}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let peer_group = s["groups"].as_array().unwrap().iter().find(|g| g["group"] == "sb3-paper-a").expect("the peer's group");
    assert_eq!(peer_group["runs"], 1);
    // The peer logs no evaluation during training: its final one (eval.json) is the tail.
    assert_eq!(peer_group["tail_final_error_mean"].as_f64(), Some(0.30));
    assert!(out.join("vs.png").exists());
}

#[test]
fn a_malformed_metrics_row_is_an_error_and_a_cut_short_last_row_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.csv");
    let good = format!("{PEER_HEADER}\n4000,3745,10,1,1,-0.5,,0.5,,,,,,,,,,0,0\n");
    std::fs::write(&path, format!("{good}8000,7745,20,1,1,-0.4,,0.4,,,,,,,,,,0,0\n12000,11745,3")).unwrap();
    assert_eq!(cspr::metrics::read_metrics(&path).unwrap().len(), 2, "a crash's half row ends the file");
    std::fs::write(&path, format!("{good}8000,7745,twenty,1,1,-0.4,,0.4,,,,,,,,,,0,0\n12000,11745,30,1,1,-0.3,,0.3,,,,,,,,,,0,0\n")).unwrap();
    let e = format!("{:#}", cspr::metrics::read_metrics(&path).unwrap_err());
    assert!(e.contains("metrics.csv") && e.contains("row 2"), "{e}");
}

/// Every shipped report spec parses, draws at least one figure, and names only groups a shipped
/// config produces (a run's group is its config's name; an SB3 peer run's is "sb3-" + that name),
/// so no figure of a shipped spec comes out empty for want of a misspelt group.
#[test]
fn shipped_report_specs_parse_and_name_only_groups_of_shipped_configs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let configs: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .filter_map(|e| {
            let p = e.unwrap().path();
            (p.extension()? == "toml").then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
        })
        .collect();
    let mut specs = 0;
    for e in std::fs::read_dir(root.join("report")).unwrap() {
        let p = e.unwrap().path();
        let spec = cspr::report::ReportSpec::from_file(&p).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
        assert!(!spec.figure.is_empty(), "{}: no figures", p.display());
        for f in &spec.figure {
            for g in &f.groups {
                let config = g.strip_prefix("sb3-").unwrap_or(g);
                assert!(configs.iter().any(|c| c == config), "{}: figure {} names group {g}, which no shipped config makes", p.display(), f.name);
            }
        }
        specs += 1;
    }
    assert!(specs >= 3, "expected the shipped report specs, found {specs}");
}

/// The summary's provenance table: a run with a recorded run.json shows what made it, a resumed
/// one how its last process ended, a backfilled one says so, and a run from before provenance
/// (run.json with group and seed only) shows "-".
#[test]
fn the_summary_shows_each_runs_provenance_and_dashes_for_old_runs() {
    let root = tempfile::tempdir().unwrap();
    let runs = root.path().join("runs");
    let new = runs.join("new/seed-0");
    let old = runs.join("old/seed-1");
    let back = runs.join("back/seed-2");
    fake_run(&new, "fast", 0, 0.01, 4);
    fake_run(&old, "fast", 1, 0.02, 4);
    fake_run(&back, "fast", 2, 0.03, 4);
    // The old run's eval.json says how it ended (eval.json had it before run.json did).
    let mut e: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(old.join("eval.json")).unwrap()).unwrap();
    e["stopped_by"] = "steps".into();
    std::fs::write(old.join("eval.json"), e.to_string()).unwrap();
    let prov = serde_json::json!({
        "source": "recorded", "cspr_version": "0.1.0", "git_commit": "0123456789abcdef0123", "git_dirty": true,
        "cpu_model": "Test CPU | 9000", "cpu_features": ["avx2", "fma"], "matmul_requested": "bf16", "matmul_ran": "f32",
        "threads": 2, "env_backend": "gpu", "adapter": "llvmpipe (Vulkan)", "learner_device": "cpu",
        "command_line": ["cspr", "train"], "started_utc": "2026-12-22T01:30:00Z", "ended_utc": null,
        "planned_env_steps": 16000, "done_env_steps": null, "stopped_by": null });
    let mut resume = prov.clone();
    resume["started_utc"] = "2026-12-22T02:00:00Z".into();
    resume["ended_utc"] = "2026-12-22T02:01:00Z".into();
    resume["done_env_steps"] = 16000.into();
    resume["stopped_by"] = "max_wall_s".into();
    let run_json = serde_json::json!({ "group": "fast", "seed": 0, "provenance": prov, "resumes": [resume] });
    std::fs::write(new.join("run.json"), run_json.to_string()).unwrap();
    let backfilled = serde_json::json!({ "group": "fast", "seed": 2, "provenance": {
        "source": "backfilled: REPRODUCTION.md's table", "cspr_version": "0.1.0", "git_commit": null, "git_dirty": null,
        "cpu_model": null, "cpu_features": [], "matmul_requested": "bf16", "matmul_ran": "f32", "threads": null,
        "env_backend": "gpu", "adapter": null, "learner_device": "cpu", "command_line": [], "started_utc": null,
        "ended_utc": null, "planned_env_steps": 16000, "done_env_steps": null, "stopped_by": null } });
    std::fs::write(back.join("run.json"), backfilled.to_string()).unwrap();
    let out = root.path().join("out");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
        .args(["report".as_ref(), runs.as_os_str(), "--out".as_ref(), out.as_os_str()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("skipping"), "{err}");
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    let table = &md[md.find("Provenance").expect("a provenance table")..];
    let row = |dir: &Path| -> Vec<String> {
        let line = table.lines().find(|l| l.starts_with(&format!("| {} |", dir.display()))).unwrap_or_else(|| panic!("no row for {}: {table}", dir.display()));
        line.trim_matches('|').split('|').map(|c| c.trim().to_string()).collect()
    };
    let header: Vec<String> = table.lines().find(|l| l.starts_with("| run |")).unwrap().trim_matches('|').split('|').map(|c| c.trim().to_string()).collect();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}: {header:?}"));
    let r = row(&new);
    assert_eq!(r[col("group")], "fast");
    assert_eq!(r[col("seed")], "0");
    assert_eq!(r[col("cspr (commit)")], "0.1.0 (0123456789, dirty)");
    assert_eq!(r[col("cpu")], "Test CPU / 9000", "a | inside a cell would split the row");
    assert_eq!(r[col("matmul asked / ran")], "bf16 / f32");
    assert_eq!(r[col("threads")], "2");
    assert_eq!(r[col("adapter")], "llvmpipe (Vulkan)");
    assert_eq!(r[col("backend")], "gpu");
    assert_eq!(r[col("started (UTC)")], "2026-12-22T01:30:00Z", "the run's start, not its resume's");
    assert_eq!(r[col("stopped by")], "max_wall_s", "how the last process ended");
    assert_eq!(r[col("resumes")], "1");
    let r = row(&old);
    assert_eq!(r.len(), header.len());
    for c in ["cspr (commit)", "cpu", "matmul asked / ran", "threads", "adapter", "backend", "started (UTC)"] {
        assert_eq!(r[col(c)], "-", "{c} of a run without provenance");
    }
    assert_eq!(r[col("stopped by")], "steps", "from eval.json");
    assert_eq!(row(&back)[col("stopped by")], "-", "known from neither file");
    let r = row(&back);
    assert_eq!(r[col("cspr (commit)")], "0.1.0 [backfilled]");
    assert_eq!((r[col("threads")].as_str(), r[col("cpu")].as_str()), ("-", "-"), "null facts show as -");
    // summary.json carries the same facts.
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let run = s["runs"].as_array().unwrap().iter().find(|r| r["seed"] == 0).unwrap();
    assert_eq!(run["provenance"]["matmul_ran"], "f32");
    assert_eq!(run["provenance"]["resumes"], 1);
    let run = s["runs"].as_array().unwrap().iter().find(|r| r["seed"] == 1).unwrap();
    assert!(run["provenance"]["cspr_version"].is_null());
}
