//! The PPO hyperparameters in one table: [`HYPERPARAMETERS`] gives each one's name (the `train`
//! flag, with `-` for `_`, and the key in a run's `config.json`), its default as typed on the
//! command line, and what it means with the paper's value (Appendix A; CleanRL's names).
//! [`PpoConfig::default`], `ridematch train --help`, docs/TRAINING.md and the tests all read it.
//! Torch-free, so the defaults are known without libtorch.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

/// One hyperparameter of [`PpoConfig`].
pub struct Hyperparameter {
    /// The field's name (and the key in config.json); the flag is `--` + it with `-` for `_`.
    pub name: &'static str,
    /// The default as typed on the command line; `None` = unset.
    pub default: Option<&'static str>,
    /// What it means, with the paper's value.
    pub help: &'static str,
    set: fn(&mut PpoConfig, &str) -> Result<(), String>,
}

impl Hyperparameter {
    /// The command-line flag without its dashes, e.g. `learning-rate`.
    pub fn flag(&self) -> String {
        self.name.replace('_', "-")
    }
    /// Sets this field of `config` from its command-line text.
    pub fn set(&self, config: &mut PpoConfig, value: &str) -> Result<(), String> {
        (self.set)(config, value)
    }
}

/// A field's value from its command-line text.
trait FromFlag: Sized {
    fn from_flag(s: &str) -> Result<Self, String>;
}

macro_rules! from_str_flag {
    ($($t:ty),*) => {$(
        impl FromFlag for $t {
            fn from_flag(s: &str) -> Result<Self, String> {
                s.trim().parse().map_err(|e| format!("`{s}`: {e}"))
            }
        }
    )*};
}
from_str_flag!(u64, usize, f64, bool);

impl<T: FromFlag> FromFlag for Option<T> {
    fn from_flag(s: &str) -> Result<Self, String> {
        T::from_flag(s).map(Some)
    }
}

