//! The `cspr` command line: a thin layer over the library.
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use cspr::config::{Backend, Config, ConfigError, Integrator};
use cspr::env::{self, dynamics, Input, ACT_DIM, OBS_DIM};
use cspr::eval::{self, Driver, EvalSet};
use cspr::sac::Actor;
use cspr::trainer::{Progress, Trainer};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "cspr", version, about = "Soft Actor-Critic for a cable-suspended parallel robot, thousands of environments on the GPU")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum Controller {
    Pd,
}

#[derive(clap::Args, Clone, Default)]
struct ConfigArgs {
    /// TOML config (default: the embedded configs/fast.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a field: --set train.num_envs=64 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// The adapters found, the one chosen and why, its limits.
    Info,
    /// Train SAC; writes config.toml, metrics.csv, checkpoints, policy.safetensors, eval.json.
    Train {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Seed (overrides train.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Several seeds, one after another, each in DIR/seed-N.
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
        /// Run directory (default: runs/<config name>-seed<seed>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in DIR from its latest checkpoint.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["seed", "seeds", "out"])]
        resume: Option<PathBuf>,
        /// Leave the replay buffer out of checkpoints (smaller; resume is then not exact).
        #[arg(long)]
        no_checkpoint_replay: bool,
    },
    /// Evaluate a policy or a controller on the fixed, seeded evaluation set.
    Eval {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Exported policy (policy.safetensors); its config is used unless --config is given.
        #[arg(long, conflicts_with = "controller")]
        policy: Option<PathBuf>,
        #[arg(long, value_enum)]
        controller: Option<Controller>,
        /// Number of start/target pairs (default: eval.episodes).
        #[arg(long)]
        episodes: Option<usize>,
        /// Seed of the evaluation set (default: eval.seed).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long, value_enum)]
        backend: Option<BackendArg>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// Write eval.json and eval_steps.csv (mean error at every step) into this directory.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// One episode from a given start: open-loop tensions/actions, a policy or a controller.
    Rollout {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_parser = parse_xy)]
        start: [f64; 2],
        #[arg(long, value_parser = parse_xy)]
        target: [f64; 2],
        #[arg(long)]
        steps: u32,
        /// CSV of tensions in newtons, one row `t1,t2` per step.
        #[arg(long, group = "input")]
        tensions: Option<PathBuf>,
        /// CSV of normalized actions in [-1, 1], one row per step.
        #[arg(long, group = "input")]
        actions: Option<PathBuf>,
        #[arg(long, group = "input")]
        policy: Option<PathBuf>,
        #[arg(long, value_enum, group = "input")]
        controller: Option<Controller>,
        #[arg(long, value_enum)]
        backend: Option<BackendArg>,
        #[arg(long, value_enum)]
        integrator: Option<IntegratorArg>,
        #[arg(long)]
        dt: Option<f64>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Plot runs: training reward (mean and spread over seeds) and evaluation error per step.
    Plot {
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// FIG.png or FIG.svg
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Env steps per second: the full per-step path and the kernel alone.
    Env {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_delimiter = ',', default_value = "1,1024,65536,1048576")]
        envs: Vec<usize>,
        #[arg(long, default_value_t = 100)]
        steps: u32,
        #[arg(long, value_delimiter = ',', value_enum, default_value = "gpu,cpu")]
        backend: Vec<BackendArg>,
        #[arg(long, value_delimiter = ',', value_enum, default_value = "rk4")]
        integrator: Vec<IntegratorArg>,
        #[arg(long)]
        json: bool,
    },
    /// SAC gradient updates per second against the matmul ceiling.
    Sac {
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096,16384")]
        batch: Vec<usize>,
        #[arg(long, default_value_t = 50)]
        updates: usize,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum BackendArg {
    Gpu,
    Cpu,
}
impl From<BackendArg> for Backend {
    fn from(b: BackendArg) -> Self {
        match b {
            BackendArg::Gpu => Backend::Gpu,
            BackendArg::Cpu => Backend::Cpu,
        }
    }
}
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum IntegratorArg {
    Euler,
    Rk4,
}
impl From<IntegratorArg> for Integrator {
    fn from(i: IntegratorArg) -> Self {
        match i {
            IntegratorArg::Euler => Integrator::Euler,
            IntegratorArg::Rk4 => Integrator::Rk4,
        }
    }
}
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum DeviceArg {
    Cpu,
    Cuda,
}

fn parse_xy(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 2 {
        return Err(format!("expected X,Y, got `{s}`"));
    }
    let x: f64 = parts[0].trim().parse().map_err(|_| format!("`{}` is not a number", parts[0]))?;
    let y: f64 = parts[1].trim().parse().map_err(|_| format!("`{}` is not a number", parts[1]))?;
    if !(x.is_finite() && y.is_finite()) {
        return Err(format!("`{s}` is not finite"));
    }
    Ok([x, y])
}

/// The config file (or the embedded default) with the --set overrides; and its name.
fn load_config(args: &ConfigArgs) -> Result<(Config, String), ConfigError> {
    let (base, name, source) = match &args.config {
        Some(p) => (
            Config::from_file(p)?,
            p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "run".into()),
            p.display().to_string(),
        ),
        None => (Config::embedded_default()?, "fast".to_string(), "embedded default".to_string()),
    };
    let cfg = if args.sets.is_empty() { base } else { base.with_overrides(&args.sets, &source)? };
    Ok((cfg, name))
}

struct Bar(Option<indicatif::ProgressBar>);
impl Progress for Bar {
    fn start(&mut self, total: u64, done: u64) {
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps {per_sec} ETA {eta} {msg}")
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

fn fresh_dir(base: PathBuf) -> PathBuf {
    if !base.exists() {
        return base;
    }
    (2..).map(|k| PathBuf::from(format!("{}-{k}", base.display()))).find(|p| !p.exists()).unwrap_or(base)
}

fn train(cfg_args: &ConfigArgs, seed: Option<u64>, seeds: &[u64], out: Option<PathBuf>, resume: Option<PathBuf>, no_replay: bool) -> Result<()> {
    if let Some(dir) = resume {
        let mut t = Trainer::resume(&dir)?;
        eprintln!("resuming {} at {} env steps", dir.display(), t.env_steps());
        let s = t.run(&mut Bar(None))?;
        return print_summary(&s);
    }
    let (mut cfg, name) = load_config(cfg_args)?;
    if no_replay {
        cfg.train.checkpoint_replay = false;
    }
    let seed_list: Vec<u64> = if !seeds.is_empty() { seeds.to_vec() } else { vec![seed.unwrap_or(cfg.train.seed)] };
    for &s in &seed_list {
        let mut c = cfg.clone();
        c.train.seed = s;
        let dir = match (&out, seeds.is_empty()) {
            (Some(d), true) => d.clone(),
            (Some(d), false) => d.join(format!("seed-{s}")),
            (None, true) => fresh_dir(PathBuf::from(format!("runs/{name}-seed{s}"))),
            (None, false) => fresh_dir(PathBuf::from(format!("runs/{name}"))).join(format!("seed-{s}")),
        };
        eprintln!("training {name} (seed {s}) into {}", dir.display());
        let mut t = Trainer::create(&c, &dir)?;
        let run_json = serde_json::json!({ "group": name, "seed": s });
        cspr::checkpoint::write_atomic(&dir.join("run.json"), run_json.to_string().as_bytes())?;
        let summary = t.run(&mut Bar(None))?;
        print_summary(&summary)?;
    }
    Ok(())
}

fn print_summary(s: &cspr::trainer::RunSummary) -> Result<()> {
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
    Ok(())
}

/// The config a policy was trained with (its export metadata), unless --config/--set say otherwise.
fn config_for_policy(args: &ConfigArgs, meta: &std::collections::HashMap<String, String>) -> Result<Config> {
    if args.config.is_some() {
        return Ok(load_config(args)?.0);
    }
    match meta.get("config") {
        Some(text) => {
            let base = Config::from_toml(text, "policy metadata")?;
            Ok(if args.sets.is_empty() { base } else { base.with_overrides(&args.sets, "policy metadata")? })
        }
        None => Ok(load_config(args)?.0),
    }
}

#[allow(clippy::too_many_arguments)]
fn eval_cmd(
    cfg_args: &ConfigArgs,
    policy: Option<PathBuf>,
    controller: Option<Controller>,
    episodes: Option<usize>,
    seed: Option<u64>,
    backend: Option<BackendArg>,
    json: bool,
    out: Option<PathBuf>,
) -> Result<()> {
    let device = candle_core::Device::Cpu;
    let loaded = match &policy {
        Some(p) => Some(Actor::load_exported(p, &device).with_context(|| format!("cannot load policy {}", p.display()))?),
        None => None,
    };
    let cfg = match &loaded {
        Some((_, meta)) => config_for_policy(cfg_args, meta)?,
        None => load_config(cfg_args)?.0,
    };
    let episodes = episodes.unwrap_or(cfg.eval.episodes);
    if episodes == 0 {
        return Err(ConfigError::new("--episodes", "must be at least 1").into());
    }
    let set = EvalSet::from_config(&cfg, episodes, seed.unwrap_or(cfg.eval.seed));
    let backend = backend.map(Backend::from).unwrap_or(cfg.train.backend);
    let mut env = env::make_env(&cfg, backend, episodes)?;
    let driver = match (&loaded, controller) {
        (Some((actor, _)), _) => Driver::Policy { actor, device: &device },
        (None, Some(Controller::Pd)) => Driver::Pd(&cfg.control),
        (None, None) => bail!("eval needs --policy FILE or --controller pd"),
    };
    let report = eval::evaluate(&cfg, env.as_mut(), &driver, &set)?;
    if let Some(dir) = &out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        cspr::checkpoint::write_atomic(&dir.join("eval.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
        eval::write_per_step_csv(&report, &dir.join("eval_steps.csv"))?;
    }
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let a = &report.all;
        let h = &report.holdable;
        println!("{} on {} pairs ({}):", report.driver, a.episodes, report.backend);
        println!("  mean error over the episode  {:8.3} mm", a.mean_error * 1e3);
        println!("  final error mean (median)    {:8.3} mm ({:.3})", a.final_error * 1e3, a.final_error_median * 1e3);
        println!("  success (< {:.0} mm)            {:7.1} %", report.success_threshold * 1e3, a.success_rate * 100.0);
        println!("  holdable targets: {} (final {:.3} mm, success {:.1} %, mean error {:.3} mm); not holdable: {}",
            h.episodes, h.final_error * 1e3, h.success_rate * 100.0, h.mean_error * 1e3, report.unholdable_count);
        println!("  settle time {:?} s, peak tension {:.2} N, at a limit {:.1} % of steps",
            a.settle_time_s.map(|s| (s * 1000.0).round() / 1000.0), a.peak_tension, a.at_limit_fraction * 100.0);
    }
    Ok(())
}

fn read_pairs_csv(path: &Path, steps: u32) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut v = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(|c| c.trim()).collect();
        let parsed: Option<Vec<f32>> = cols.iter().map(|c| c.parse::<f32>().ok()).collect();
        match parsed {
            Some(p) if p.len() == 2 => v.extend(p),
            // A header line is allowed first.
            None if v.is_empty() && ln == 0 => continue,
            _ => bail!("{}:{}: expected two numbers `a,b`, got `{line}`", path.display(), ln + 1),
        }
    }
    let rows = v.len() / 2;
    if rows < steps as usize {
        bail!("{} has {rows} rows, --steps asks for {steps}", path.display());
    }
    v.truncate(steps as usize * 2);
    Ok(v)
}

#[allow(clippy::too_many_arguments)]
fn rollout(
    cfg_args: &ConfigArgs,
    start: [f64; 2],
    target: [f64; 2],
    steps: u32,
    tensions: Option<PathBuf>,
    actions: Option<PathBuf>,
    policy: Option<PathBuf>,
    controller: Option<Controller>,
    backend: Option<BackendArg>,
    integrator: Option<IntegratorArg>,
    dt: Option<f64>,
    out: &Path,
) -> Result<()> {
    let device = candle_core::Device::Cpu;
    let loaded = match &policy {
        Some(p) => Some(Actor::load_exported(p, &device).with_context(|| format!("cannot load policy {}", p.display()))?),
        None => None,
    };
    let mut cfg = match &loaded {
        Some((_, meta)) => config_for_policy(cfg_args, meta)?,
        None => load_config(cfg_args)?.0,
    };
    if let Some(i) = integrator {
        cfg.task.integrator = i.into();
    }
    if let Some(dt) = dt {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new("--dt", format!("must be a positive number, got {dt}")).into());
        }
        cfg.task.dt = dt;
    }
    if steps == 0 {
        return Err(ConfigError::new("--steps", "must be at least 1").into());
    }
    // One episode: no truncation inside the rollout.
    cfg.task.episode_steps = cfg.task.episode_steps.max(steps.saturating_add(1));
    let open_loop = match (&tensions, &actions) {
        (Some(p), _) => Some((read_pairs_csv(p, steps)?, true)),
        (_, Some(p)) => Some((read_pairs_csv(p, steps)?, false)),
        _ => None,
    };
    if open_loop.is_none() && loaded.is_none() && controller.is_none() {
        bail!("rollout needs one of --tensions, --actions, --policy, --controller");
    }
    let prm = dynamics::Params::from_config(&cfg);
    let backend = backend.map(Backend::from).unwrap_or(cfg.train.backend);
    let mut env = env::make_env(&cfg, backend, 1)?;
    env.set_record_tension(true);
    let mut obs = env.reset_to(&[start], &[target])?;
    let mut text = String::from("step,time,x,y,vx,vy,ax,ay,t1,t2,error,reward\n");
    for k in 0..steps as usize {
        let out = if let Some((data, is_tension)) = &open_loop {
            let row = &data[k * ACT_DIM..(k + 1) * ACT_DIM];
            env.step(if *is_tension { Input::Tensions(row) } else { Input::Actions(row) })?
        } else if let Some((actor, _)) = &loaded {
            let a = eval::policy_actions(actor, &device, &obs)?;
            env.step(Input::Actions(&a))?
        } else {
            env.step_pd(&cfg.control)?
        };
        let o: Vec<f64> = out.obs[..OBS_DIM].iter().map(|&x| x as f64).collect();
        let (p, v, a) = dynamics::decode_observation(&o, &prm);
        text.push_str(&format!(
            "{},{:.6},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.6},{:.6},{:.9},{:.9}\n",
            k + 1,
            (k + 1) as f64 * cfg.task.dt,
            p.x, p.y, v.x, v.y, a.x, a.y,
            out.tension[0], out.tension[1], out.error[0], out.reward[0]
        ));
        let done = out.done(0);
        obs = out.obs.clone();
        if done {
            break;
        }
    }
    cspr::checkpoint::write_atomic(out, text.as_bytes())
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Info => {
            println!("{}", cspr::gpu::info_report()?);
            Ok(())
        }
        Cmd::Train { cfg, seed, seeds, out, resume, no_checkpoint_replay } => train(&cfg, seed, &seeds, out, resume, no_checkpoint_replay),
        Cmd::Eval { cfg, policy, controller, episodes, seed, backend, json, out } => {
            eval_cmd(&cfg, policy, controller, episodes, seed, backend, json, out)
        }
        Cmd::Rollout { cfg, start, target, steps, tensions, actions, policy, controller, backend, integrator, dt, out } => {
            rollout(&cfg, start, target, steps, tensions, actions, policy, controller, backend, integrator, dt, &out)
        }
        Cmd::Plot { runs, out } => cspr::plot::plot_runs(&runs, &out),
        Cmd::Bench { what } => {
            let stdout = std::io::stdout();
            let mut lock = stdout.lock();
            match what {
                BenchCmd::Env { cfg, envs, steps, backend, integrator, json } => {
                    let (c, _) = load_config(&cfg)?;
                    let b: Vec<Backend> = backend.into_iter().map(Into::into).collect();
                    let i: Vec<Integrator> = integrator.into_iter().map(Into::into).collect();
                    cspr::bench_env::bench_env(&c, &envs, steps, &b, &i, json, &mut lock)
                }
                BenchCmd::Sac { batch, updates, device, json } => {
                    let dev = match device {
                        DeviceArg::Cpu => candle_core::Device::Cpu,
                        DeviceArg::Cuda => {
                            if !cfg!(feature = "cuda") {
                                bail!("--device cuda: this cspr was built without the `cuda` feature");
                            }
                            candle_core::Device::new_cuda(0).context("cannot open CUDA device 0")?
                        }
                    };
                    cspr::bench_sac::bench_sac(&batch, updates, &dev, json, &mut lock)
                }
            }?;
            lock.flush()?;
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.chain().any(|c| c.downcast_ref::<ConfigError>().is_some()) {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
