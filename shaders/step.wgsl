// The batched step kernels: one invocation per environment. Concatenated after rng.wgsl,
// physics.wgsl and control.wgsl (src/env/gpu/program.rs `shader_source`).
//
// Buffers (src/env/gpu/mod.rs): one io buffer bound in sections, `states` [n] EnvRow |
// `tension_out` [n] vec2f; `inputs` [n] vec2f (actions or tensions); `starts` [n] vec2f (the
// PD controller's episode starts).
//
// An EnvRow is the state and the last step's outputs in three vec4s. Every storage access
// instruction costs a loop over the SIMD lanes on lavapipe (Mesa 22; the components of a vector
// inside one iteration), so a step moves whole vec4s, read-write ones apart from write-only
// ones: 3 loads (pv, tsk, the input) and 3 stores (pv, tsk, out). The observation is not
// written: it is a function of the state (physics.wgsl `observation`) that the host evaluates on
// the state it reads back.

// Workgroup size: set once, from Rust (`env::gpu::program::WORKGROUP_SIZE` or the env's option).
override WG: u32 = 64u;
// What drives `step_main`: 0 normalized actions, 1 tensions (N), 2 the PD controller.
override INPUT_MODE: u32 = 0u;
// Write the applied tensions (`set_record_tension`).
override RECORD_TENSION: bool = false;

const FLAG_TERMINATED: u32 = 1u;
const FLAG_TRUNCATED: u32 = 2u;
const FLAG_INVALID_ACTION: u32 = 4u;

// `GpuEnvState` of src/env/gpu/layout.rs, 48 bytes: pv = (p, v); tsk = (bits of p_d, step | flags
// << FLAG_SHIFT, episode); out = (a, reward, error) of the last step.
struct EnvRow {
    pv: vec4f,
    tsk: vec4u,
    out: vec4f,
}

// The step counter shares its word with the flags (episode_steps < 2^FLAG_SHIFT, checked by
// the host).
const FLAG_SHIFT: u32 = 29u;
const STEP_MASK: u32 = 0x1fffffffu;

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read_write> states: array<EnvRow>;
@group(0) @binding(2) var<storage, read> inputs: array<vec2f>;
@group(0) @binding(3) var<storage, read_write> tension_out: array<vec2f>;
@group(0) @binding(4) var<storage, read_write> starts: array<vec2f>;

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

fn unpack_state(pv: vec4f, tsk: vec4u, a: vec2f) -> EnvState {
    return EnvState(pv.xy, pv.zw, a, bitcast<vec2f>(tsk.xy), tsk.z & STEP_MASK, tsk.w);
}

fn pack_task(s: EnvState, flags: u32) -> vec4u {
    return vec4u(bitcast<vec2u>(s.p_d), s.step | (flags << FLAG_SHIFT), s.episode);
}

fn store_state(i: u32, s: EnvState, flags: u32, rew: f32, error: f32) {
    states[i] = EnvRow(vec4f(s.p, s.v), pack_task(s, flags), vec4f(s.a, rew, error));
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
    let tsk = states[i].tsk;
    // The last acceleration only where the rate penalty needs it (one storage load less otherwise).
    var a_last = vec2f(0.0);
    if (RATE_PENALTY) {
        a_last = states[i].out.xy;
    }
    var s = unpack_state(states[i].pv, tsk, a_last);
    var r: StepResult;
    if (INPUT_MODE == 0u) {
        r = env_step(&s, inputs[i]);
    } else if (INPUT_MODE == 1u) {
        r = step_tensions(&s, inputs[i]);
    } else {
        r = step_pd(&s, i);
    }
    states[i].pv = vec4f(s.p, s.v);
    states[i].tsk = pack_task(s, result_flags(r));
    states[i].out = vec4f(s.a, r.reward, r.error);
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
    let tsk = states[i].tsk;
    let flags = tsk.z >> FLAG_SHIFT;
    if ((flags & (FLAG_TERMINATED | FLAG_TRUNCATED)) != 0u) {
        let out = states[i].out;
        store_state(i, reset_state(i, tsk.w + 1u), flags, out.z, out.w);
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
    store_state(i, s, 0u, 0.0, 0.0);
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
    starts[i] = states[i].pv.xy;
}
