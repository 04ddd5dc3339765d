// Counter-based per-environment RNG, bit for bit the same as src/env/rng.rs: a draw is a pure
// function of (seed, env id, episode, draw index), so resets need no stored RNG state.

// PCG-RXS-M-XS hash (Jarzynski & Olano, "Hash Functions for GPU Rendering", 2020).
fn pcg_hash(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// The `k`-th 32-bit draw of environment `env` in episode `episode`; the seed is (lo, hi).
fn draw_u32(seed_lo: u32, seed_hi: u32, env: u32, episode: u32, k: u32) -> u32 {
    var h = pcg_hash(seed_lo ^ 0x9E3779B9u);
    h = pcg_hash(h ^ seed_hi);
    h = pcg_hash(h ^ env);
    h = pcg_hash(h ^ episode);
    return pcg_hash(h ^ k);
}

// The hash chain up to the episode: draws k = 0, 1, ... are pcg_hash(episode_key ^ k).
fn episode_key(seed_lo: u32, seed_hi: u32, env: u32, episode: u32) -> u32 {
    var h = pcg_hash(seed_lo ^ 0x9E3779B9u);
    h = pcg_hash(h ^ seed_hi);
    h = pcg_hash(h ^ env);
    return pcg_hash(h ^ episode);
}

// Uniform in [0, 1): the top 24 bits, exact in f32 as in f64.
fn unit_from_u32(x: u32) -> f32 {
    return f32(x >> 8u) * (1.0 / 16777216.0);
}

fn draw_unit(seed_lo: u32, seed_hi: u32, env: u32, episode: u32, k: u32) -> f32 {
    return unit_from_u32(draw_u32(seed_lo, seed_hi, env, episode, k));
}

// Uniform point of a box given as (lo, span = hi - lo).
fn in_box(u: vec2f, lo: vec2f, span: vec2f) -> vec2f {
    return lo + u * span;
}

struct Pair {
    start: vec2f,
    p_d: vec2f,
}

// Start (draws 0, 1) and target (draws 2, 3) of an episode.
fn sample_pair(env: u32, episode: u32) -> Pair {
    let key = episode_key(prm.seed_lo, prm.seed_hi, env, episode);
    let u0 = unit_from_u32(pcg_hash(key ^ 0u));
    let u1 = unit_from_u32(pcg_hash(key ^ 1u));
    let u2 = unit_from_u32(pcg_hash(key ^ 2u));
    let u3 = unit_from_u32(pcg_hash(key ^ 3u));
    return Pair(in_box(vec2f(u0, u1), prm.start_lo, prm.start_span), in_box(vec2f(u2, u3), prm.target_lo, prm.target_span));
}

// A state at rest at `start` heading for `target`.
fn start_state(start: vec2f, p_d: vec2f, episode: u32) -> EnvState {
    let pv = apply_walls(start, vec2f(0.0));
    return EnvState(pv.p, pv.v, prm.gravity, p_d, 0u, episode);
}

// The state at the beginning of `episode`: at rest at the start (clamped onto the walls),
// acceleration g (zero tension).
fn reset_state(env: u32, episode: u32) -> EnvState {
    let pair = sample_pair(env, episode);
    return start_state(pair.start, pair.p_d, episode);
}
