//! The training loop: N environments in lockstep -> actor samples N actions -> step -> N
//! transitions into the replay buffer -> G gradient updates on fresh batches of size B.
//! It only orders the steps; physics lives in `env`, learning in `sac` and `replay`.
use crate::checkpoint::{self, write_atomic};
use crate::config::{Config, LearnerDevice};
use crate::env::{self, BatchedEnv, EnvSnapshot, Input, ACT_DIM, FLAG_TERMINATED, OBS_DIM};
use crate::eval::{self, Driver, EvalReport, EvalSet};
use crate::metrics::{MetricsLog, MetricsRow};
use crate::replay::ReplayBuffer;
use crate::sac::{Learner, UpdateStats};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The best policy so far on the selection set (`train.select_best`).
const BEST_POLICY: &str = "best_policy.safetensors";

/// How many checkpoints a run keeps.
const KEEP_CHECKPOINTS: usize = 2;

/// Seconds spent in each stage since the run began (kept across resumes).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageTimes {
    /// Stepping the environments (on the GPU backend: upload, dispatch, read back).
    pub env: f64,
    /// Host-side work between env and learner: assembling transitions, replay insertion.
    pub transfer: f64,
    /// Actor inference for the N actions.
    pub actor: f64,
    /// Gradient updates (sampling batches included).
    pub update: f64,
    pub eval: f64,
    pub checkpoint: f64,
}

/// Accumulators of the current log interval.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Interval {
    reward_sum: f64,
    error_sum: f64,
    steps: u64,
    return_sum: f64,
    episodes: u64,
    invalid: u64,
}

/// Everything of the trainer apart from learner, replay and env (those have their own files).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    env_steps: u64,
    iterations: u64,
    wall_s: f64,
    times: StageTimes,
    interval: Interval,
    next_log: u64,
    next_eval: u64,
    next_checkpoint: u64,
    rng_seed: [u8; 32],
    rng_word_pos: String,
    last_stats: Option<StatsRecord>,
    last_eval: Option<(f64, f64, f64)>,
    last_select: Option<f64>,
    /// Selection score and env steps of the best policy so far (`train.select_best`).
    best: Option<(f64, u64)>,
    last_log_wall: f64,
    last_log_steps: u64,
    last_log_updates: u64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct StatsRecord {
    critic_loss: f64,
    actor_loss: f64,
    alpha: f64,
    entropy: f64,
    q_mean: f64,
}

impl From<&UpdateStats> for StatsRecord {
    fn from(s: &UpdateStats) -> Self {
        Self {
            critic_loss: s.critic_loss as f64,
            actor_loss: s.actor_loss as f64,
            alpha: s.alpha as f64,
            entropy: s.entropy as f64,
            q_mean: s.q_mean as f64,
        }
    }
}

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

pub fn learner_device(cfg: &Config) -> Result<Device> {
    match cfg.train.device {
        LearnerDevice::Cpu => Ok(Device::Cpu),
        LearnerDevice::Cuda => {
            if cfg!(feature = "cuda") {
                Device::new_cuda(0).context("train.device = \"cuda\": cannot open CUDA device 0")
            } else {
                anyhow::bail!("train.device = \"cuda\" but this cspr was built without the `cuda` feature")
            }
        }
    }
}

/// The training environments' config: `train.episode_steps` replaces the episode length.
fn train_env_config(cfg: &Config) -> Config {
    let mut c = cfg.clone();
    if cfg.train.episode_steps > 0 {
        c.task.episode_steps = cfg.train.episode_steps;
    }
    c
}

