//! The network layer both learners (`sac/`, `apg/`) build on. Who uses whom, bottom up:
//!
//! - [`kernels`] (the leaf): matmuls (f32 `gemm`, or bf16 on the AMX tiles) and element-wise
//!   passes, fused CPU loops or stock candle ops, and the fork-join a learner's threads run;
//! - [`mlp`]: the MLP with its explicit backward pass (members stacked for the twin critics);
//! - [`adam`]: Adam without weight decay, propose/commit, checkpointable;
//! - [`params`]: where a learner's state comes from (fresh or a file), through one `VarBuilder`.
//!
//! Nothing here knows of a learner: what a policy or a critic is lives in `sac/`.
pub mod adam;
pub mod kernels;
pub mod mlp;
pub mod native;
pub mod params;

pub use adam::{Adam, AdamConfig};
pub use kernels::Kernels;
pub use mlp::{Dense, Mlp, MlpGrads, MlpTape};
pub use params::StateSource;
