//! n-step returns (`sac.n_step`): each env's newest transitions are held back until n of them
//! are known, then stored as one, `(s_t, a_t, sum_{k<n} gamma^k r_{t+k}, s_{t+n}, terminated)`,
//! so that one bootstrap spans n steps (the learner discounts it by gamma^n). A termination
//! flushes the held transitions with their shorter sums (no bootstrap follows them). A
//! truncation drops them: their n-step successor lies past the episode's end, and a row with a
//! shorter bootstrap would need its own discount; n - 1 rows an episode are lost. With n = 1
//! every transition passes through unchanged.
//!
//! The held transitions are part of the trainer's state (checkpointed), so a resumed run stores
//! exactly what an uninterrupted one does.
use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

/// One transition held back, newest last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Held {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: f32,
}

/// Transitions ready for [`super::ReplayBuffer::push_batch`], row-major columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rows {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<f32>,
}

impl Rows {
    fn push(&mut self, held: &[Held], gamma: f64, next_obs: &[f32], terminated: bool) {
        let ret = held.iter().rev().fold(0.0f64, |acc, h| h.reward as f64 + gamma * acc);
        self.obs.extend_from_slice(&held[0].obs);
        self.action.extend_from_slice(&held[0].action);
        self.reward.push(ret as f32);
        self.next_obs.extend_from_slice(next_obs);
        self.terminated.push(if terminated { 1.0 } else { 0.0 });
    }

    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
}

/// The per-env windows of held transitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NStepWindow {
    n: usize,
    gamma: f64,
    held: Vec<Vec<Held>>,
}

impl NStepWindow {
    /// Empty windows for `num_envs` envs.
    pub fn new(n: usize, gamma: f64, num_envs: usize) -> Result<Self> {
        ensure!(n >= 1, "n-step window: n must be at least 1, got {n}");
        Ok(Self { n, gamma, held: vec![Vec::new(); num_envs] })
    }

    /// Whether this window (e.g. one read from a checkpoint) belongs to a run of `n`, `gamma`,
    /// `num_envs`.
    pub fn check(&self, n: usize, gamma: f64, num_envs: usize) -> Result<()> {
        ensure!(
            self.n == n && self.gamma == gamma && self.held.len() == num_envs && self.held.iter().all(|h| h.len() < n),
            "n-step window of n = {}, gamma = {}, {} envs does not match the run's sac.n_step = {n}, sac.gamma = {gamma}, train.num_envs = {num_envs}",
            self.n,
            self.gamma,
            self.held.len()
        );
        Ok(())
    }

