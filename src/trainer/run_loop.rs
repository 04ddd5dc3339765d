//! The loop both trainers run ([`run_loop`] over [`TrainLoop`]): evaluations on the fixed set,
//! selection of the best policy, the metrics log, checkpoints, and the final export and
//! evaluation. SAC's `Trainer` and APG's `ApgTrainer` supply only what one iteration does and what
//! their checkpoints hold.
use super::provenance::{Provenance, RunRecord};
use super::state::{StageTimes, TrainerState};
use super::{checkpoint, Progress, RunSummary, BEST_POLICY, KEEP_CHECKPOINTS};
use crate::config::Config;
use crate::env::gpu::actor::{ActorWeights, Noise};
use crate::env::{self, BatchedEnv};
use crate::eval::{self, Driver, EvalReport, EvalSet};
use crate::io::write_atomic;
use crate::metrics::{MetricsLog, MetricsRow};
use crate::sac::Actor;
use anyhow::{Context, Result};
use candle_core::Device;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The evaluation set and, with `train.select_best`, the selection set, each with its env.
pub(crate) struct Evaluation {
    eval_set: EvalSet,
    eval_env: Box<dyn BatchedEnv>,
    select: Option<(EvalSet, Box<dyn BatchedEnv>)>,
}

impl Evaluation {
    pub(crate) fn new(cfg: &Config) -> Result<Self> {
        let eval_set = EvalSet::from_config(cfg, cfg.eval.episodes, cfg.eval.seed);
        let eval_env = env::make_env(cfg, cfg.eval_backend(), eval_set.len())?;
        let select = if cfg.train.select_best {
            let set = EvalSet::from_config(cfg, cfg.eval.select_episodes, eval::selection_seed(cfg));
            let env = env::make_env(cfg, cfg.eval_backend(), set.len())?;
            Some((set, env))
        } else {
            None
        };
        Ok(Self { eval_set, eval_env, select })
    }

    /// Evaluate `actor` on the evaluation set (`selection = false`) or the selection set,
    /// recording the time and (evaluation set) the figures the metrics log shows in `st`.
    pub(crate) fn evaluate(&mut self, cfg: &Config, actor: &Actor, device: &Device, selection: bool, st: &mut TrainerState) -> Result<EvalReport> {
        let t = Instant::now();
        let driver = Driver::Policy { actor, device };
        let (set, env) = match (&mut self.select, selection) {
            (Some((set, env)), true) => (&*set, env.as_mut()),
            (None, true) => anyhow::bail!("no selection set (train.select_best is off)"),
            (_, false) => (&self.eval_set, self.eval_env.as_mut()),
        };
        let report = eval::evaluate(cfg, env, &driver, set)?;
        st.times.eval += t.elapsed().as_secs_f64();
        if !selection {
            st.last_eval = Some((report.all.mean_error, report.all.final_error, report.all.success_rate));
            st.last_eval_holdable = Some((report.holdable.final_error, report.holdable.success_rate));
        }
        Ok(report)
    }

    /// Score `actor` on the selection set; true if it is the best so far (recorded in `st`),
    /// which the caller then exports as the best policy.
    fn select(&mut self, cfg: &Config, actor: &Actor, device: &Device, st: &mut TrainerState) -> Result<bool> {
        let r = self.evaluate(cfg, actor, device, true, st)?;
        let score = r.holdable.final_error + r.all.mean_error;
        st.last_select = Some(score);
        let best = score.is_finite() && st.best.is_none_or(|(b, _)| score < b);
        if best {
            st.best = Some((score, st.env_steps));
        }
        Ok(best)
    }
}

/// The device actor's copy of `actor` (`env::gpu::actor`): its f32 parameters, written to the
/// device once per policy update by `GpuEnv::set_actor`.
pub fn device_actor_weights(actor: &Actor) -> Result<ActorWeights> {
    let mlp = actor.mlp();
    let params = mlp.params();
    let mut layers = Vec::with_capacity(params.len() / 2);
    for pair in params.chunks_exact(2) {
        let flat = |t: &candle_core::Tensor| -> Result<Vec<f32>> { Ok(t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?) };
        layers.push((flat(&pair[0])?, flat(&pair[1])?));
    }
    ActorWeights::new(&mlp.sizes(), mlp.activation(), (actor.log_std_min, actor.log_std_max), layers)
}

