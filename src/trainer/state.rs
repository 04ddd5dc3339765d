//! The trainer's own state (apart from learner, replay, env and the n-step window, which have their own files):
//! counters, schedules, the current log interval's accumulators, stage timers. Written as
//! `trainer.json` in every checkpoint.
use crate::config::Config;
use crate::sac::UpdateStats;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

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
pub(super) struct Interval {
    pub(super) reward_sum: f64,
    pub(super) error_sum: f64,
    pub(super) steps: u64,
    pub(super) return_sum: f64,
    pub(super) episodes: u64,
    pub(super) invalid: u64,
}

/// Everything of the trainer apart from learner, replay and env (those have their own files).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct TrainerState {
    pub(super) env_steps: u64,
    pub(super) iterations: u64,
    pub(super) wall_s: f64,
    pub(super) times: StageTimes,
    pub(super) interval: Interval,
    pub(super) next_log: u64,
    pub(super) next_eval: u64,
    pub(super) next_checkpoint: u64,
    pub(super) rng_seed: [u8; 32],
    pub(super) rng_word_pos: String,
    pub(super) last_stats: Option<StatsRecord>,
    pub(super) last_eval: Option<(f64, f64, f64)>,
    /// Final error and success of the last evaluation on the holdable targets.
    #[serde(default)]
    pub(super) last_eval_holdable: Option<(f64, f64)>,
    /// An evaluation met `train.stop_final_error` / `stop_success`: the run ends.
    #[serde(default)]
    pub(super) stopped_early: bool,
    pub(super) last_select: Option<f64>,
    /// Selection score and env steps of the best policy so far (`train.select_best`).
    pub(super) best: Option<(f64, u64)>,
    pub(super) last_log_wall: f64,
    pub(super) last_log_steps: u64,
    pub(super) last_log_updates: u64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub(super) struct StatsRecord {
    pub(super) critic_loss: f64,
    pub(super) actor_loss: f64,
    pub(super) alpha: f64,
    pub(super) entropy: f64,
    pub(super) q_mean: f64,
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

impl TrainerState {
    /// The state of a run that has not begun.
    pub(super) fn fresh(cfg: &Config) -> Self {
        let t = &cfg.train;
        Self {
            env_steps: 0,
            iterations: 0,
            wall_s: 0.0,
            times: StageTimes::default(),
            interval: Interval::default(),
            next_log: t.log_interval,
            next_eval: if t.eval_interval > 0 { t.eval_interval } else { u64::MAX },
            next_checkpoint: if t.checkpoint_interval > 0 { t.checkpoint_interval } else { u64::MAX },
            rng_seed: ChaCha8Rng::seed_from_u64(t.seed.wrapping_add(0x00A1_1CE5)).get_seed(),
            rng_word_pos: "0".into(),
            last_stats: None,
            last_eval: None,
            last_eval_holdable: None,
            stopped_early: false,
            last_select: None,
            best: None,
            last_log_wall: 0.0,
            last_log_steps: 0,
            last_log_updates: 0,
        }
    }

    /// The trainer's generator (random actions before learning starts) where it stood.
    pub(super) fn rng(&self) -> anyhow::Result<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(self.rng_seed);
        rng.set_word_pos(self.rng_word_pos.parse::<u128>().map_err(|e| anyhow::anyhow!("trainer.json: rng_word_pos: {e}"))?);
        Ok(rng)
    }

    /// Records where `rng` stands (before a checkpoint).
    pub(super) fn keep_rng(&mut self, rng: &ChaCha8Rng) {
        self.rng_seed = rng.get_seed();
        self.rng_word_pos = rng.get_word_pos().to_string();
    }
}
