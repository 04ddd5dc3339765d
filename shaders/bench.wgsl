// Kernels for benchmarks and tests, never part of the production program: appended after
// step.wgsl only for an env built with `GpuEnvOptions::extra_wgsl` (src/bench/env.rs
// `BENCH_WGSL`), and run through `GpuEnv::dispatch_extra` on the env's own buffers.

// Benchmark actions, generated on the device: one hash per step, 16 bits per component,
// uniform on a grid of [-1, 1).
fn bench_action(key: u32, step: u32) -> vec2f {
    let h = pcg_hash(key ^ (0x80000000u | step));
    return vec2f(f32(h & 0xffffu), f32(h >> 16u)) * (1.0 / 32768.0) - 1.0;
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
    let row = states[i];
    var s = unpack_state(row.pv, row.tsk, row.out.xy);
    var c = cables(s.p);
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
            let r = env_step_at(&s, bench_action(key, s.step), &c);
            k = k + 1u;
            total = total + r.reward;
            flags = result_flags(r);
            error = r.error;
            done = r.terminated || r.truncated;
        }
        if (done) {
            s = reset_state(i, s.episode + 1u);
            c = cables(s.p);
            key = episode_key(~prm.seed_lo, prm.seed_hi, i, s.episode);
        }
    }
    store_state(i, s, flags, total, error);
}

// Test kernel: states[i].tsk = draw_u32(seed, i, prm.aux, k) for k = 0..4 (overwrites the rows).
@compute @workgroup_size(WG)
fn rng_main(@builtin(global_invocation_id) gid: vec3u, @builtin(num_workgroups) nwg: vec3u) {
    let i = env_index(gid, nwg);
    if (i >= prm.n) {
        return;
    }
    let d = vec4u(
        draw_u32(prm.seed_lo, prm.seed_hi, i, prm.aux, 0u),
        draw_u32(prm.seed_lo, prm.seed_hi, i, prm.aux, 1u),
        draw_u32(prm.seed_lo, prm.seed_hi, i, prm.aux, 2u),
        draw_u32(prm.seed_lo, prm.seed_hi, i, prm.aux, 3u),
    );
    states[i].tsk = d;
}