/// The host's actor for `env::cpu::rollout_host`: the candle `actor` on `device` at step t of a
/// block, sampled with the counter-RNG noise of `noise` at step counter `noise.step0 + t`
/// (`explore`), else its deterministic action (tanh of the mean, in f32): the same schedule
/// as the device actor's.
pub fn host_policy<'a>(actor: &'a Actor, device: &'a Device, explore: bool, noise: Noise) -> impl FnMut(&[f32], usize) -> Result<Vec<f32>> + 'a {
    move |obs: &[f32], t: usize| {
        let (od, ad) = (actor.obs_dim(), actor.act_dim());
        let n = obs.len() / od;
        let o = candle_core::Tensor::from_slice(obs, (n, od), device)?;
        let a = if explore {
            let eps = env::cpu::actor_noise_batch(noise.seed, noise.step0.wrapping_add(t as u32), n, ad);
            let eps = candle_core::Tensor::from_vec(eps, (n, ad), device)?;
            actor.distribution(&o)?.rsample(&eps)?.action
        } else {
            actor.deterministic(&o)?
        };
        Ok(a.flatten_all()?.to_vec1::<f32>()?)
    }
}

/// What [`run_loop`] borrows of a trainer at once.
pub(crate) struct LoopParts<'a> {
    pub(crate) cfg: &'a Config,
    pub(crate) dir: &'a Path,
    pub(crate) device: &'a Device,
    pub(crate) evals: &'a mut Evaluation,
    pub(crate) st: &'a mut TrainerState,
    /// run.json (None only for a trainer that was never created or resumed).
    pub(crate) record: &'a mut Option<RunRecord>,
}

/// A trainer as the training loop drives it: SAC's [`super::Trainer`] and APG's [`super::apg::ApgTrainer`]
/// differ in what one iteration does and what a checkpoint holds; the loop around them, its
/// evaluations, selection, logs and final export, is [`run_loop`] for both.
pub(crate) trait TrainLoop {
    fn parts(&mut self) -> LoopParts<'_>;
    /// One iteration: env steps and learning, counted in the state.
    fn iterate(&mut self) -> Result<()>;
    /// The current deterministic policy.
    fn actor(&self) -> Actor;
    /// Gradient updates so far.
    fn updates(&self) -> u64;
    fn export_policy(&self, path: &Path) -> Result<()>;
    /// Write the metrics row of the interval that ends now.
    fn log_row(&mut self) -> Result<MetricsRow>;
    fn checkpoint(&mut self) -> Result<PathBuf>;
}

/// Evaluate `actor` on the evaluation set (`selection = false`) or the selection set.
fn evaluate_actor(t: &mut dyn TrainLoop, actor: &Actor, selection: bool) -> Result<EvalReport> {
    let p = t.parts();
    p.evals.evaluate(p.cfg, actor, p.device, selection, p.st)
}

/// Score the current policy on the selection set; keep it if it is the best so far.
pub(crate) fn select(t: &mut dyn TrainLoop) -> Result<()> {
    let actor = t.actor();
    let p = t.parts();
    let best_path = p.dir.join(BEST_POLICY);
    if p.evals.select(p.cfg, &actor, p.device, p.st)? {
        t.export_policy(&best_path)?;
    }
    Ok(())
}

