//! Counter-based per-environment RNG, shared bit for bit with `shaders/rng.wgsl`: a draw is a
//! pure function of (seed, env id, episode, draw index), so resets need no stored RNG state,
//! are deterministic for a seed, differ across environments, and the GPU reproduces the CPU.
use super::dynamics::{apply_walls, EnvState, Params, V2};
use crate::config::Box2;

/// PCG-RXS-M-XS hash (Jarzynski & Olano, "Hash Functions for GPU Rendering", 2020).
pub fn pcg_hash(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// The `k`-th 32-bit draw of environment `env` in episode `episode`.
pub fn draw_u32(seed: u64, env: u32, episode: u32, k: u32) -> u32 {
    let lo = seed as u32;
    let hi = (seed >> 32) as u32;
    let mut h = pcg_hash(lo ^ 0x9E37_79B9);
    h = pcg_hash(h ^ hi);
    h = pcg_hash(h ^ env);
    h = pcg_hash(h ^ episode);
    pcg_hash(h ^ k)
}

/// Uniform in [0, 1): the top 24 bits, exact in f32 as in f64.
pub fn draw_unit(seed: u64, env: u32, episode: u32, k: u32) -> f64 {
    (draw_u32(seed, env, episode, k) >> 8) as f64 * (1.0 / 16_777_216.0)
}

fn in_box(u: [f64; 2], b: &Box2) -> V2 {
    V2::new(b.x[0] + u[0] * (b.x[1] - b.x[0]), b.y[0] + u[1] * (b.y[1] - b.y[0]))
}

/// Start (draws 0, 1) and target (draws 2, 3) of an episode.
pub fn sample_pair(seed: u64, env: u32, episode: u32, prm: &Params) -> (V2, V2) {
    let u = |k| draw_unit(seed, env, episode, k);
    (in_box([u(0), u(1)], &prm.start_box), in_box([u(2), u(3)], &prm.target_box))
}

/// The state at the beginning of `episode`: at rest at the start (clamped onto the walls),
/// acceleration g (zero tension).
pub fn reset_state(seed: u64, env: u32, episode: u32, prm: &Params) -> EnvState {
    let (start, target) = sample_pair(seed, env, episode, prm);
    start_state(start, target, episode, prm)
}

/// A state at rest at `start` heading for `target`.
pub fn start_state(start: V2, target: V2, episode: u32, prm: &Params) -> EnvState {
    let (p, v) = apply_walls(start, V2::zeros(), &prm.walls);
    EnvState { p, v, a: prm.gravity, target, step: 0, episode }
}
