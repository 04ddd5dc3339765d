//! Soft Actor-Critic in candle.
mod config;
pub use config::{Activation, SacConfig};
