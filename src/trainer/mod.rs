//! The training loop: N environments in lockstep -> actor samples N actions -> step -> N
//! transitions into the replay buffer -> G gradient updates on fresh batches of size B.
//! It only orders the steps; physics lives in `env`, learning in `sac` and `replay`.
//!
//! A run is assembled in one place ([`Trainer::assemble`]): a fresh run and a resumed one differ
//! only in where their state comes from ([`RunState`]). Nothing is written into the run directory
//! until every part (device, environments, learner) has been built, so a run that cannot start
//! leaves no trace.
pub mod checkpoint;
mod state;

pub use state::StageTimes;

use crate::config::Config;
use crate::env::{self, BatchedEnv, Input, ACT_DIM, FLAG_TERMINATED, OBS_DIM};
use crate::eval::{self, Driver, EvalReport, EvalSet};
use crate::io::write_atomic;
use crate::metrics::{MetricsLog, MetricsRow};
use crate::replay::{NStepWindow, ReplayBuffer};
use crate::sac::{Actor, Learner};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use checkpoint::EnvFile;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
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
    let cores = crate::device::cores();
    match configured {
        0 => cores,
        t if t > cores => {
            eprintln!("note: train.threads = {t} but this process may use {cores} cores: using {cores}");
            cores
        }
        t => t,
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
    eval_env: Box<dyn BatchedEnv>,
    eval_set: EvalSet,
    /// The selection set and its env (`train.select_best`).
    select: Option<(EvalSet, Box<dyn BatchedEnv>)>,
    learner: Learner,
    replay: ReplayBuffer,
    obs: Vec<f32>,
    ep_returns: Vec<f64>,
    rng: ChaCha8Rng,
    st: TrainerState,
    /// Transitions held back for n-step returns (`sac.n_step`).
    nstep: NStepWindow,
    metrics: Option<MetricsLog>,
}

