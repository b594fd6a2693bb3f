//! Reinforcement learning of the match timing (paper §3): the MDP environment and its
//! vectorised form. The PPO learner on libtorch lives behind the `rl` feature.

pub mod env;
pub mod vec_env;
