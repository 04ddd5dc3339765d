//! The loop both trainers run ([`run_loop`] over [`TrainLoop`]): evaluations on the fixed set,
//! selection of the best policy, the metrics log, checkpoints, and the final export and
//! evaluation. SAC's `Trainer` and APG's `ApgTrainer` supply only what one iteration does and what
//! their checkpoints hold.
use super::state::{StageTimes, TrainerState};
use super::{checkpoint, Progress, RunSummary, BEST_POLICY, KEEP_CHECKPOINTS};
use crate::config::Config;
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
            let set = EvalSet::from_config(cfg, cfg.eval.select_episodes, cfg.eval.seed.wrapping_add(1));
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

/// What [`run_loop`] borrows of a trainer at once.
pub(crate) struct LoopParts<'a> {
    pub(crate) cfg: &'a Config,
    pub(crate) dir: &'a Path,
    pub(crate) device: &'a Device,
    pub(crate) evals: &'a mut Evaluation,
    pub(crate) st: &'a mut TrainerState,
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
    progress.start(tc.total_env_steps, t.parts().st.env_steps);
    let start = Instant::now();
    let wall0 = t.parts().st.wall_s;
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
                progress.update(env_steps, &progress_message(&row));
            }
        }
        if due(&mut t.parts().st.next_log, tc.log_interval, env_steps) {
            let row = t.log_row()?;
            progress.update(env_steps, &progress_message(&row));
        }
        if due(&mut t.parts().st.next_checkpoint, tc.checkpoint_interval, env_steps) {
            t.checkpoint()?;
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
    write_eval_outputs(&dir, &report, st, updates, policy_env_steps)?;
    t.checkpoint()?;
    progress.finish(&format!(
        "eval: final error {:.2} mm, success {:.0}%, mean error {:.2} mm",
        report.all.final_error * 1e3,
        report.all.success_rate * 100.0,
        report.all.mean_error * 1e3
    ));
    let st = t.parts().st;
    Ok(RunSummary { dir, env_steps: st.env_steps, updates, wall_s: st.wall_s, eval: report, times: st.times.clone() })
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
pub(crate) fn refuse_existing_run(dir: &Path) -> Result<()> {
    if dir.join("config.toml").exists() {
        anyhow::bail!("{} already holds a run (config.toml exists): use --resume or another --out", dir.display());
    }
    Ok(())
}

/// Write `config.toml` and `run.json` of a new (assembled) run in group `group`, and open its
/// metrics log.
pub(crate) fn start_run_dir(cfg: &Config, dir: &Path, group: &str) -> Result<MetricsLog> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
    write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    let run_json = serde_json::json!({ "group": group, "seed": cfg.train.seed });
    write_atomic(&dir.join("run.json"), run_json.to_string().as_bytes())?;
    MetricsLog::open(&dir.join("metrics.csv"), Some(0))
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

fn progress_message(row: &MetricsRow) -> String {
    let mut m = format!("reward {:.3}", row.reward_mean);
    if let Some(e) = row.eval_final_error {
        m.push_str(&format!(" | eval final err {:.1} mm", e * 1e3));
    }
    m.push_str(&format!(" | {:.0} upd/s", row.updates_per_s));
    m
}

/// `eval.json` and `eval_steps.csv` of a finished run; `policy_env_steps`: when the exported
/// (selected) policy was taken, None for the last one.
fn write_eval_outputs(dir: &Path, report: &EvalReport, st: &TrainerState, updates: u64, policy_env_steps: Option<u64>) -> Result<()> {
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
        policy_env_steps: policy_env_steps.unwrap_or(st.env_steps),
        report,
        env_steps: st.env_steps,
        updates,
        wall_s: st.wall_s,
        times: &st.times,
    };
    write_atomic(&dir.join("eval.json"), serde_json::to_string_pretty(&out)?.as_bytes())?;
    eval::write_per_step_csv(report, &dir.join("eval_steps.csv"))
}
