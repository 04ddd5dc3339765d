//! The training loop of `train.algorithm = "apg"`: fresh start/target pairs -> one rollout of
//! the actor through the differentiated physics -> one Adam step, with the SAC loop's
//! evaluations, selection of the best policy, metrics, checkpoints and export. Learning lives in
//! `apg`; this only orders the steps.
//!
//! The rollout pairs of iteration k are drawn by the counter-based reset RNG (`env::rng`) with
//! `train.seed`, environment i, episode k: a resumed run draws the same pairs without any
//! generator state.
//!
//! Any point-mass robot trains: the paper's (2 cables in the plane, the path its configs
//! evaluate on) on `action::step` with `Params`, every other on `robot::step` with `Robot`,
//! its pairs from `robot::reset_state`; both through the one rollout of `apg` (`apg::Model`).
//! Under `[randomize]` every robot (the paper's too, as the `cpu` env steps it then) trains on
//! `apg::Robust`: pair i of iteration k starts as environment i's episode k of the env, with
//! its own true robot drawn afresh.
use super::state::TrainerState;
use super::provenance::RunRecord;
use super::run_loop::{interval_row, load_trainer_state, refuse_existing_run, resume_newest, resume_record, run_loop, save_run_checkpoint, start_run_dir};
use super::run_loop::{Evaluation, LoopParts, TrainLoop};
use super::{lr_scale, Progress, RunSummary};
use crate::apg::{ApgLearner, Model, Robust, TrackState, Tracking};
use crate::config::Config;
use crate::env::dynamics::Params;
use crate::env::reference::PathSpec;
use crate::env::robot::{self, Robot};
use crate::env::rng;
use crate::metrics::{MetricsLog, MetricsRow};
use crate::sac::Actor;
use anyhow::{Context, Result};
use candle_core::Device;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The learner's file in a checkpoint.
const LEARNER_FILE: &str = "apg.safetensors";

/// The physics the rollouts differentiate: the paper's exact path, any point-mass robot at a
/// point target, or one tracking the periodic paths of `[path]`'s family.
#[derive(Debug, Clone)]
enum Physics {
    Paper(Params),
    Robot(Robot),
    Tracking(Tracking, PathSpec),
    /// `[randomize]`: the closed loop through the actuators, the true robot and the sensors.
    Robust(Robust),
}

impl Physics {
    fn of(cfg: &Config) -> Result<Self> {
        if let Some(r) = &cfg.randomize {
            // Config::validate lets APG randomize at a point target only.
            return Ok(Self::Robust(Robust::new(Robot::from_config(cfg)?, r)?));
        }
        if let Some(spec) = PathSpec::from_config(cfg).map_err(anyhow::Error::msg)? {
            return Ok(Self::Tracking(Tracking { robot: Robot::from_config(cfg)? }, spec));
        }
        Ok(if cfg.robot.is_planar_two_cable() { Self::Paper(Params::from_config(cfg)) } else { Self::Robot(Robot::from_config(cfg)?) })
    }

    /// The actor's `(obs_dim, act_dim)`.
    fn dims(&self) -> (usize, usize) {
        match self {
            Self::Paper(p) => (p.obs_dim(), p.act_dim()),
            Self::Robot(r) => (Model::obs_dim(r), Model::act_dim(r)),
            Self::Tracking(t, _) => (Model::obs_dim(t), Model::act_dim(t)),
            Self::Robust(m) => (Model::obs_dim(m), Model::act_dim(m)),
        }
    }
}

pub struct ApgTrainer {
    cfg: Config,
    dir: PathBuf,
    device: Device,
    /// The physics of the rollouts.
    physics: Physics,
    evals: Evaluation,
    learner: ApgLearner,
    pool: rayon::ThreadPool,
    st: TrainerState,
    metrics: Option<MetricsLog>,
    /// run.json: this process's provenance.
    record: Option<RunRecord>,
    /// Mean reward (the objective) and gradient norm of the last rollout, for the metrics log.
    last_objective: Option<(f64, f64)>,
}

fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(super::learner_threads(threads))
        .build()
        .context("cannot start the rollout threads")
}

impl ApgTrainer {
    /// A new run (see `Trainer::create`: `config.toml` and `run.json` once assembled).
    pub fn create(cfg: &Config, dir: &Path, group: &str) -> Result<Self> {
        refuse_existing_run(dir)?;
        let device = crate::device::open(cfg.train.device)?;
        let learner = ApgLearner::with_dims(&cfg.apg, &device, cfg.train.seed, Physics::of(cfg)?.dims())?;
        let mut t = Self::assemble(cfg.clone(), dir, device, learner, TrainerState::fresh(cfg))?;
        let (log, record) = start_run_dir(cfg, dir, group, &t.device)?;
        (t.metrics, t.record) = (Some(log), Some(record));
        Ok(t)
    }

    /// Continue the run of `cfg` (its `config.toml`) in `dir` from its newest checkpoint that
    /// loads.
    pub fn resume(cfg: Config, dir: &Path) -> Result<Self> {
        let device = crate::device::open(cfg.train.device)?;
        let load = |ckpt: &Path| -> Result<Self> {
            let st = load_trainer_state(ckpt)?;
            let learner = ApgLearner::load_with_dims(&ckpt.join(LEARNER_FILE), &cfg.apg, &device, Physics::of(&cfg)?.dims())?;
            Self::assemble(cfg.clone(), dir, device.clone(), learner, st)
        };
        let (mut t, log) = resume_newest(dir, load, |t| t.st.env_steps)?;
        t.record = Some(resume_record(&t.cfg, dir, &t.device, t.st.env_steps)?);
        t.metrics = Some(log);
        Ok(t)
    }

