//! Reward normalisation with the semantics of gym's `NormalizeReward` wrapper (gym 0.23, the
//! version CleanRL's `ppo_continuous_action.py` wraps its environments with): each environment
//! keeps its discounted return G ← γ·G + r, a running variance of G over all environments and
//! steps is updated with every vector step, and the learner sees r / √(Var\[G\] + ε). Rewards are
//! scaled, never centred, so the sign and the relative size of the costs survive.
//!
//! Why: the raw return of one episode is ≈ −10⁵ seconds of waiting. A tanh critic cannot fit
//! targets that large (it saturates and predicts one constant, explained variance ≈ 0); dividing
//! by the running spread of the return brings the value targets to O(1) for any scenario, with
//! no hand-picked `--reward-scale`.

use serde::{Deserialize, Serialize};

/// Running mean and variance over batches (Chan et al.'s parallel update, as gym's
/// `RunningMeanStd`, which starts from mean 0, variance 1 and a count of 1e-4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningMeanStd {
    fn default() -> Self {
        RunningMeanStd {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl RunningMeanStd {
    /// Adds a batch of samples (population variance within the batch).
    pub fn update(&mut self, batch: &[f64]) {
        if batch.is_empty() {
            return;
        }
        let n = batch.len() as f64;
        let mean = batch.iter().sum::<f64>() / n;
        let var = batch.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let delta = mean - self.mean;
        let total = self.count + n;
        let m2 = self.var * self.count + var * n + delta * delta * self.count * n / total;
        self.mean += delta * n / total;
        self.var = m2 / total;
        self.count = total;
    }
}

/// `NormalizeReward` over a vector of environments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardNormalizer {
    /// Discounted return of each environment's running episode.
    pub returns: Vec<f64>,
    pub rms: RunningMeanStd,
    pub gamma: f64,
    pub epsilon: f64,
}

impl RewardNormalizer {
    pub fn new(num_envs: usize, gamma: f64) -> Self {
        RewardNormalizer {
            returns: vec![0.0; num_envs],
            rms: RunningMeanStd::default(),
            gamma,
            epsilon: 1e-8,
        }
    }

    /// Normalises one vector step's rewards in place; `dones[i]` ends environment i's episode
    /// (its return restarts from 0 after this step, as in the wrapper).
    pub fn normalise(&mut self, rewards: &mut [f64], dones: &[bool]) {
        debug_assert_eq!(rewards.len(), self.returns.len());
        for (g, &r) in self.returns.iter_mut().zip(rewards.iter()) {
            *g = *g * self.gamma + r;
        }
        self.rms.update(&self.returns);
        let scale = (self.rms.var + self.epsilon).sqrt();
        for r in rewards.iter_mut() {
            *r /= scale;
        }
        for (g, &d) in self.returns.iter_mut().zip(dones) {
            if d {
                *g = 0.0;
            }
        }
    }

    /// The divisor the next rewards will see (for logging).
    pub fn scale(&self) -> f64 {
        (self.rms.var + self.epsilon).sqrt()
    }
}
