//! The training loop: N environments in lockstep -> actor samples N actions -> step -> N
//! transitions into the replay buffer -> G gradient updates on fresh batches of size B.
//! It only orders the steps; physics lives in `env`, learning in `sac` and `replay`.
//!
//! A run is assembled in one place ([`Trainer::assemble`]): a fresh run and a resumed one differ
//! only in where their state comes from ([`RunState`]). Nothing is written into the run directory
//! until every part (device, environments, learner) has been built, so a run that cannot start
//! leaves no trace.
pub mod apg;
pub mod checkpoint;
pub mod provenance;
mod run_loop;
pub mod schedule;
mod state;

use run_loop::{interval_row, load_trainer_state, resume_newest, resume_record, run_loop, save_run_checkpoint, start_run_dir};
use run_loop::{Evaluation, LoopParts, TrainLoop};

pub use run_loop::{device_actor_weights, host_policy, refuse_existing_run, StoppedBy};
pub use state::StageTimes;

use crate::config::{Algorithm, Config};
use crate::env::{self, BatchedEnv, Input, FLAG_TERMINATED};
use crate::eval::EvalReport;
use crate::io::write_atomic;
use crate::metrics::{MetricsLog, MetricsRow};
use crate::replay::{NStepWindow, ReplayBuffer};
use crate::sac::{Actor, Learner};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use checkpoint::EnvFile;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use state::{StatsRecord, TrainerState};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The best policy so far on the selection set (`train.select_best`).
const BEST_POLICY: &str = "best_policy.safetensors";

/// How many checkpoints a run keeps.
const KEEP_CHECKPOINTS: usize = 2;

/// Salt of the replay buffer's sampling seed (from `train.seed`).
const REPLAY_SEED_SALT: u64 = 0x5EED_BA5E;

/// Hooks the CLI uses to show progress.
pub trait Progress {
    fn start(&mut self, total: u64, done: u64);
    fn update(&mut self, env_steps: u64, message: &str);
    fn finish(&mut self, message: &str);
}

pub struct NoProgress;
impl Progress for NoProgress {
    fn start(&mut self, _: u64, _: u64) {}
    fn update(&mut self, _: u64, _: &str) {}
    fn finish(&mut self, _: &str) {}
}

/// The training environments' config: `train.episode_steps` replaces the episode length.
fn train_env_config(cfg: &Config) -> Config {
    let mut c = cfg.clone();
    if cfg.train.episode_steps > 0 {
        c.task.episode_steps = cfg.train.episode_steps;
    }
    c
}

/// The learner's threads for `train.threads` (0: every core; more than the cores: clamped, with
/// a note on stderr).
pub fn learner_threads(configured: usize) -> usize {
    let threads = effective_threads(configured);
    if configured > threads {
        eprintln!("note: train.threads = {configured} but this process may use {threads} cores: using {threads}");
    }
    threads
}

/// The threads `train.threads = configured` gives here: every core for 0, at most the cores.
pub fn effective_threads(configured: usize) -> usize {
    let cores = crate::device::cores();
    if configured == 0 {
        cores
    } else {
        configured.min(cores)
    }
}

/// Where a run's state comes from: nothing (a fresh run) or a checkpoint directory.
pub enum RunState {
    Fresh,
    Checkpoint(PathBuf),
}

pub struct Trainer {
    cfg: Config,
    dir: PathBuf,
    device: Device,
    env: Box<dyn BatchedEnv>,
    evals: Evaluation,
    learner: Learner,
    replay: ReplayBuffer,
    obs: Vec<f32>,
    ep_returns: Vec<f64>,
    rng: ChaCha8Rng,
    st: TrainerState,
    /// Transitions held back for n-step returns (`sac.n_step`).
    nstep: NStepWindow,
    metrics: Option<MetricsLog>,
    /// run.json: this process's provenance.
    record: Option<provenance::RunRecord>,
}