/// Train until `train.total_env_steps` (or `train.max_wall_s`, or `train.stop_final_error`),
/// then evaluate and export (the selected policy under `train.select_best`).
pub(crate) fn run_loop(t: &mut dyn TrainLoop, progress: &mut dyn Progress) -> Result<RunSummary> {
    let (cfg, dir, device) = {
        let p = t.parts();
        (p.cfg.clone(), p.dir.to_path_buf(), p.device.clone())
    };
    let tc = &cfg.train;
    save_record(t, None)?;
    progress.start(tc.total_env_steps, t.parts().st.env_steps);
    let start = Instant::now();
    let wall0 = t.parts().st.wall_s;
    let mut eta = Eta::default();
    loop {
        {
            let st = t.parts().st;
            if st.env_steps >= tc.total_env_steps || st.stopped_early {
                break;
            }
        }
        t.iterate()?;
        let st = t.parts().st;
        st.wall_s = wall0 + start.elapsed().as_secs_f64();
        let env_steps = st.env_steps;
        if due(&mut st.next_eval, tc.eval_interval, env_steps) {
            let actor = t.actor();
            let r = evaluate_actor(t, &actor, false)?;
            if tc.select_best {
                select(t)?;
            }
            if tc.stop_final_error > 0.0 && r.holdable.final_error <= tc.stop_final_error && r.holdable.success_rate >= tc.stop_success {
                // Logged now, so metrics.csv shows the evaluation that ended the run.
                t.parts().st.stopped_early = true;
                let row = t.log_row()?;
                progress.update(env_steps, &progress_message(&row, None));
            }
        }
        if due(&mut t.parts().st.next_log, tc.log_interval, env_steps) {
            let row = t.log_row()?;
            progress.update(env_steps, &progress_message(&row, eta.seconds_left(&row, tc)));
        }
        if due(&mut t.parts().st.next_checkpoint, tc.checkpoint_interval, env_steps) {
            t.checkpoint()?;
            save_record(t, None)?;
        }
        let st = t.parts().st;
        if (tc.max_wall_s > 0.0 && st.wall_s >= tc.max_wall_s) || st.stopped_early {
            break;
        }
    }
    let policy_path = dir.join("policy.safetensors");
    let report = if tc.select_best {
        select(t)?;
        t.export_policy(&dir.join("last_policy.safetensors"))?;
        let best_path = dir.join(BEST_POLICY);
        let bytes = std::fs::read(&best_path).with_context(|| format!("cannot read {}", best_path.display()))?;
        write_atomic(&policy_path, &bytes)?;
        let (actor, _) = Actor::load_exported(&policy_path, &device)?;
        evaluate_actor(t, &actor, false)?
    } else {
        t.export_policy(&policy_path)?;
        let actor = t.actor();
        evaluate_actor(t, &actor, false)?
    };
    let st = t.parts().st;
    st.wall_s = wall0 + start.elapsed().as_secs_f64();
    if st.interval.steps > 0 {
        t.log_row()?;
    }
    let updates = t.updates();
    let st = t.parts().st;
    let policy_env_steps = if tc.select_best { st.best.map(|b| b.1) } else { None };
    let stopped_by = StoppedBy::of(st, tc);
    write_eval_outputs(&dir, &report, st, updates, policy_env_steps, tc.total_env_steps, stopped_by)?;
    t.checkpoint()?;
    let done = t.parts().st.env_steps;
    save_record(t, Some((done, stopped_by)))?;
    progress.finish(&format!(
        "eval: final error {:.2} mm, success {:.0}%, mean error {:.2} mm",
        report.all.final_error * 1e3,
        report.all.success_rate * 100.0,
        report.all.mean_error * 1e3
    ));
    let st = t.parts().st;
    Ok(RunSummary {
        dir,
        env_steps: st.env_steps,
        planned_env_steps: tc.total_env_steps,
        stopped_by,
        updates,
        wall_s: st.wall_s,
        eval: report,
        times: st.times.clone(),
    })
}

/// What ended a run's training: its step budget, or a cap that cut it short.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StoppedBy {
    /// `train.total_env_steps` reached: the run did all it planned.
    Steps,
    /// `train.max_wall_s` reached first.
    MaxWallS,
    /// An evaluation met `train.stop_final_error` (and `train.stop_success`).
    StopFinalError,
}

impl StoppedBy {
    /// Why the loop of a finished run ended, from its counters (the loop's own conditions).
    fn of(st: &TrainerState, tc: &crate::config::TrainConfig) -> Self {
        if st.stopped_early {
            Self::StopFinalError
        } else if st.env_steps >= tc.total_env_steps {
            Self::Steps
        } else {
            Self::MaxWallS
        }
    }

