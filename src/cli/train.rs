//! `cspr train`: one run, several seeds (one after another, or side by side with `--jobs`), or
//! `--resume` of one or more run directories.
use super::ConfigArgs;
use crate::config::ConfigError;
use crate::trainer::schedule::{self, log_path, Task};
use crate::trainer::{refuse_existing_run, AnyTrainer, Progress, RunSummary};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub(super) struct Args {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// Seed (overrides train.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Several seeds, each in DIR/seed-N (one after another, or --jobs at a time).
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Run directory (default: runs/<config name>-seed<seed>; with --seeds, runs/<config name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue these runs from their latest checkpoints (several: one after another, or --jobs at a time).
    #[arg(long, value_name = "DIR", num_args = 1.., conflicts_with_all = ["seed", "seeds", "out"])]
    resume: Vec<PathBuf>,
    /// Runs side by side (--seeds, several --resume): each in its own process, its output in
    /// DIR/seed-N.log; a failed run does not stop the others. Default: 1.
    #[arg(long)]
    jobs: Option<usize>,
    /// Threads each update is split over (sets train.threads; default: every core, or the cores
    /// divided among the --jobs).
    #[arg(long)]
    threads: Option<usize>,
    /// Leave the replay buffer out of checkpoints (smaller; resume is then not exact).
    #[arg(long)]
    no_checkpoint_replay: bool,
}

pub(super) fn run(a: Args) -> Result<()> {
    let jobs = a.jobs.unwrap_or(1);
    if jobs == 0 {
        return Err(ConfigError::new("--jobs", "must be at least 1").into());
    }
    let cores = crate::device::cores();
    if let Some(t) = a.threads {
        if t == 0 || t > cores {
            return Err(ConfigError::new("--threads", format!("{t}: must be in 1..={cores} (the cores this process may use); omit it to use them all")).into());
        }
    }
    // Side by side, the runs share the cores.
    let threads = a.threads.or((jobs > 1).then(|| (cores / jobs).max(1)));
    if !a.resume.is_empty() {
        if jobs > 1 && a.resume.len() > 1 {
            let tasks = a
                .resume
                .iter()
                .map(|d| {
                    let mut args: Vec<String> = vec!["train".into(), "--resume".into(), d.display().to_string()];
                    if let Some(t) = threads {
                        args.extend(["--threads".into(), t.to_string()]);
                    }
                    Task { args, log: log_path(d) }
                })
                .collect();
            return run_side_by_side(tasks, jobs);
        }
        for dir in &a.resume {
            let mut t = AnyTrainer::resume(dir)?;
            if let Some(n) = threads {
                t.set_threads(n)?;
            }
            eprintln!("resuming {} at {} env steps", dir.display(), t.env_steps());
            print_summary(&t.run(&mut Bar::default())?);
        }
        return Ok(());
    }
    let (mut cfg, name) = a.cfg.load()?;
    if a.no_checkpoint_replay {
        cfg.train.checkpoint_replay = false;
    }
    if let Some(t) = a.threads {
        cfg.train.threads = t;
    }
    if a.seeds.is_empty() {
        let s = a.seed.unwrap_or(cfg.train.seed);
        let dir = a.out.clone().unwrap_or_else(|| fresh_dir(PathBuf::from(format!("runs/{name}-seed{s}"))));
        return train_one(&cfg, &name, s, &dir);
    }
    let base = a.out.clone().unwrap_or_else(|| fresh_dir(PathBuf::from(format!("runs/{name}"))));
    if jobs == 1 {
        for &s in &a.seeds {
            train_one(&cfg, &name, s, &base.join(format!("seed-{s}")))?;
        }
        return Ok(());
    }
    // Refuse before starting anything if a run directory is taken.
    for &s in &a.seeds {
        refuse_existing_run(&base.join(format!("seed-{s}")))?;
    }
    std::fs::create_dir_all(&base).with_context(|| format!("cannot create {}", base.display()))?;
    let tasks = a
        .seeds
        .iter()
        .map(|&s| {
            let dir = base.join(format!("seed-{s}"));
            let mut args: Vec<String> = vec!["train".into()];
            if let Some(c) = &a.cfg.config {
                args.extend(["--config".into(), c.display().to_string()]);
            }
            for kv in &a.cfg.sets {
                args.extend(["--set".into(), kv.clone()]);
            }
            if a.no_checkpoint_replay {
                args.push("--no-checkpoint-replay".into());
            }
            if let Some(t) = threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            args.extend(["--seed".into(), s.to_string(), "--out".into(), dir.display().to_string()]);
            Task { args, log: log_path(&dir) }
        })
        .collect();
    run_side_by_side(tasks, jobs)
}

fn train_one(cfg: &crate::config::Config, name: &str, seed: u64, dir: &Path) -> Result<()> {
    let mut c = cfg.clone();
    c.train.seed = seed;
    eprintln!("training {name} (seed {seed}) into {}", dir.display());
    let mut t = AnyTrainer::create(&c, dir, name)?;
    print_summary(&t.run(&mut Bar::default())?);
    Ok(())
}

/// `cspr <task>` for every task (`trainer::schedule`), at most `jobs` at a time, told on stderr.
fn run_side_by_side(tasks: Vec<Task>, jobs: usize) -> Result<()> {
    let exe = std::env::current_exe().context("cannot find the cspr executable to start the runs")?;
    schedule::run_tasks(&exe, tasks, jobs, |e| match e {
        schedule::Event::Started(what) => eprintln!("started {what}"),
        schedule::Event::Finished(what) => eprintln!("finished {what}"),
        schedule::Event::Failed(what) => eprintln!("FAILED {what}"),
    })
}

/// `base`, or `base-2`, `base-3`, ... : the first that does not exist.
fn fresh_dir(base: PathBuf) -> PathBuf {
    if !base.exists() {
        return base;
    }
    (2..).map(|k| PathBuf::from(format!("{}-{k}", base.display()))).find(|p| !p.exists()).unwrap_or(base)
}

/// The progress bar (hidden when stderr is not a terminal: then one line per log row). The
/// trainer's message leads with the time left (`ETA m:ss`, from the pace of the last log rows).
#[derive(Default)]
struct Bar(Option<indicatif::ProgressBar>);

impl Progress for Bar {
    fn start(&mut self, total: u64, done: u64) {
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps {per_sec} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_position(done);
        self.0 = Some(bar);
    }
    fn update(&mut self, env_steps: u64, message: &str) {
        if let Some(b) = &self.0 {
            b.set_position(env_steps);
            b.set_message(message.to_string());
            if b.is_hidden() {
                eprintln!("[{env_steps} steps] {message}");
            }
        }
    }
    fn finish(&mut self, message: &str) {
        if let Some(b) = self.0.take() {
            b.finish_with_message(message.to_string());
        }
        eprintln!("{message}");
    }
}

fn print_summary(s: &RunSummary) {
    let e = &s.eval;
    let t = &s.times;
    eprintln!(
        "{}: {} env steps, {} updates in {:.1} s ({:.0} env-steps/s, {:.1} updates/s)",
        s.dir.display(),
        s.env_steps,
        s.updates,
        s.wall_s,
        s.env_steps as f64 / s.wall_s.max(1e-9),
        s.updates as f64 / s.wall_s.max(1e-9)
    );
    eprintln!(
        "time: env {:.1} s, transfer {:.1} s, actor {:.1} s, updates {:.1} s, eval {:.1} s, checkpoints {:.1} s",
        t.env, t.transfer, t.actor, t.update, t.eval, t.checkpoint
    );
    eprintln!(
        "eval ({} pairs): final error {:.2} mm (median {:.2}), success {:.1}%, mean error {:.2} mm; holdable targets ({}): final {:.2} mm, success {:.1}%; {} targets cannot be held at rest",
        e.all.episodes,
        e.all.final_error * 1e3,
        e.all.final_error_median * 1e3,
        e.all.success_rate * 100.0,
        e.all.mean_error * 1e3,
        e.holdable.episodes,
        e.holdable.final_error * 1e3,
        e.holdable.success_rate * 100.0,
        e.unholdable_count
    );
    // Last, so a run cut short cannot be missed.
    match s.stopped_by {
        crate::trainer::StoppedBy::Steps => eprintln!("ended on its step budget: {} of {} planned env steps", s.env_steps, s.planned_env_steps),
        by => eprintln!(
            "STOPPED EARLY by {}: {} of {} planned env steps ({:.0}%); the policy had less training than planned",
            by.field(),
            s.env_steps,
            s.planned_env_steps,
            100.0 * s.env_steps as f64 / s.planned_env_steps.max(1) as f64
        ),
    }
}
