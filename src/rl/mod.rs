//! Reinforcement learning of the match timing (paper §3): the MDP environment, its vectorised
//! form, GAE and reward normalisation (all torch-free), and — behind the `rl` feature — PPO on
//! libtorch.

pub mod env;
pub mod gae;
pub mod normalize;
#[cfg(feature = "rl")]
pub mod ppo;
pub mod ppo_config;
pub mod vec_env;