/// Declares [`PpoConfig`] and [`HYPERPARAMETERS`] from one list, so that a field, its default
/// and its help cannot drift apart.
macro_rules! hyperparameters {
    ($( $(#[$attr:meta])* $name:ident: $ty:ty = $default:expr, $help:literal; )*) => {
        /// PPO hyperparameters; defaults and meanings in [`HYPERPARAMETERS`].
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        pub struct PpoConfig {
            $( #[doc = $help] $(#[$attr])* pub $name: $ty, )*
        }

        /// Every hyperparameter, in the order `train --help` shows them.
        pub const HYPERPARAMETERS: &[Hyperparameter] = &[
            $( Hyperparameter {
                name: stringify!($name),
                default: $default,
                help: $help,
                set: |c, s| {
                    c.$name = FromFlag::from_flag(s)?;
                    Ok(())
                },
            }, )*
        ];

        impl PpoConfig {
            fn unset() -> Self {
                PpoConfig { $( $name: Default::default(), )* }
            }
        }
    };
}

hyperparameters! {
    seed: u64 = Some("10"),
        "Seed of the network initialisation, action sampling and training episodes (paper: 10).";
    total_timesteps: u64 = Some("2880000"),
        "Total environment steps (paper: 4,800 episodes × 600 = 2,880,000).";
    learning_rate: f64 = Some("2.5e-4"),
        "Adam learning rate (paper: 2.5e-4).";
    num_envs: usize = Some("4"),
        "Parallel environments (paper: 4).";
    num_steps: usize = Some("120"),
        "Steps per environment per rollout (paper: 120).";
    anneal_lr: bool = Some("true"),
        "Anneal the learning rate linearly to 0 (paper: true).";
    gamma: f64 = Some("1.0"),
        "Discount factor γ (paper: 1, the undiscounted finite-horizon return).";
    gae_lambda: f64 = Some("0.95"),
        "GAE λ (paper: 0.95).";
    num_minibatches: usize = Some("8"),
        "Minibatches per update epoch (paper: 8).";
    update_epochs: usize = Some("4"),
        "Update epochs K (paper: 4).";
    norm_adv: bool = Some("true"),
        "Normalise advantages per minibatch (paper: true).";
    clip_coef: f64 = Some("0.2"),
        "Surrogate clipping coefficient (paper: 0.2).";
    clip_vloss: bool = Some("true"),
        "Clipped value loss (paper: true).";
    ent_coef: f64 = Some("0.01"),
        "Entropy coefficient (paper: 0.01).";
    vf_coef: f64 = Some("0.5"),
        "Value-loss coefficient (paper: 0.5).";
    max_grad_norm: f64 = Some("1.0"),
        "Maximum global gradient norm (paper: 1).";
    target_kl: Option<f64> = None,
        "Stop an update's epochs early when approx KL exceeds this (paper: none).";
    hidden: usize = Some("64"),
        "Hidden units per layer (paper: 64).";
    layers: usize = Some("3"),
        "Hidden layers of actor and critic (paper: 3).";
    reward_scale: f64 = Some("1.0"),
        "Multiply rewards by this before learning (1 = the paper's raw rewards). Needed only with `--norm-reward false`: then choose it so that episode returns are O(1), e.g. 1e-5 for returns ≈ −2·10⁵ (with returns of −20 or more the tanh critic saturates, predicts one constant for every state — explained variance ≈ 0 in `updates.csv` — and the advantages are noise).";
    #[serde(default)]
    norm_reward: bool = Some("true"),
        "Divide rewards by the running standard deviation of the discounted return (gym's `NormalizeReward`, as CleanRL's continuous-action PPO; not in the paper, whose raw returns a tanh critic cannot fit). See `rl::normalize`.";
}

impl Default for PpoConfig {
    /// The table's defaults.
    fn default() -> Self {
        let mut c = PpoConfig::unset();
        for h in HYPERPARAMETERS {
            if let Some(d) = h.default {
                h.set(&mut c, d).expect("every default in the table parses");
            }
        }
        c
    }
}

impl PpoConfig {
    /// Environment steps per rollout: num_envs × num_steps.
    pub fn batch_size(&self) -> usize {
        self.num_envs * self.num_steps
    }
    /// Samples per minibatch.
    pub fn minibatch_size(&self) -> usize {
        self.batch_size() / self.num_minibatches
    }
    /// Updates in the run (whole rollouts within total_timesteps).
    pub fn num_iterations(&self) -> u64 {
        self.total_timesteps / self.batch_size() as u64
    }
    /// Refuses values PPO cannot run with, naming the flag.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.num_envs > 0 && self.num_steps > 0,
            "--num-envs and --num-steps must be positive"
        );
        ensure!(
            self.num_minibatches > 0 && self.batch_size().is_multiple_of(self.num_minibatches),
            "--num-minibatches must divide num_envs × num_steps"
        );
        ensure!(
            self.num_iterations() > 0,
            "--total-timesteps must cover at least one rollout ({} steps)",
            self.batch_size()
        );
        ensure!(
            self.learning_rate > 0.0 && self.learning_rate.is_finite(),
            "--learning-rate must be positive"
        );
        ensure!(
            (0.0..=1.0).contains(&self.gamma) && (0.0..=1.0).contains(&self.gae_lambda),
            "--gamma and --gae-lambda must be in [0, 1]"
        );
        ensure!(
            self.layers > 0 && self.hidden > 0,
            "--layers and --hidden must be positive"
        );
        ensure!(
            self.reward_scale > 0.0 && self.reward_scale.is_finite(),
            "--reward-scale must be positive"
        );
        Ok(())
    }
}

/// The table as Markdown (docs/TRAINING.md holds it; a test keeps the two equal).
pub fn markdown_table() -> String {
    let mut s = String::from("| flag | default | meaning |\n|---|---|---|\n");
    for h in HYPERPARAMETERS {
        s += &format!(
            "| `--{}` | {} | {} |\n",
            h.flag(),
            h.default.unwrap_or("unset"),
            h.help
        );
    }
    s
}