    /// The config field behind it, as the run's printout names it.
    pub fn field(self) -> &'static str {
        match self {
            Self::Steps => "train.total_env_steps",
            Self::MaxWallS => "train.max_wall_s",
            Self::StopFinalError => "train.stop_final_error",
        }
    }
}

/// The time a run has left, from the pace of its last few log intervals (evaluations included,
/// so the estimate holds the mix of work the rest of the run will do), and the wall cap if one
/// is set and nearer.
#[derive(Default)]
struct Eta {
    /// (wall s, env steps) at the last log rows, oldest first.
    window: std::collections::VecDeque<(f64, u64)>,
}

impl Eta {
    /// Log rows the pace is measured over (fast.toml: one evaluation every four rows).
    const ROWS: usize = 4;

    fn seconds_left(&mut self, row: &MetricsRow, tc: &crate::config::TrainConfig) -> Option<f64> {
        self.window.push_back((row.wall_s, row.env_steps));
        if self.window.len() > Self::ROWS + 1 {
            self.window.pop_front();
        }
        let (&(w0, s0), &(w1, s1)) = (self.window.front()?, self.window.back()?);
        if s1 <= s0 || w1 <= w0 {
            return None;
        }
        let by_steps = tc.total_env_steps.saturating_sub(s1) as f64 * (w1 - w0) / (s1 - s0) as f64;
        Some(if tc.max_wall_s > 0.0 { by_steps.min((tc.max_wall_s - w1).max(0.0)) } else { by_steps })
    }
}

/// Rewrite run.json: at the start of a run (as it is), at a checkpoint (with the precision the
/// matmuls ran in so far), at the end (`end`: the steps done and what ended the run).
fn save_record(t: &mut dyn TrainLoop, end: Option<(u64, StoppedBy)>) -> Result<()> {
    let p = t.parts();
    let Some(r) = p.record.as_mut() else { return Ok(()) };
    match end {
        Some((steps, why)) => r.finish(steps, why),
        None if p.st.env_steps > r.current.from_env_steps => r.observe_matmuls(),
        None => {}
    }
    r.save(p.dir)
}

/// Whether a scheduled event at `next` is due at `env_steps`; if so `next` moves past it by
/// whole `interval`s (an event that is off waits at `u64::MAX`, never due).
fn due(next: &mut u64, interval: u64, env_steps: u64) -> bool {
    if env_steps < *next {
        return false;
    }
    while *next <= env_steps {
        *next += interval;
    }
    true
}

/// Refuse a directory that already holds a run.
pub fn refuse_existing_run(dir: &Path) -> Result<()> {
    if dir.join("config.toml").exists() {
        anyhow::bail!("{} already holds a run (config.toml exists): use --resume or another --out", dir.display());
    }
    Ok(())
}

/// Write `config.toml` and `run.json` of a new (assembled) run in group `group` (its learner on
/// `device`), and open its metrics log.
pub(crate) fn start_run_dir(cfg: &Config, dir: &Path, group: &str, device: &Device) -> Result<(MetricsLog, RunRecord)> {
    let me = Provenance::of_process(cfg, device, super::effective_threads(cfg.train.threads), 0);
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
    write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    let record = RunRecord::fresh(group, cfg.train.seed, me);
    record.save(dir)?;
    Ok((MetricsLog::open(&dir.join("metrics.csv"), Some(0))?, record))
}

/// The run.json of the run in `dir` continued by this process from `env_steps` (written when
/// its run starts).
pub(crate) fn resume_record(cfg: &Config, dir: &Path, device: &Device, env_steps: u64) -> Result<RunRecord> {
    RunRecord::resumed(dir, Provenance::of_process(cfg, device, super::effective_threads(cfg.train.threads), env_steps))
}