    fn assemble(cfg: Config, dir: &Path, device: Device, learner: ApgLearner, st: TrainerState) -> Result<Self> {
        Ok(Self {
            physics: Physics::of(&cfg)?,
            evals: Evaluation::new(&cfg)?,
            pool: thread_pool(cfg.train.threads)?,
            cfg,
            dir: dir.to_path_buf(),
            device,
            learner,
            st,
            metrics: None,
            record: None,
            last_objective: None,
        })
    }

    pub fn env_steps(&self) -> u64 {
        self.st.env_steps
    }

    /// Spread the rollouts' physics over `threads` threads from now on.
    pub fn set_threads(&mut self, threads: usize) -> Result<()> {
        self.cfg.train.threads = threads;
        if let Some(r) = &mut self.record {
            r.current.threads = super::effective_threads(threads);
        }
        self.pool = thread_pool(threads)?;
        Ok(())
    }

    /// Train until `train.total_env_steps` (or `train.max_wall_s`), then evaluate and export.
    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<RunSummary> {
        run_loop(self, progress)
    }
}

impl TrainLoop for ApgTrainer {
    fn parts(&mut self) -> LoopParts<'_> {
        LoopParts { cfg: &self.cfg, dir: &self.dir, device: &self.device, evals: &mut self.evals, st: &mut self.st, record: &mut self.record }
    }
    /// One iteration: fresh pairs (and tail pairs), one rollout, one Adam step.
    fn iterate(&mut self) -> Result<()> {
        match self.physics.clone() {
            Physics::Paper(prm) => self.iterate_on(&prm, |seed, env, episode| rng::reset_state(seed, env, episode, &prm)),
            Physics::Robot(r) => self.iterate_on(&r, |seed, env, episode| robot::reset_state(seed, env, episode, &r)),
            Physics::Tracking(t, spec) => self.iterate_on(&t, |seed, env, episode| {
                TrackState::begin(&spec, seed, env, episode, &t.robot).expect("Config::validate lets APG track periodic paths only")
            }),
            Physics::Robust(m) => self.iterate_on(&m, |seed, env, episode| m.begin(seed, env, episode)),
        }
    }
    fn actor(&self) -> Actor {
        self.learner.actor().clone()
    }
    fn updates(&self) -> u64 {
        self.learner.iterations()
    }
    fn export_policy(&self, path: &Path) -> Result<()> {
        self.learner.actor().export(path, crate::policy::metadata(&self.cfg))
    }
    fn log_row(&mut self) -> Result<MetricsRow> {
        let mut row = interval_row(&mut self.st, self.learner.iterations());
        // The actor's loss is the negated objective; SAC's other columns have no meaning here.
        row.actor_loss = self.last_objective.map(|(r, _)| -r);
        row.grad_norm = self.last_objective.map(|(_, g)| g);
        self.metrics.as_mut().context("metrics log not open")?.write(&row)?;
        Ok(row)
    }
    fn checkpoint(&mut self) -> Result<PathBuf> {
        let learner = &self.learner;
        save_run_checkpoint(&self.dir, &mut self.st, |tmp| learner.save(&tmp.join(LEARNER_FILE)))
    }
}

impl ApgTrainer {
    /// One iteration on `model`, whose episode starts `reset(seed, env, episode)` draws.
    fn iterate_on<M: Model>(&mut self, model: &M, reset: impl Fn(u64, u32, u32) -> M::State) -> Result<()> {
        let t0 = Instant::now();
        let n = self.cfg.train.num_envs;
        let episode = u32::try_from(self.st.iterations).context("more iterations than the reset RNG's episodes")?;
        let seed = self.cfg.train.seed;
        let draw = |envs: std::ops::Range<usize>| -> Vec<_> { envs.map(|i| reset(seed, i as u32, episode)).collect() };
        let mut starts = draw(0..n);
        let mut weights = vec![1.0; n];
        // Tail pairs: their own fresh pairs (environments n.. of the reset RNG), one horizon on.
        let apg = &self.cfg.apg;
        let mut warmup_steps = 0;
        if apg.tail_envs > 0 {
            let mut tail = draw(n..n + apg.tail_envs);
            let (alive, taken) = crate::apg::advance(self.learner.actor(), &mut tail, apg.horizon, model, &self.pool)?;
            warmup_steps = taken;
            let live: Vec<_> = tail.into_iter().zip(alive).filter_map(|(s, a)| a.then_some(s)).collect();
            weights.extend(std::iter::repeat_n(apg.tail_weight, live.len()));
            starts.extend(live);
        }
        self.learner.set_lr_scale(lr_scale(&self.cfg.train, self.st.env_steps));
        let stats = self
            .learner
            .update(&starts, &weights, model, &self.pool)
            .with_context(|| format!("iteration {} at env step {}", self.st.iterations + 1, self.st.env_steps))?;
        let iv = &mut self.st.interval;
        iv.reward_sum += stats.reward_mean * stats.steps as f64;
        iv.error_sum += stats.error_mean * stats.steps as f64;
        iv.steps += stats.steps;
        iv.invalid += stats.invalid_actions;
        self.last_objective = Some((stats.reward_mean, stats.grad_norm));
        self.st.env_steps += stats.steps + warmup_steps;
        self.st.iterations += 1;
        self.st.times.update += t0.elapsed().as_secs_f64();
        Ok(())
    }
}