    /// One step of every env: its observation, action, reward, the observation after it (the
    /// episode's real last one where it ended), whether it terminated and whether it ended at all
    /// (terminated or truncated). Returns the transitions complete now, in env order.
    pub fn step(&mut self, obs: &[f32], action: &[f32], reward: &[f32], next_obs: &[f32], terminated: &[bool], done: &[bool]) -> Result<Rows> {
        let envs = self.held.len();
        ensure!(
            reward.len() == envs && terminated.len() == envs && done.len() == envs,
            "n-step window: {} rewards, {} terminated, {} done flags for {envs} envs",
            reward.len(),
            terminated.len(),
            done.len()
        );
        ensure!(obs.len() % envs.max(1) == 0 && action.len() % envs.max(1) == 0 && next_obs.len() == obs.len(), "n-step window: ragged columns");
        let (od, ad) = (obs.len() / envs.max(1), action.len() / envs.max(1));
        let mut rows = Rows::default();
        for (i, held) in self.held.iter_mut().enumerate() {
            held.push(Held { obs: obs[i * od..(i + 1) * od].to_vec(), action: action[i * ad..(i + 1) * ad].to_vec(), reward: reward[i] });
            let next = &next_obs[i * od..(i + 1) * od];
            if terminated[i] {
                for j in 0..held.len() {
                    rows.push(&held[j..], self.gamma, next, true);
                }
                held.clear();
                continue;
            }
            if held.len() == self.n {
                rows.push(held, self.gamma, next, false);
                held.remove(0);
            }
            if done[i] {
                held.clear();
            }
        }
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two envs, obs width 1 (the step index), action width 1.
    fn step(w: &mut NStepWindow, t: usize, r: [f32; 2], term: [bool; 2], done: [bool; 2]) -> Rows {
        let obs = [t as f32, 100.0 + t as f32];
        let next = [t as f32 + 1.0, 101.0 + t as f32];
        w.step(&obs, &obs, &r, &next, &term, &done).unwrap()
    }

    #[test]
    fn one_step_passes_every_transition_through() {
        let mut w = NStepWindow::new(1, 0.9, 2).unwrap();
        for t in 0..5 {
            let rows = step(&mut w, t, [t as f32, -(t as f32)], [t == 3, false], [t == 3, t == 2]);
            assert_eq!(rows.obs, vec![t as f32, 100.0 + t as f32]);
            assert_eq!(rows.next_obs, vec![t as f32 + 1.0, 101.0 + t as f32]);
            assert_eq!(rows.reward, vec![t as f32, -(t as f32)]);
            assert_eq!(rows.terminated, vec![if t == 3 { 1.0 } else { 0.0 }, 0.0]);
        }
    }

    #[test]
    fn three_step_sums_discounted_rewards_flushes_terminations_and_drops_truncations() {
        let g = 0.5;
        let mut w = NStepWindow::new(3, g, 2).unwrap();
        // Env 0: rewards 1, 2, 4, 8 then terminates at t = 4 (reward 16).
        // Env 1: rewards 1 each, truncated at t = 3.
        let r0 = [1.0, 2.0, 4.0, 8.0, 16.0];
        let mut out = Vec::new();
        for t in 0..5 {
            out.push(step(&mut w, t, [r0[t], 1.0], [t == 4, false], [t == 4, t == 3]));
        }
        assert!(out[0].is_empty() && out[1].is_empty());
        // t = 2: both windows full.
        assert_eq!(out[2].obs, vec![0.0, 100.0]);
        assert_eq!(out[2].reward, vec![1.0 + g as f32 * 2.0 + (g * g) as f32 * 4.0, 1.0 + 0.5 + 0.25]);
        assert_eq!(out[2].next_obs, vec![3.0, 103.0]);
        assert_eq!(out[2].terminated, vec![0.0, 0.0]);
        // t = 3: env 1 truncated: its full window is emitted (bootstrapping from the real last
        // observation), the two held after it are dropped.
        assert_eq!(out[3].obs, vec![1.0, 101.0]);
        assert_eq!(out[3].next_obs, vec![4.0, 104.0]);
        // t = 4: env 0 terminates: its 3 held transitions flushed with 3-, 2- and 1-step sums,
        // no bootstrap; env 1 starts over, nothing complete.
        assert_eq!(out[4].obs, vec![2.0, 3.0, 4.0]);
        assert_eq!(out[4].reward, vec![4.0 + 0.5 * 8.0 + 0.25 * 16.0, 8.0 + 0.5 * 16.0, 16.0]);
        assert_eq!(out[4].next_obs, vec![5.0; 3]);
        assert_eq!(out[4].terminated, vec![1.0; 3]);
        // Nothing is held by env 0 any more; env 1 holds t = 4 only.
        assert!(w.held[0].is_empty() && w.held[1].len() == 1);
    }

    #[test]
    fn the_window_round_trips_through_json_and_is_checked_against_the_run() {
        let mut w = NStepWindow::new(3, 0.98, 2).unwrap();
        step(&mut w, 0, [0.1, 0.2], [false; 2], [false; 2]);
        step(&mut w, 1, [1.0 / 3.0, 0.7], [false; 2], [false; 2]);
        let back: NStepWindow = serde_json::from_str(&serde_json::to_string(&w).unwrap()).unwrap();
        assert_eq!(back, w);
        back.check(3, 0.98, 2).unwrap();
        assert!(back.check(2, 0.98, 2).is_err());
        assert!(back.check(3, 0.99, 2).is_err());
        assert!(back.check(3, 0.98, 4).is_err());
    }
}
