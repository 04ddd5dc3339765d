// The batched step kernels: one invocation per environment. Concatenated after rng.wgsl,
// physics.wgsl and control.wgsl (src/gpu/shader.rs `shader_source`).
//
// Buffers (src/env/gpu.rs): one io buffer bound in sections, `states` [n] EnvState |
// `scal_out` [3n] u32 (reward bits | flags | error bits) | `tension_out` [n] vec2f; `inputs` [n]
// vec2f (actions or tensions); `starts` [n] vec2f (the PD controller's episode starts).
//
// The observation is not written by the kernels: it is a function of the state (physics.wgsl
// `observation`, a copy or one f32 operation per component) that the host evaluates, bit for
// bit, on the state it reads back. Every storage access costs a per-lane loop on lavapipe, so
// `step_main` touches only what changes: it loads p, v, p_d, step and stores p, v, a, step.

// Workgroup size: set once, from Rust (`gpu::shader::WORKGROUP_SIZE` or the env's option).
override WG: u32 = 64u;
// What drives `step_main`: 0 normalized actions, 1 tensions (N), 2 the PD controller.
override INPUT_MODE: u32 = 0u;
// Write the applied tensions (`set_record_tension`).
override RECORD_TENSION: bool = false;

const FLAG_TERMINATED: u32 = 1u;
const FLAG_TRUNCATED: u32 = 2u;
const FLAG_INVALID_ACTION: u32 = 4u;

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read_write> states: array<EnvState>;
@group(0) @binding(2) var<storage, read> inputs: array<vec2f>;
@group(0) @binding(3) var<storage, read_write> scal_out: array<u32>;
@group(0) @binding(4) var<storage, read_write> tension_out: array<vec2f>;
@group(0) @binding(5) var<storage, read_write> starts: array<vec2f>;

// Environment index of an invocation; the dispatch is 2-D when n / WG exceeds the largest
// workgroup count of one dimension (rows of nwg.x * WG invocations).
fn env_index(gid: vec3u, nwg: vec3u) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn result_flags(r: StepResult) -> u32 {
    return select(0u, FLAG_TERMINATED, r.terminated)
        | select(0u, FLAG_TRUNCATED, r.truncated)
        | select(0u, FLAG_INVALID_ACTION, r.invalid_action);
}

fn write_scalars(i: u32, rew: f32, flags: u32, error: f32) {
    scal_out[i] = bitcast<u32>(rew);
    scal_out[prm.n + i] = flags;
    scal_out[2u * prm.n + i] = bitcast<u32>(error);
}

// One step of every environment: input -> tension -> integrate -> walls -> reward ->
// termination/truncation. Environments whose episode ended are reset by `reset_done_main`,
// dispatched by the host only when some flag says so (an `if` costs both branches on lavapipe).
@compute @workgroup_size(WG)
fn step_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    var s = EnvState(states[i].p, states[i].v, vec2f(0.0), states[i].p_d, states[i].step, 0u);
    var r: StepResult;
    if (INPUT_MODE == 0u) {
        r = env_step(&s, inputs[i]);
    } else if (INPUT_MODE == 1u) {
        r = step_tensions(&s, inputs[i]);
    } else {
        r = step_pd(&s, i);
    }
    states[i].p = s.p;
    states[i].v = s.v;
    states[i].a = s.a;
    states[i].step = s.step;
    write_scalars(i, r.reward, result_flags(r), r.error);
    if (RECORD_TENSION) {
        tension_out[i] = r.tension;
    }
}

// Auto-reset: every environment whose last step ended its episode begins the next one.
@compute @workgroup_size(WG)
fn reset_done_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    if ((scal_out[prm.n + i] & (FLAG_TERMINATED | FLAG_TRUNCATED)) != 0u) {
        states[i] = reset_state(i, states[i].episode + 1u);
    }
}

// Episode 0 of every environment from the seed in `prm`.
@compute @workgroup_size(WG)
fn reset_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    let s = reset_state(i, 0u);
    states[i] = s;
    starts[i] = s.p;
}

// After the host wrote states (reset_to, restore): the controller's episode start is taken as
// the current position, as `control::PdController::new` does.
@compute @workgroup_size(WG)
fn starts_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    starts[i] = states[i].p;
}

// Benchmark actions, generated on the device: uniform in [-1, 1) from the hash chain.
fn bench_action(key: u32, step: u32) -> vec2f {
    let h0 = pcg_hash(key ^ (0x80000000u | step));
    let h1 = pcg_hash(h0);
    return vec2f(unit_from_u32(h0), unit_from_u32(h1)) * 2.0 - 1.0;
}

// `prm.aux` steps per invocation with the state in registers, device-generated actions and
// the step semantics of step_main + reset_done_main (auto-reset when an episode ends). Only the
// end state is written (reward: the sum over the steps, flags and error: the last step's).
@compute @workgroup_size(WG)
fn bench_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    var s = states[i];
    var key = episode_key(~prm.seed_lo, prm.seed_hi, i, s.episode);
    var total = 0.0;
    var flags = 0u;
    var error = 0.0;
    var k = 0u;
    loop {
        if (k >= prm.aux) {
            break;
        }
        // Step until the episode ends or the budget is spent; the reset sits outside this
        // loop so that its code (run by every lane, masked) runs once per episode, not per step.
        var done = false;
        loop {
            if (k >= prm.aux || done) {
                break;
            }
            let r = env_step(&s, bench_action(key, s.step));
            k = k + 1u;
            total = total + r.reward;
            flags = result_flags(r);
            error = r.error;
            done = r.terminated || r.truncated;
        }
        if (done) {
            s = reset_state(i, s.episode + 1u);
            key = episode_key(~prm.seed_lo, prm.seed_hi, i, s.episode);
        }
    }
    write_scalars(i, total, flags, error);
    states[i] = s;
}

// Test kernel: scal_out[j] = draw_u32(seed, j / 4, prm.aux, j % 4) for j < 3n.
@compute @workgroup_size(WG)
fn rng_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let j = env_index(gid, nwg);
    if (j >= 3u * prm.n) {
        return;
    }
    scal_out[j] = draw_u32(prm.seed_lo, prm.seed_hi, j >> 2u, prm.aux, j & 3u);
}
