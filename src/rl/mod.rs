//! Reinforcement learning of the match timing (paper §3): the MDP environment, its vectorised
//! form and GAE (all torch-free), and — behind the `rl` feature — PPO on libtorch.

pub mod env;
pub mod gae;
pub mod mlp;
#[cfg(feature = "rl")]
pub mod ppo;
pub mod vec_env;