/// The result of a finished run.
pub struct RunSummary {
    pub dir: PathBuf,
    pub env_steps: u64,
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
        if dir.join("config.toml").exists() {
            anyhow::bail!("{} already holds a run (config.toml exists): use --resume or another --out", dir.display());
        }
        let mut t = Self::assemble(cfg.clone(), dir, RunState::Fresh)?;
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
        write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
        let run_json = serde_json::json!({ "group": group, "seed": cfg.train.seed });
        write_atomic(&dir.join("run.json"), run_json.to_string().as_bytes())?;
        t.metrics = Some(MetricsLog::open(&dir.join("metrics.csv"), Some(0))?);
        Ok(t)
    }

    /// Continue the run in `dir` from its newest checkpoint that loads; an unreadable newer one
    /// is reported on stderr and skipped (and left in place).
    pub fn resume(dir: &Path) -> Result<Self> {
        let cfg = Config::from_file(&dir.join("config.toml"))?;
        let mut last_err = None;
        for ckpt in checkpoint::checkpoints_newest_first(dir)? {
            match Self::assemble(cfg.clone(), dir, RunState::Checkpoint(ckpt.clone())) {
                Ok(mut t) => {
                    if let Some(e) = &last_err {
                        eprintln!("warning: the newer checkpoint could not be loaded ({e:#}); resuming from {}", ckpt.display());
                    }
                    t.restore_best_policy(&ckpt)?;
                    t.metrics = Some(MetricsLog::open(&dir.join("metrics.csv"), Some(t.st.env_steps))?);
                    return Ok(t);
                }
                Err(e) => last_err = Some(e.context(format!("checkpoint {}", ckpt.display()))),
            }
        }
        Err(last_err.unwrap_or_else(|| anyhow::anyhow!("{} has no checkpoint", dir.display())))
    }

    /// Build every part of a run of `cfg` in `dir` from `state`; writes nothing.
    fn assemble(cfg: Config, dir: &Path, state: RunState) -> Result<Self> {
        let device = crate::device::open(cfg.train.device)?;
        let n = cfg.train.num_envs;
        let seed = cfg.train.seed;
        let mut env = env::make_env(&train_env_config(&cfg), cfg.train.backend, n)?;
        let eval_set = EvalSet::from_config(&cfg, cfg.eval.episodes, cfg.eval.seed);
        let eval_env = env::make_env(&cfg, cfg.eval_backend(), eval_set.len())?;
        let select = if cfg.train.select_best {
            let set = EvalSet::from_config(&cfg, cfg.eval.select_episodes, cfg.eval.seed.wrapping_add(1));
            let env = env::make_env(&cfg, cfg.eval_backend(), set.len())?;
            Some((set, env))
        } else {
            None
        };
        let (n_step, gamma) = (cfg.sac.n_step, cfg.sac.gamma);
        let (st, mut learner, replay, obs, ep_returns, nstep) = match &state {
            RunState::Fresh => {
                let obs = env.reset(seed)?;
                let learner = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &device, seed)?;
                let replay = ReplayBuffer::new(cfg.train.buffer_size, OBS_DIM, ACT_DIM, &device, seed ^ REPLAY_SEED_SALT)?;
                (TrainerState::fresh(&cfg), learner, replay, obs, vec![0.0; n], NStepWindow::new(n_step, gamma, n)?)
            }
            RunState::Checkpoint(ckpt) => {
                let path = ckpt.join("trainer.json");
                let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
                let st: TrainerState =
                    serde_json::from_slice(&bytes).with_context(|| format!("malformed {}", path.display()))?;
                let learner = Learner::load(&ckpt.join("learner.safetensors"), &cfg.sac, &device)?;
                let replay_path = ckpt.join("replay.safetensors");
                let replay = if replay_path.exists() {
                    ReplayBuffer::load(&replay_path, &device).with_context(|| format!("cannot load {}", replay_path.display()))?
                } else {
                    // Saved without it (train.checkpoint_replay = false): a fresh buffer, not exact.
                    let s = seed ^ REPLAY_SEED_SALT ^ st.env_steps;
                    ReplayBuffer::new(cfg.train.buffer_size, OBS_DIM, ACT_DIM, &device, s)?
                };
                let ef = EnvFile::load(&ckpt.join("env.safetensors"), n)?;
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
            eval_env,
            eval_set,
            select,
            learner,
            replay,
            obs,
            ep_returns,
            st,
            metrics: None,
        })
    }

    /// The best policy of a resumed run is the one its checkpoint holds (a newer file was
    /// written after the checkpoint by the run that crashed).
    fn restore_best_policy(&self, ckpt: &Path) -> Result<()> {
        let in_ckpt = ckpt.join(BEST_POLICY);
        let here = self.dir.join(BEST_POLICY);
        if in_ckpt.exists() {
            let bytes = std::fs::read(&in_ckpt).with_context(|| format!("cannot read {}", in_ckpt.display()))?;
            write_atomic(&here, &bytes)?;
        } else if here.exists() {
            std::fs::remove_file(&here).with_context(|| format!("cannot remove {}", here.display()))?;
        }
        Ok(())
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
        self.learner.set_threads(learner_threads(threads))
    }

    /// One iteration: N actions, one batched step, N transitions, G updates.
    fn iterate(&mut self) -> Result<()> {
        let n = self.cfg.train.num_envs;
        let tc = &self.cfg.train;
        let t0 = Instant::now();
        let actions: Vec<f32> = if self.st.env_steps < tc.learning_starts {
            (0..n * ACT_DIM).map(|_| self.rng.random_range(-1.0f32..=1.0)).collect()
        } else {
            let obs = Tensor::from_slice(&self.obs, (n, OBS_DIM), &self.device)?;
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
                next_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&out.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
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

    /// Evaluate `actor` on the evaluation set (`selection = false`) or the selection set.
    fn evaluate_actor(&mut self, actor: &Actor, selection: bool) -> Result<EvalReport> {
        let t = Instant::now();
        let driver = Driver::Policy { actor, device: &self.device };
        let (set, env) = match (&mut self.select, selection) {
            (Some((set, env)), true) => (&*set, env.as_mut()),
            (None, true) => anyhow::bail!("no selection set (train.select_best is off)"),
            (_, false) => (&self.eval_set, self.eval_env.as_mut()),
        };
        let report = eval::evaluate(&self.cfg, env, &driver, set)?;
        self.st.times.eval += t.elapsed().as_secs_f64();
        if !selection {
            self.st.last_eval = Some((report.all.mean_error, report.all.final_error, report.all.success_rate));
            self.st.last_eval_holdable = Some((report.holdable.final_error, report.holdable.success_rate));
        }
        Ok(report)
    }

    /// Evaluate the current deterministic policy on the fixed evaluation set.
    pub fn evaluate(&mut self) -> Result<EvalReport> {
        let actor = self.learner.actor().clone();
        self.evaluate_actor(&actor, false)
    }

    /// Score the current policy on the selection set; keep it if it is the best so far.
    fn select(&mut self) -> Result<()> {
        let actor = self.learner.actor().clone();
        let r = self.evaluate_actor(&actor, true)?;
        let score = r.holdable.final_error + r.all.mean_error;
        self.st.last_select = Some(score);
        if score.is_finite() && self.st.best.is_none_or(|(b, _)| score < b) {
            self.st.best = Some((score, self.st.env_steps));
            self.export_policy(&self.dir.join(BEST_POLICY))?;
        }
        Ok(())
    }

    fn log_row(&mut self) -> Result<MetricsRow> {
        let iv = std::mem::take(&mut self.st.interval);
        let updates = self.learner.updates();
        let dt = (self.st.wall_s - self.st.last_log_wall).max(1e-9);
        let s = self.st.last_stats;
        let row = MetricsRow {
            env_steps: self.st.env_steps,
            updates,
            wall_s: self.st.wall_s,
            env_steps_per_s: (self.st.env_steps - self.st.last_log_steps) as f64 / dt,
            updates_per_s: (updates - self.st.last_log_updates) as f64 / dt,
            reward_mean: iv.reward_sum / iv.steps.max(1) as f64,
            episode_return: (iv.episodes > 0).then(|| iv.return_sum / iv.episodes as f64),
            train_error: iv.error_sum / iv.steps.max(1) as f64,
            critic_loss: s.map(|s| s.critic_loss),
            actor_loss: s.map(|s| s.actor_loss),
            alpha: s.map(|s| s.alpha),
            entropy: s.map(|s| s.entropy),
            q_mean: s.map(|s| s.q_mean),
            eval_mean_error: self.st.last_eval.map(|e| e.0),
            eval_final_error: self.st.last_eval.map(|e| e.1),
            eval_success: self.st.last_eval.map(|e| e.2),
            eval_holdable_final_error: self.st.last_eval_holdable.map(|e| e.0),
            eval_holdable_success: self.st.last_eval_holdable.map(|e| e.1),
            select_score: self.st.last_select,
            best_env_steps: self.st.best.map(|b| b.1),
            invalid_actions: iv.invalid,
            time_env_s: self.st.times.env,
            time_transfer_s: self.st.times.transfer,
            time_actor_s: self.st.times.actor,
            time_update_s: self.st.times.update,
            time_eval_s: self.st.times.eval,
            time_checkpoint_s: self.st.times.checkpoint,
        };
        self.metrics.as_mut().context("metrics log not open")?.write(&row)?;
        self.st.last_log_wall = self.st.wall_s;
        self.st.last_log_steps = self.st.env_steps;
        self.st.last_log_updates = updates;
        Ok(row)
    }

    /// Write a checkpoint of the whole run (learner, replay, envs, RNGs, counters).
    pub fn checkpoint(&mut self) -> Result<PathBuf> {
        let t = Instant::now();
        self.st.keep_rng(&self.rng);
        let env_file = EnvFile { snapshot: self.env.snapshot()?, obs: self.obs.clone(), episode_returns: self.ep_returns.clone() };
        let state_json = serde_json::to_vec_pretty(&self.st)?;
        let nstep_json = serde_json::to_vec(&self.nstep)?;
        let keep_replay = self.cfg.train.checkpoint_replay;
        let (learner, replay) = (&self.learner, &self.replay);
        let best = self.dir.join(BEST_POLICY);
        let dir = checkpoint::save_checkpoint(&self.dir, self.st.env_steps, KEEP_CHECKPOINTS, |tmp| {
            learner.save(&tmp.join("learner.safetensors"))?;
            if keep_replay {
                replay.save(&tmp.join("replay.safetensors"))?;
            }
            env_file.save(&tmp.join("env.safetensors"))?;
            write_atomic(&tmp.join("trainer.json"), &state_json)?;
            write_atomic(&tmp.join(checkpoint::NSTEP_FILE), &nstep_json)?;
            if best.exists() {
                std::fs::copy(&best, tmp.join(BEST_POLICY)).with_context(|| format!("cannot copy {}", best.display()))?;
            }
            Ok(())
        })?;
        self.st.times.checkpoint += t.elapsed().as_secs_f64();
        Ok(dir)
    }

    /// Export the actor with the metadata a user needs to run it elsewhere.
    pub fn export_policy(&self, path: &Path) -> Result<()> {
        self.learner.export_actor(path, crate::policy::metadata(&self.cfg))
    }

    /// Train until `train.total_env_steps` (or `train.max_wall_s`), then evaluate and export.
    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<RunSummary> {
        let total = self.cfg.train.total_env_steps;
        progress.start(total, self.st.env_steps);
        let start = Instant::now();
        let wall0 = self.st.wall_s;
        let max_wall = self.cfg.train.max_wall_s;
        while self.st.env_steps < total && !self.st.stopped_early {
            self.iterate()?;
            self.st.wall_s = wall0 + start.elapsed().as_secs_f64();
            if self.st.env_steps >= self.st.next_eval {
                while self.st.next_eval <= self.st.env_steps {
                    self.st.next_eval += self.cfg.train.eval_interval;
                }
                let r = self.evaluate()?;
                if self.cfg.train.select_best {
                    self.select()?;
                }
                let tc = &self.cfg.train;
                if tc.stop_final_error > 0.0
                    && r.holdable.final_error <= tc.stop_final_error
                    && r.holdable.success_rate >= tc.stop_success
                {
                    // Logged now, so metrics.csv shows the evaluation that ended the run.
                    self.st.stopped_early = true;
                    let row = self.log_row()?;
                    progress.update(self.st.env_steps, &progress_message(&row));
                }
            }
            if self.st.env_steps >= self.st.next_log {
                while self.st.next_log <= self.st.env_steps {
                    self.st.next_log += self.cfg.train.log_interval;
                }
                let row = self.log_row()?;
                progress.update(self.st.env_steps, &progress_message(&row));
            }
            if self.st.env_steps >= self.st.next_checkpoint {
                while self.st.next_checkpoint <= self.st.env_steps {
                    self.st.next_checkpoint += self.cfg.train.checkpoint_interval;
                }
                self.checkpoint()?;
            }
            if (max_wall > 0.0 && self.st.wall_s >= max_wall) || self.st.stopped_early {
                break;
            }
        }
        let policy_path = self.dir.join("policy.safetensors");
        let report = if self.cfg.train.select_best {
            self.select()?;
            self.export_policy(&self.dir.join("last_policy.safetensors"))?;
            let best_path = self.dir.join(BEST_POLICY);
            let bytes = std::fs::read(&best_path).with_context(|| format!("cannot read {}", best_path.display()))?;
            write_atomic(&policy_path, &bytes)?;
            let (actor, _) = Actor::load_exported(&policy_path, &self.device)?;
            self.evaluate_actor(&actor, false)?
        } else {
            self.export_policy(&policy_path)?;
            self.evaluate()?
        };
        self.st.wall_s = wall0 + start.elapsed().as_secs_f64();
        if self.st.interval.steps > 0 {
            self.log_row()?;
        }
        write_eval_outputs(&self.dir, &report, self)?;
        self.checkpoint()?;
        progress.finish(&format!(
            "eval: final error {:.2} mm, success {:.0}%, mean error {:.2} mm",
            report.all.final_error * 1e3,
            report.all.success_rate * 100.0,
            report.all.mean_error * 1e3
        ));
        Ok(RunSummary {
            dir: self.dir.clone(),
            env_steps: self.st.env_steps,
            updates: self.learner.updates(),
            wall_s: self.st.wall_s,
            eval: report,
            times: self.st.times.clone(),
        })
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

fn progress_message(row: &MetricsRow) -> String {
    let mut m = format!("reward {:.3}", row.reward_mean);
    if let Some(e) = row.eval_final_error {
        m.push_str(&format!(" | eval final err {:.1} mm", e * 1e3));
    }
    m.push_str(&format!(" | {:.0} upd/s", row.updates_per_s));
    m
}

fn write_eval_outputs(dir: &Path, report: &EvalReport, trainer: &Trainer) -> Result<()> {
    #[derive(Serialize)]
    struct Out<'a> {
        #[serde(flatten)]
        report: &'a EvalReport,
        env_steps: u64,
        updates: u64,
        wall_s: f64,
        times: &'a StageTimes,
        /// Env steps of the exported policy (the selected one under `train.select_best`).
        policy_env_steps: u64,
    }
    let out = Out {
        policy_env_steps: if trainer.cfg.train.select_best {
            trainer.st.best.map(|b| b.1).unwrap_or(trainer.st.env_steps)
        } else {
            trainer.st.env_steps
        },
        report,
        env_steps: trainer.st.env_steps,
        updates: trainer.learner.updates(),
        wall_s: trainer.st.wall_s,
        times: &trainer.st.times,
    };
    write_atomic(&dir.join("eval.json"), serde_json::to_string_pretty(&out)?.as_bytes())?;
    eval::write_per_step_csv(report, &dir.join("eval_steps.csv"))
}

