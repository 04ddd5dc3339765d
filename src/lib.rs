//! cspr: Soft Actor-Critic for a cable-suspended parallel robot, with thousands of environments
//! stepped in lockstep by WGSL compute shaders (wgpu) and the learner in candle.
//!
//! Layout (see ARCHITECTURE.md): `config` holds every parameter; `env` the physics (CPU reference
//! and the batched backends); `gpu` the wgpu context; `sac` + `replay` the learner; `trainer`,
//! `eval`, `control`, `plot`, `bench` the orchestration the CLI (`main.rs`) calls.
pub mod bench_env;
pub mod bench_sac;
pub mod config;
pub mod control;
pub mod env;
pub mod gpu;
pub mod replay;
pub mod sac;
pub mod checkpoint;
pub mod eval;
pub mod metrics;
pub mod plot;
pub mod trainer;
