//! Replay buffer.
