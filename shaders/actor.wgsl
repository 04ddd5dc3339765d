// The SAC actor inside the rollout (issue 30 item 3): K steps of every environment without the
// host, each step the actor's forward on the observation, the tanh-squashed Gaussian sample
// (noise from the counter RNG of rng.wgsl), the action mapping and the physics of step_main,
// the auto-reset of reset_done_main; every transition written for the replay ring, read back
// in one copy. Its own module (src/env/gpu/actor.rs): the env program, then a header of the
// network's sizes as `const`s (a private array needs a constant size), then this file.
//
// Header (actor.rs `Shape::header`): A_H14, A_H24: hidden widths / 4 (padded with zero units);
// A_TANH: the hidden activation is tanh (else relu); the weights as uniform arrays of 4096
// vec4s (64 KiB, a binding's limit on lavapipe): `w_small` holds layer 1's rows and bias (A_W1,
// A_B1), layer 2's bias (A_B2), layer 3's rows and bias (A_W3, A_B3); `w_l2_<c>` hold layer 2's
// rows, a whole block of four rows each, and the header's `actor_layer2` runs the blocks of each
// binding in turn. A layer's row j (output unit j) holds its weights over the inputs, padded to
// whole vec4s. Uniform, not storage: lavapipe loads a storage vec4 lane by lane in a loop, and
// a [128, 64] actor ran 11x faster from uniform buffers (1.1e5 against 1.0e4 env-steps/s,
// 1024 envs). The paper robot's sizes are fixed: 8 observations (two vec4s), 2 actions, so the
// head is one vec4 (mean0, mean1, log_std0, log_std1).

// Whether the actor explores (samples) or acts deterministically (tanh of the mean): a
// pipeline constant, never a uniform branch.
override EXPLORE: bool = true;

// src/env/gpu/actor.rs `ActorParams`.
struct ActorParams {
    noise_lo: u32,
    noise_hi: u32,
    // The step counter of this dispatch (the noise's "episode" slot).
    step0: u32,
    // This step's slot in the block, and the block's steps (where the tail begins).
    slot: u32,
    log_std_min: f32,
    log_std_max: f32,
    steps: u32,
    pad0: u32,
}

// One per step of a block, bound at a dynamic offset.
@group(1) @binding(0) var<uniform> aprm: ActorParams;
// [K][n] transitions of 6 vec4s (obs.lo, obs.hi, (action, reward, error), next.lo, next.hi,
// (flags as a float, 0, 0, 0): exact, and no denormal a device could flush), then [n]
// observations after the block (2 vec4s).
@group(1) @binding(1) var<storage, read_write> transitions: array<vec4f>;
// Bindings 2 and up: the weights (the header).

var<private> h1: array<vec4f, A_H14>;
var<private> h2: array<vec4f, A_H24>;

const TRANSITION_VEC4S: u32 = 6u;

fn hidden_activation(x: vec4f) -> vec4f {
    if (A_TANH) {
        return tanh(x);
    }
    return max(x, vec4f(0.0));
}

// Standard normal noise of environment `env` at step counter `step`, one Box-Muller pair from
// draws 0 and 1 of the counter RNG (actor.rs `actor_noise`, the host twin, in the same f32
// operations).
fn actor_noise(env: u32, step: u32) -> vec2f {
    let key = episode_key(aprm.noise_lo, aprm.noise_hi, env, step);
    let u1 = unit_from_u32(pcg_hash(key ^ 0u));
    let u2 = unit_from_u32(pcg_hash(key ^ 1u));
    let r = sqrt(-2.0 * log(1.0 - u1));
    let th = 6.2831855 * u2;
    return vec2f(r * cos(th), r * sin(th));
}