/// The result of a finished run.
pub struct RunSummary {
    pub dir: PathBuf,
    pub env_steps: u64,
    /// `train.total_env_steps`; `stopped_by` says whether the run got there.
    pub planned_env_steps: u64,
    pub stopped_by: StoppedBy,
    pub updates: u64,
    pub wall_s: f64,
    pub eval: EvalReport,
    pub times: StageTimes,
}

impl Trainer {
    /// A new run of `cfg` in `dir` (which must not hold a run already), in group `group` (the
    /// config's name, for plots and reports). `config.toml` and `run.json` are written once the
    /// run is assembled.
    pub fn create(cfg: &Config, dir: &Path, group: &str) -> Result<Self> {
        refuse_existing_run(dir)?;
        let mut t = Self::assemble(cfg.clone(), dir, RunState::Fresh)?;
        let (log, record) = start_run_dir(cfg, dir, group, &t.device)?;
        (t.metrics, t.record) = (Some(log), Some(record));
        Ok(t)
    }

    /// Continue the run of `cfg` (its `config.toml`) in `dir` from its newest checkpoint that
    /// loads; an unreadable newer one is reported on stderr and skipped (and left in place).
    pub fn resume(cfg: Config, dir: &Path) -> Result<Self> {
        let load = |ckpt: &Path| Self::assemble(cfg.clone(), dir, RunState::Checkpoint(ckpt.to_path_buf()));
        let (mut t, log) = resume_newest(dir, load, |t| t.st.env_steps)?;
        t.record = Some(resume_record(&t.cfg, dir, &t.device, t.st.env_steps)?);
        t.metrics = Some(log);
        Ok(t)
    }