/// The run in `dir` from its newest checkpoint that `load` assembles (a newer one that does not
/// load is reported on stderr, skipped and left in place), its best policy restored from that
/// checkpoint and its metrics log reopened at the checkpoint's `env_steps`.
pub(crate) fn resume_newest<T>(
    dir: &Path,
    mut load: impl FnMut(&Path) -> Result<T>,
    env_steps: impl Fn(&T) -> u64,
) -> Result<(T, MetricsLog)> {
    let mut last_err = None;
    for ckpt in checkpoint::checkpoints_newest_first(dir)? {
        match load(&ckpt) {
            Ok(t) => {
                if let Some(e) = &last_err {
                    eprintln!("warning: the newer checkpoint could not be loaded ({e:#}); resuming from {}", ckpt.display());
                }
                restore_best_policy(dir, &ckpt)?;
                let log = MetricsLog::open(&dir.join("metrics.csv"), Some(env_steps(&t)))?;
                return Ok((t, log));
            }
            Err(e) => last_err = Some(e.context(format!("checkpoint {}", ckpt.display()))),
        }
    }
    Err(last_err.unwrap_or_else(|| anyhow::anyhow!("{} has no checkpoint", dir.display())))
}

/// Name of the trainer's state in a checkpoint.
const TRAINER_STATE: &str = "trainer.json";

/// Write checkpoint `ckpt-<env_steps>` of the run in `dir`: the learner's own files by `fill`,
/// then the trainer state and the best policy so far, which every trainer's checkpoint holds.
pub(crate) fn save_run_checkpoint(dir: &Path, st: &mut TrainerState, fill: impl FnOnce(&Path) -> Result<()>) -> Result<PathBuf> {
    let t = Instant::now();
    let state_json = serde_json::to_vec_pretty(&*st)?;
    let best = dir.join(BEST_POLICY);
    let ckpt = checkpoint::save_checkpoint(dir, st.env_steps, KEEP_CHECKPOINTS, |tmp| {
        fill(tmp)?;
        write_atomic(&tmp.join(TRAINER_STATE), &state_json)?;
        if best.exists() {
            std::fs::copy(&best, tmp.join(BEST_POLICY)).with_context(|| format!("cannot copy {}", best.display()))?;
        }
        Ok(())
    })?;
    st.times.checkpoint += t.elapsed().as_secs_f64();
    Ok(ckpt)
}

/// The trainer state a checkpoint holds.
pub(crate) fn load_trainer_state(ckpt: &Path) -> Result<TrainerState> {
    let path = ckpt.join(TRAINER_STATE);
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("malformed {}", path.display()))
}

/// The best policy of a resumed run is the one its checkpoint holds (a newer file was written
/// after the checkpoint by the run that crashed).
fn restore_best_policy(dir: &Path, ckpt: &Path) -> Result<()> {
    let in_ckpt = ckpt.join(BEST_POLICY);
    let here = dir.join(BEST_POLICY);
    if in_ckpt.exists() {
        let bytes = std::fs::read(&in_ckpt).with_context(|| format!("cannot read {}", in_ckpt.display()))?;
        write_atomic(&here, &bytes)?;
    } else if here.exists() {
        std::fs::remove_file(&here).with_context(|| format!("cannot remove {}", here.display()))?;
    }
    Ok(())
}

/// The metrics row of the log interval that ends now (its accumulators are reset), with the
/// last update's statistics and the last evaluation's figures.
pub(crate) fn interval_row(st: &mut TrainerState, updates: u64) -> MetricsRow {
    let iv = std::mem::take(&mut st.interval);
    let dt = (st.wall_s - st.last_log_wall).max(1e-9);
    let s = st.last_stats;
    let row = MetricsRow {
        env_steps: st.env_steps,
        updates,
        wall_s: st.wall_s,
        env_steps_per_s: (st.env_steps - st.last_log_steps) as f64 / dt,
        updates_per_s: (updates - st.last_log_updates) as f64 / dt,
        reward_mean: iv.reward_sum / iv.steps.max(1) as f64,
        episode_return: (iv.episodes > 0).then(|| iv.return_sum / iv.episodes as f64),
        train_error: iv.error_sum / iv.steps.max(1) as f64,
        critic_loss: s.map(|s| s.critic_loss),
        actor_loss: s.map(|s| s.actor_loss),
        alpha: s.map(|s| s.alpha),
        entropy: s.map(|s| s.entropy),
        q_mean: s.map(|s| s.q_mean),
        eval_mean_error: st.last_eval.map(|e| e.0),
        eval_final_error: st.last_eval.map(|e| e.1),
        eval_success: st.last_eval.map(|e| e.2),
        eval_holdable_final_error: st.last_eval_holdable.map(|e| e.0),
        eval_holdable_success: st.last_eval_holdable.map(|e| e.1),
        select_score: st.last_select,
        best_env_steps: st.best.map(|b| b.1),
        invalid_actions: iv.invalid,
        time_env_s: st.times.env,
        time_transfer_s: st.times.transfer,
        time_actor_s: st.times.actor,
        time_update_s: st.times.update,
        time_eval_s: st.times.eval,
        time_checkpoint_s: st.times.checkpoint,
        grad_norm: None,
    };
    st.last_log_wall = st.wall_s;
    st.last_log_steps = st.env_steps;
    st.last_log_updates = updates;
    row
}