pub struct Trainer {
    cfg: Config,
    dir: PathBuf,
    device: Device,
    env: Box<dyn BatchedEnv>,
    eval_env: Option<Box<dyn BatchedEnv>>,
    eval_set: EvalSet,
    select_env: Option<Box<dyn BatchedEnv>>,
    learner: Learner,
    replay: ReplayBuffer,
    obs: Vec<f32>,
    ep_returns: Vec<f64>,
    rng: ChaCha8Rng,
    st: TrainerState,
    metrics: MetricsLog,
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
    /// A new run in `dir` (created; must not hold a run already).
    pub fn create(cfg: &Config, dir: &Path) -> Result<Self> {
        if dir.join("config.toml").exists() {
            anyhow::bail!("{} already holds a run (config.toml exists): use --resume or another --out", dir.display());
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
        write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
        let device = learner_device(cfg)?;
        let n = cfg.train.num_envs;
        let seed = cfg.train.seed;
        let mut env = env::make_env(&train_env_config(cfg), cfg.train.backend, n)?;
        let obs = env.reset(seed)?;
        let learner = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &device, seed)?;
        let replay = ReplayBuffer::new(cfg.train.buffer_size, OBS_DIM, ACT_DIM, &device, seed ^ 0x5EED_BA5E)?;
        let rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x0A11_CE5));
        let t = &cfg.train;
        let st = TrainerState {
            env_steps: 0,
            iterations: 0,
            wall_s: 0.0,
            times: StageTimes::default(),
            interval: Interval::default(),
            next_log: t.log_interval,
            next_eval: if t.eval_interval > 0 { t.eval_interval } else { u64::MAX },
            next_checkpoint: if t.checkpoint_interval > 0 { t.checkpoint_interval } else { u64::MAX },
            rng_seed: rng.get_seed(),
            rng_word_pos: "0".into(),
            last_stats: None,
            last_eval: None,
            last_select: None,
            best: None,
            last_log_wall: 0.0,
            last_log_steps: 0,
            last_log_updates: 0,
        };
        let metrics = MetricsLog::open(&dir.join("metrics.csv"), Some(0))?;
        Ok(Self {
            eval_set: EvalSet::from_config(cfg, cfg.eval.episodes, cfg.eval.seed),
            cfg: cfg.clone(),
            dir: dir.to_path_buf(),
            device,
            env,
            eval_env: None,
            select_env: None,
            learner,
            replay,
            obs,
            ep_returns: vec![0.0; n],
            rng,
            st,
            metrics,
        })
    }

    /// Continue the run in `dir` from its latest checkpoint.
    pub fn resume(dir: &Path) -> Result<Self> {
        let cfg = Config::from_file(&dir.join("config.toml"))?;
        let ckpt = checkpoint::latest_checkpoint(dir)?;
        let device = learner_device(&cfg)?;
        let st: TrainerState = serde_json::from_slice(
            &std::fs::read(ckpt.join("trainer.json")).with_context(|| format!("cannot read {}/trainer.json", ckpt.display()))?,
        )
        .with_context(|| format!("malformed {}/trainer.json", ckpt.display()))?;
        let learner = Learner::load(&ckpt.join("learner.safetensors"), &cfg.sac, &device)
            .with_context(|| format!("cannot load the learner from {}", ckpt.display()))?;
        let replay_path = ckpt.join("replay.safetensors");
        let replay = if replay_path.exists() {
            ReplayBuffer::load(&replay_path, &device).with_context(|| format!("cannot load {}", replay_path.display()))?
        } else {
            ReplayBuffer::new(cfg.train.buffer_size, OBS_DIM, ACT_DIM, &device, cfg.train.seed ^ st.env_steps)?
        };
        let n = cfg.train.num_envs;
        let mut env = env::make_env(&train_env_config(&cfg), cfg.train.backend, n)?;
        let (snap, obs, ep_returns) = load_env_file(&ckpt.join("env.safetensors"), n)?;
        env.restore(&snap)?;
        let mut rng = ChaCha8Rng::from_seed(st.rng_seed);
        rng.set_word_pos(st.rng_word_pos.parse::<u128>().context("trainer.json: rng_word_pos")?);
        let metrics = MetricsLog::open(&dir.join("metrics.csv"), Some(st.env_steps))?;
        let best_in_ckpt = ckpt.join(BEST_POLICY);
        if best_in_ckpt.exists() {
            let bytes = std::fs::read(&best_in_ckpt).with_context(|| format!("cannot read {}", best_in_ckpt.display()))?;
            write_atomic(&dir.join(BEST_POLICY), &bytes)?;
        } else if dir.join(BEST_POLICY).exists() {
            // Written after the checkpoint by the run that crashed: not part of this state.
            std::fs::remove_file(dir.join(BEST_POLICY))?;
        }
        Ok(Self {
            eval_set: EvalSet::from_config(&cfg, cfg.eval.episodes, cfg.eval.seed),
            cfg,
            dir: dir.to_path_buf(),
            device,
            env,
            eval_env: None,
            select_env: None,
            learner,
            replay,
            obs,
            ep_returns,
            rng,
            st,
            metrics,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn env_steps(&self) -> u64 {
        self.st.env_steps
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
        let mut terminated = vec![0.0f32; n];
        for i in 0..n {
            self.ep_returns[i] += out.reward[i] as f64;
            self.st.interval.reward_sum += out.reward[i] as f64;
            self.st.interval.error_sum += out.error[i] as f64;
            if out.done(i) {
                next_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&out.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
                terminated[i] = if out.flags[i] & FLAG_TERMINATED != 0 { 1.0 } else { 0.0 };
                self.st.interval.return_sum += self.ep_returns[i];
                self.st.interval.episodes += 1;
                self.ep_returns[i] = 0.0;
            }
        }
        self.st.interval.invalid += out.invalid_actions() as u64;
        self.st.interval.steps += n as u64;
        let new_obs = out.obs.clone();
        self.replay.push_batch(&self.obs, &actions, &out.reward, &next_obs, &terminated)?;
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

    /// Evaluate the deterministic policy on the fixed evaluation set.
    pub fn evaluate(&mut self) -> Result<EvalReport> {
        let t = Instant::now();
        if self.eval_env.is_none() {
            self.eval_env = Some(env::make_env(&self.cfg, self.cfg.train.backend, self.eval_set.len())?);
        }
        let env = self.eval_env.as_mut().context("evaluation env")?;
        let driver = Driver::Policy { actor: self.learner.actor(), device: &self.device };
        let report = eval::evaluate(&self.cfg, env.as_mut(), &driver, &self.eval_set)?;
        self.st.times.eval += t.elapsed().as_secs_f64();
        self.st.last_eval = Some((report.all.mean_error, report.all.final_error, report.all.success_rate));
        Ok(report)
    }

    /// Score the current policy on the selection set; keep it if it is the best so far.
    fn select(&mut self) -> Result<()> {
        let t = Instant::now();
        if self.select_env.is_none() {
            self.select_env = Some(env::make_env(&self.cfg, self.cfg.train.backend, self.cfg.eval.select_episodes)?);
        }
        let set = EvalSet::from_config(&self.cfg, self.cfg.eval.select_episodes, self.cfg.eval.seed.wrapping_add(1));
        let env = self.select_env.as_mut().context("selection env")?;
        let driver = Driver::Policy { actor: self.learner.actor(), device: &self.device };
        let r = eval::evaluate(&self.cfg, env.as_mut(), &driver, &set)?;
        let score = r.holdable.final_error + r.all.mean_error;
        self.st.last_select = Some(score);
        if score.is_finite() && self.st.best.is_none_or(|(b, _)| score < b) {
            self.st.best = Some((score, self.st.env_steps));
            self.export_policy(&self.dir.join(BEST_POLICY))?;
        }
        self.st.times.eval += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Evaluate an exported policy file on the evaluation set (the selected policy at the end).
    fn evaluate_file(&mut self, path: &Path) -> Result<EvalReport> {
        let t = Instant::now();
        let (actor, _) = crate::sac::Actor::load_exported(path, &self.device)?;
        if self.eval_env.is_none() {
            self.eval_env = Some(env::make_env(&self.cfg, self.cfg.train.backend, self.eval_set.len())?);
        }
        let env = self.eval_env.as_mut().context("evaluation env")?;
        let report = eval::evaluate(&self.cfg, env.as_mut(), &Driver::Policy { actor: &actor, device: &self.device }, &self.eval_set)?;
        self.st.times.eval += t.elapsed().as_secs_f64();
        self.st.last_eval = Some((report.all.mean_error, report.all.final_error, report.all.success_rate));
        Ok(report)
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
        self.metrics.write(&row)?;
        self.st.last_log_wall = self.st.wall_s;
        self.st.last_log_steps = self.st.env_steps;
        self.st.last_log_updates = updates;
        Ok(row)
    }

    /// Write a checkpoint of the whole run (learner, replay, envs, RNGs, counters).
    pub fn checkpoint(&mut self) -> Result<PathBuf> {
        let t = Instant::now();
        self.st.rng_seed = self.rng.get_seed();
        self.st.rng_word_pos = self.rng.get_word_pos().to_string();
        let snap = self.env.snapshot()?;
        let state_json = serde_json::to_vec_pretty(&self.st)?;
        let keep_replay = self.cfg.train.checkpoint_replay;
        let (learner, replay) = (&self.learner, &self.replay);
        let (obs, ep_returns) = (&self.obs, &self.ep_returns);
        let best = self.dir.join(BEST_POLICY);
        let dir = checkpoint::save_checkpoint(&self.dir, self.st.env_steps, KEEP_CHECKPOINTS, |tmp| {
            learner.save(&tmp.join("learner.safetensors"))?;
            if keep_replay {
                replay.save(&tmp.join("replay.safetensors"))?;
            }
            save_env_file(&tmp.join("env.safetensors"), &snap, obs, ep_returns)?;
            std::fs::write(tmp.join("trainer.json"), &state_json)?;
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
        let meta = policy_metadata(&self.cfg);
        checkpoint::write_atomic_with(path, |tmp| self.learner.export_actor(tmp, meta))
    }

    /// Train until `train.total_env_steps` (or `train.max_wall_s`), then evaluate and export.
    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<RunSummary> {
        let total = self.cfg.train.total_env_steps;
        progress.start(total, self.st.env_steps);
        let start = Instant::now();
        let wall0 = self.st.wall_s;
        let max_wall = self.cfg.train.max_wall_s;
        while self.st.env_steps < total {
            self.iterate()?;
            self.st.wall_s = wall0 + start.elapsed().as_secs_f64();
            if self.st.env_steps >= self.st.next_eval {
                while self.st.next_eval <= self.st.env_steps {
                    self.st.next_eval += self.cfg.train.eval_interval;
                }
                self.evaluate()?;
                if self.cfg.train.select_best {
                    self.select()?;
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
            if max_wall > 0.0 && self.st.wall_s >= max_wall {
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
            self.evaluate_file(&policy_path)?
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

/// What `policy.safetensors` carries besides the weights (README: "Policy export").
pub fn policy_metadata(cfg: &Config) -> HashMap<String, String> {
    let mut m = HashMap::new();
    m.insert("format".into(), "cspr-policy-v1".into());
    m.insert("obs_dim".into(), OBS_DIM.to_string());
    m.insert("act_dim".into(), ACT_DIM.to_string());
    m.insert("observation".into(), format!("{:?}", cfg.task.observation).to_lowercase());
    m.insert("action".into(), format!("{:?}", cfg.task.action).to_lowercase());
    m.insert("tension_mapping".into(), format!("{:?}", cfg.robot.tension_mapping).to_lowercase());
    m.insert("t_max".into(), cfg.robot.t_max.to_string());
    m.insert("t_hi".into(), cfg.robot.t_hi().to_string());
    m.insert("residual_scale".into(), cfg.task.residual_scale.to_string());
    m.insert("activation".into(), format!("{:?}", cfg.sac.activation).to_lowercase());
    m.insert("actor_hidden".into(), format!("{:?}", cfg.sac.actor_hidden));
    m.insert("log_std_bounds".into(), format!("[{}, {}]", cfg.sac.log_std_min, cfg.sac.log_std_max));
    m.insert("config".into(), cfg.to_toml());
    m
}

fn save_env_file(path: &Path, snap: &EnvSnapshot, obs: &[f32], ep_returns: &[f64]) -> Result<()> {
    let dev = Device::Cpu;
    let n = snap.step.len();
    let mut t = HashMap::new();
    t.insert("state".to_string(), Tensor::from_slice(&snap.state, (n, 8), &dev)?);
    t.insert("step".to_string(), Tensor::from_slice(&snap.step, n, &dev)?);
    t.insert("episode".to_string(), Tensor::from_slice(&snap.episode, n, &dev)?);
    let seed = [snap.seed as u32, (snap.seed >> 32) as u32];
    t.insert("seed".to_string(), Tensor::from_slice(&seed, 2, &dev)?);
    t.insert("obs".to_string(), Tensor::from_slice(obs, (n, OBS_DIM), &dev)?);
    t.insert("episode_return".to_string(), Tensor::from_slice(ep_returns, n, &dev)?);
    candle_core::safetensors::save(&t, path).with_context(|| format!("cannot write {}", path.display()))
}

fn load_env_file(path: &Path, n: usize) -> Result<(EnvSnapshot, Vec<f32>, Vec<f64>)> {
    let t = candle_core::safetensors::load(path, &Device::Cpu).with_context(|| format!("cannot read {}", path.display()))?;
    let get = |k: &str| t.get(k).with_context(|| format!("{}: no tensor `{k}`", path.display()));
    let step = get("step")?.to_vec1::<u32>()?;
    anyhow::ensure!(step.len() == n, "{} holds {} environments, the config {}", path.display(), step.len(), n);
    let seed = get("seed")?.to_vec1::<u32>()?;
    anyhow::ensure!(seed.len() == 2, "{}: seed must hold 2 words", path.display());
    let snap = EnvSnapshot {
        seed: seed[0] as u64 | ((seed[1] as u64) << 32),
        state: get("state")?.flatten_all()?.to_vec1::<f64>()?,
        step,
        episode: get("episode")?.to_vec1::<u32>()?,
    };
    let obs = get("obs")?.flatten_all()?.to_vec1::<f32>()?;
    let ret = get("episode_return")?.to_vec1::<f64>()?;
    Ok((snap, obs, ret))
}