    /// Build every part of a run of `cfg` in `dir` from `state`; writes nothing.
    fn assemble(cfg: Config, dir: &Path, state: RunState) -> Result<Self> {
        let device = crate::device::open(cfg.train.device)?;
        let n = cfg.train.num_envs;
        let seed = cfg.train.seed;
        let mut env = env::make_env(&train_env_config(&cfg), cfg.train.backend, n)?;
        let evals = Evaluation::new(&cfg)?;
        let (n_step, gamma) = (cfg.sac.n_step, cfg.sac.gamma);
        let (od, ad) = (env.obs_dim(), env.act_dim());
        let (st, mut learner, replay, obs, ep_returns, nstep) = match &state {
            RunState::Fresh => {
                let obs = env.reset(seed)?;
                let learner = Learner::new(od, ad, &cfg.sac, &device, seed)?;
                let replay = ReplayBuffer::new(cfg.train.buffer_size, od, ad, &device, seed ^ REPLAY_SEED_SALT)?;
                (TrainerState::fresh(&cfg), learner, replay, obs, vec![0.0; n], NStepWindow::new(n_step, gamma, n)?)
            }
            RunState::Checkpoint(ckpt) => {
                let st = load_trainer_state(ckpt)?;
                let learner = Learner::load(&ckpt.join("learner.safetensors"), &cfg.sac, &device)?;
                let replay_path = ckpt.join("replay.safetensors");
                let replay = if replay_path.exists() {
                    ReplayBuffer::load(&replay_path, &device).with_context(|| format!("cannot load {}", replay_path.display()))?
                } else {
                    // Saved without it (train.checkpoint_replay = false): a fresh buffer, not exact.
                    let s = seed ^ REPLAY_SEED_SALT ^ st.env_steps;
                    ReplayBuffer::new(cfg.train.buffer_size, od, ad, &device, s)?
                };
                let state_width = env.snapshot()?.state.len() / n.max(1);
                let ef = EnvFile::load(&ckpt.join("env.safetensors"), n, state_width, od)?;
                env.restore(&ef.snapshot)?;
                let nstep = checkpoint::load_nstep(ckpt, n_step, gamma, n)?;
                (st, learner, replay, ef.obs, ef.episode_returns, nstep)
            }
        };
        learner.set_threads(learner_threads(cfg.train.threads))?;
        Ok(Self {
            nstep,
            rng: st.rng()?,
            cfg,
            dir: dir.to_path_buf(),
            device,
            env,
            evals,
            learner,
            replay,
            obs,
            ep_returns,
            st,
            metrics: None,
            record: None,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn env_steps(&self) -> u64 {
        self.st.env_steps
    }

    /// Split the learner's updates over `threads` threads from now on (a resumed run on another
    /// machine; the result then differs from an uninterrupted run in the order of the sums).
    pub fn set_threads(&mut self, threads: usize) -> Result<()> {
        self.cfg.train.threads = threads;
        if let Some(r) = &mut self.record {
            r.current.threads = effective_threads(threads);
        }
        self.learner.set_threads(learner_threads(threads))
    }

    /// Train until `train.total_env_steps` (or `train.max_wall_s`), then evaluate and export.
    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<RunSummary> {
        run_loop(self, progress)
    }
}

impl TrainLoop for Trainer {
    fn parts(&mut self) -> LoopParts<'_> {
        LoopParts { cfg: &self.cfg, dir: &self.dir, device: &self.device, evals: &mut self.evals, st: &mut self.st, record: &mut self.record }
    }
    /// One iteration: N actions, one batched step, N transitions, G updates.
    fn iterate(&mut self) -> Result<()> {
        let n = self.cfg.train.num_envs;
        let tc = &self.cfg.train;
        let (od, ad) = (self.env.obs_dim(), self.env.act_dim());
        let t0 = Instant::now();
        let actions: Vec<f32> = if self.st.env_steps < tc.learning_starts {
            (0..n * ad).map(|_| self.rng.random_range(-1.0f32..=1.0)).collect()
        } else {
            let obs = Tensor::from_slice(&self.obs, (n, od), &self.device)?;
            let a = self.learner.act(&obs, false)?;
            a.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?
        };
        let t1 = Instant::now();
        let out = self.env.step(Input::Actions(&actions))?;
        let t2 = Instant::now();
        // The bootstrap target needs the real last observation of an episode that just ended,
        // not the auto-reset one; and only terminations (never truncations) stop the bootstrap.
        let mut next_obs = out.obs.clone();
        let mut terminated = vec![false; n];
        let mut done = vec![false; n];
        for i in 0..n {
            self.ep_returns[i] += out.reward[i] as f64;
            self.st.interval.reward_sum += out.reward[i] as f64;
            self.st.interval.error_sum += out.error[i] as f64;
            if out.done(i) {
                next_obs[i * od..(i + 1) * od].copy_from_slice(&out.final_obs[i * od..(i + 1) * od]);
                terminated[i] = out.flags[i] & FLAG_TERMINATED != 0;
                done[i] = true;
                self.st.interval.return_sum += self.ep_returns[i];
                self.st.interval.episodes += 1;
                self.ep_returns[i] = 0.0;
            }
        }
        self.st.interval.invalid += out.invalid_actions() as u64;
        self.st.interval.steps += n as u64;
        let new_obs = out.obs.clone();
        let rows = self.nstep.step(&self.obs, &actions, &out.reward, &next_obs, &terminated, &done)?;
        self.replay.push_batch(&rows.obs, &rows.action, &rows.reward, &rows.next_obs, &rows.terminated)?;
        self.obs = new_obs;
        self.st.env_steps += n as u64;
        self.st.iterations += 1;
        let t3 = Instant::now();
        if self.st.env_steps >= tc.learning_starts && self.replay.len() >= tc.batch_size {
            self.learner.set_lr_scale(lr_scale(tc, self.st.env_steps));
            for _ in 0..tc.updates_per_iter {
                let batch = self.replay.sample(tc.batch_size)?;
                let stats = self.learner.update(&batch).with_context(|| {
                    format!("gradient update {} at env step {}", self.learner.updates() + 1, self.st.env_steps)
                })?;
                self.st.last_stats = Some(StatsRecord::from(&stats));
            }
        }
        let t4 = Instant::now();
        let times = &mut self.st.times;
        times.actor += (t1 - t0).as_secs_f64();
        times.env += (t2 - t1).as_secs_f64();
        times.transfer += (t3 - t2).as_secs_f64();
        times.update += (t4 - t3).as_secs_f64();
        Ok(())
    }
    fn actor(&self) -> Actor {
        self.learner.actor().clone()
    }
    fn updates(&self) -> u64 {
        self.learner.updates()
    }
    /// Export the actor with the metadata a user needs to run it elsewhere.
    fn export_policy(&self, path: &Path) -> Result<()> {
        self.learner.export_actor(path, crate::policy::metadata(&self.cfg))
    }
    fn log_row(&mut self) -> Result<MetricsRow> {
        let row = interval_row(&mut self.st, self.learner.updates());
        self.metrics.as_mut().context("metrics log not open")?.write(&row)?;
        Ok(row)
    }
    /// Write a checkpoint of the whole run (learner, replay, envs, RNGs, counters).
    fn checkpoint(&mut self) -> Result<PathBuf> {
        self.st.keep_rng(&self.rng);
        let env_file = EnvFile { snapshot: self.env.snapshot()?, obs: self.obs.clone(), episode_returns: self.ep_returns.clone() };
        let nstep_json = serde_json::to_vec(&self.nstep)?;
        let keep_replay = self.cfg.train.checkpoint_replay;
        let (learner, replay) = (&self.learner, &self.replay);
        save_run_checkpoint(&self.dir, &mut self.st, |tmp| {
            learner.save(&tmp.join("learner.safetensors"))?;
            if keep_replay {
                replay.save(&tmp.join("replay.safetensors"))?;
            }
            env_file.save(&tmp.join("env.safetensors"))?;
            write_atomic(&tmp.join(checkpoint::NSTEP_FILE), &nstep_json)
        })
    }
}

/// A run of either algorithm (`train.algorithm`), as the command line drives it.
pub enum AnyTrainer {
    Sac(Box<Trainer>),
    Apg(Box<apg::ApgTrainer>),
}

impl AnyTrainer {
    /// A new run of `cfg` in `dir` with the trainer its `train.algorithm` names.
    pub fn create(cfg: &Config, dir: &Path, group: &str) -> Result<Self> {
        Ok(match cfg.train.algorithm {
            Algorithm::Sac => Self::Sac(Box::new(Trainer::create(cfg, dir, group)?)),
            Algorithm::Apg => Self::Apg(Box::new(apg::ApgTrainer::create(cfg, dir, group)?)),
        })
    }

    /// Continue the run in `dir` with the trainer its `config.toml` names.
    pub fn resume(dir: &Path) -> Result<Self> {
        let cfg = Config::from_file(&dir.join("config.toml"))?;
        Ok(match cfg.train.algorithm {
            Algorithm::Sac => Self::Sac(Box::new(Trainer::resume(cfg, dir)?)),
            Algorithm::Apg => Self::Apg(Box::new(apg::ApgTrainer::resume(cfg, dir)?)),
        })
    }

    pub fn env_steps(&self) -> u64 {
        match self {
            Self::Sac(t) => t.env_steps(),
            Self::Apg(t) => t.env_steps(),
        }
    }

    pub fn set_threads(&mut self, threads: usize) -> Result<()> {
        match self {
            Self::Sac(t) => t.set_threads(threads),
            Self::Apg(t) => t.set_threads(threads),
        }
    }

    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<RunSummary> {
        match self {
            Self::Sac(t) => t.run(progress),
            Self::Apg(t) => t.run(progress),
        }
    }
}


/// The learning-rate factor at `env_steps` (a pure function of the counters).
pub fn lr_scale(tc: &crate::config::TrainConfig, env_steps: u64) -> f64 {
    match tc.lr_schedule {
        crate::config::LrSchedule::Constant => 1.0,
        crate::config::LrSchedule::Linear => {
            let progress = (env_steps as f64 / tc.total_env_steps.max(1) as f64).clamp(0.0, 1.0);
            1.0 - (1.0 - tc.lr_final_fraction) * progress
        }
    }
}