fn progress_message(row: &MetricsRow, eta_s: Option<f64>) -> String {
    let mut m = match eta_s {
        Some(s) => format!("ETA {} | ", clock(s)),
        None => String::new(),
    };
    m.push_str(&format!("reward {:.3}", row.reward_mean));
    if let Some(e) = row.eval_final_error {
        m.push_str(&format!(" | eval final err {:.1} mm", e * 1e3));
    }
    m.push_str(&format!(" | {:.0} upd/s", row.updates_per_s));
    m
}

/// `s` seconds as m:ss (h:mm:ss from an hour on).
fn clock(s: f64) -> String {
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

/// `eval.json`, `eval_steps.csv` and `eval_episodes.csv` of a finished run; `policy_env_steps`:
/// when the exported (selected) policy was taken, None for the last one; `planned_env_steps` and
/// `stopped_by`: whether the run did what it planned.
fn write_eval_outputs(
    dir: &Path,
    report: &EvalReport,
    st: &TrainerState,
    updates: u64,
    policy_env_steps: Option<u64>,
    planned_env_steps: u64,
    stopped_by: StoppedBy,
) -> Result<()> {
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
        /// `train.total_env_steps`, the steps done (`env_steps`: whole batches, so possibly a
        /// few more) and what ended the training: a run a cap cut short says so here.
        planned_env_steps: u64,
        done_env_steps: u64,
        stopped_by: StoppedBy,
    }
    let out = Out {
        planned_env_steps,
        done_env_steps: st.env_steps,
        stopped_by,
        policy_env_steps: policy_env_steps.unwrap_or(st.env_steps),
        report,
        env_steps: st.env_steps,
        updates,
        wall_s: st.wall_s,
        times: &st.times,
    };
    write_atomic(&dir.join("eval.json"), serde_json::to_string_pretty(&out)?.as_bytes())?;
    eval::write_eval_tables(report, dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(wall_s: f64, env_steps: u64) -> MetricsRow {
        MetricsRow { wall_s, env_steps, ..Default::default() }
    }

    #[test]
    fn the_eta_is_the_recent_pace_over_the_steps_left_and_the_wall_cap_if_nearer() {
        let mut tc = Config::default().train;
        tc.total_env_steps = 100_000;
        tc.max_wall_s = 0.0;
        let mut eta = Eta::default();
        assert_eq!(eta.seconds_left(&row(10.0, 10_000), &tc), None, "no pace from one row");
        assert_eq!(eta.seconds_left(&row(20.0, 20_000), &tc), Some(80.0));
        // The pace is that of the last rows: a slower stretch counts in full once it is the window.
        for k in 1..=Eta::ROWS as u64 {
            eta.seconds_left(&row(20.0 + 4.0 * k as f64, 20_000 + 2_000 * k), &tc);
        }
        let left = eta.seconds_left(&row(40.0, 30_000), &tc).unwrap();
        assert!((left - 140.0).abs() < 1e-9, "{left}");
        tc.max_wall_s = 50.0;
        assert_eq!(eta.seconds_left(&row(44.0, 32_000), &tc), Some(6.0), "the cap ends the run first");
        assert_eq!(clock(59.6), "1:00");
        assert_eq!(clock(3725.0), "1:02:05");
    }
}