// `[mean | unclamped log_std]` of the actor at observation `o` (sac/actor.rs `head`).
fn actor_head(o: Obs) -> vec4f {
    for (var j4 = 0u; j4 < A_H14; j4 = j4 + 1u) {
        let r = A_W1 + j4 * 8u;
        let acc = vec4f(
            dot(w_small[r], o.lo) + dot(w_small[r + 1u], o.hi),
            dot(w_small[r + 2u], o.lo) + dot(w_small[r + 3u], o.hi),
            dot(w_small[r + 4u], o.lo) + dot(w_small[r + 5u], o.hi),
            dot(w_small[r + 6u], o.lo) + dot(w_small[r + 7u], o.hi),
        );
        h1[j4] = hidden_activation(acc + w_small[A_B1 + j4]);
    }
    actor_layer2();
    var out = vec4f(0.0);
    for (var k4 = 0u; k4 < A_H24; k4 = k4 + 1u) {
        let x = h2[k4];
        out = out + vec4f(
            dot(w_small[A_W3 + k4], x),
            dot(w_small[A_W3 + A_H24 + k4], x),
            dot(w_small[A_W3 + 2u * A_H24 + k4], x),
            dot(w_small[A_W3 + 3u * A_H24 + k4], x),
        );
    }
    return out + w_small[A_B3];
}

// The action at observation `o` of environment `env` at step counter `step`: tanh(mean), or
// with EXPLORE tanh(mean + exp(clamp(log_std)) * eps) (sac/distribution.rs `rsample`).
fn actor_action(o: Obs, env: u32, step: u32) -> vec2f {
    let head = actor_head(o);
    var u = head.xy;
    if (EXPLORE) {
        let log_std = clamp(head.zw, vec2f(aprm.log_std_min), vec2f(aprm.log_std_max));
        u = u + exp(log_std) * actor_noise(env, step);
    }
    return tanh(u);
}

// Test entry point: the head and the action at the observation of every environment's state,
// written as transitions[3 i] = head, [3 i + 1] = (action, 0, 0), nothing stepped.
@compute @workgroup_size(WG)
fn actor_forward_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    let row = states[i];
    let s = unpack_state(row.pv, row.tsk, row.out.xy);
    let o = observation(s.p, s.v, s.a, s.p_d);
    transitions[2u * i] = actor_head(o);
    transitions[2u * i + 1u] = vec4f(actor_action(o, i, aprm.step0), 0.0, 0.0);
}

// One step of every environment with the actor in the loop, transition slot `aprm.slot` of the
// block: the semantics of step_main followed by reset_done_main where the episode ended, the
// transition stored with the real last observation of an ended episode as its next one, and the
// observation after the step (auto-reset applied) in the buffer's tail. A block of K steps is
// K dispatches in one submission, each with its own `aprm` (a dynamic offset): no host between
// them. (One dispatch looping over the K steps with the state in registers stopped early on
// lavapipe, after 16 steps of a [256, 256] actor and 57 of a [128, 128] one, with no error.)
@compute @workgroup_size(WG)
fn actor_step_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    // Every lane runs the actor (the last env's where the grid overhangs) and only the stores are
    // guarded: an early return would make the rest divergent control flow, and lavapipe then
    // loads each weight once per lane instead of once for all.
    let live = env_index(gid, nwg) < prm.n;
    let i = min(env_index(gid, nwg), prm.n - 1u);
    let row = states[i];
    var s = unpack_state(row.pv, row.tsk, row.out.xy);
    var c = cables(s.p);
    let o = observation(s.p, s.v, s.a, s.p_d);
    let action = actor_action(o, i, aprm.step0);
    let r = env_step_at(&s, action, &c);
    let next = observation(s.p, s.v, s.a, s.p_d);
    let flags = result_flags(r);
    var after = next;
    if (r.terminated || r.truncated) {
        s = reset_state(i, s.episode + 1u);
        after = observation(s.p, s.v, s.a, s.p_d);
    }
    if (!live) {
        return;
    }
    let base = (aprm.slot * prm.n + i) * TRANSITION_VEC4S;
    transitions[base] = o.lo;
    transitions[base + 1u] = o.hi;
    transitions[base + 2u] = vec4f(action, r.reward, r.error);
    transitions[base + 3u] = next.lo;
    transitions[base + 4u] = next.hi;
    transitions[base + 5u] = vec4f(f32(flags), 0.0, 0.0, 0.0);
    store_state(i, s, flags, r.reward, r.error);
    let tail = aprm.steps * prm.n * TRANSITION_VEC4S + 2u * i;
    transitions[tail] = after.lo;
    transitions[tail + 1u] = after.hi;
}
