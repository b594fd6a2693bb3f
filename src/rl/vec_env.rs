//! `num_envs` environments with distinct episode seeds, stepped in parallel, auto-resetting.
//!
//! Environment `i`'s `k`-th episode uses the training seed
//! [`episode_seed`]`(Training, base_seed, k · num_envs + i)`: every episode of a run is distinct,
//! and none is an evaluation episode.

use super::env::{MatchTimingEnv, RewardConfig, Transition};
use crate::policy::features::{normalise_into, ObsScales};
use crate::sim::metrics::EpisodeMetrics;
use crate::sim::scenario::{episode_seed, SeedPurpose, Setup};
use anyhow::{ensure, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// A finished episode, reported when its environment auto-resets.
#[derive(Debug, Clone)]
pub struct FinishedEpisode {
    pub env: usize,
    pub seed: u64,
    /// Σ of the natural reward (equal to Σ of the shaped reward, see PBRS).
    pub episode_return: f64,
    pub shaped_return: f64,
    pub metrics: EpisodeMetrics,
}

struct Slot {
    env: MatchTimingEnv,
    episode: u64,
    seed: u64,
    ret: f64,
    shaped: f64,
    /// Actions taken so far in the running episode (what an exact resume replays).
    actions: Vec<bool>,
}

/// Where one environment is, for resuming a run exactly: its episode index and the actions taken
/// so far in that episode, as a string of `0` (skip) and `1` (match). Episodes are deterministic
/// given their seed and actions, so replaying them restores the world bit for bit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvPosition {
    pub episode: u64,
    pub actions: String,
}

/// The seed of environment `env`'s `episode`-th episode (see the module docs).
fn training_seed(base: u64, num_envs: usize, env: usize, episode: u64) -> u64 {
    episode_seed(
        SeedPurpose::Training,
        base,
        episode * num_envs as u64 + env as u64,
    )
}

pub struct VecEnv {
    slots: Vec<Slot>,
    base_seed: u64,
    scales: ObsScales,
}

/// One step of all environments.
pub struct VecStep {
    /// Next observations (normalised), row-major `num_envs × obs_dim`; after a `done`, the new
    /// episode's s_0.
    pub obs: Vec<f32>,
    /// Rewards the learner sees (shaped when PBRS is on).
    pub rewards: Vec<f64>,
    pub dones: Vec<bool>,
    pub finished: Vec<FinishedEpisode>,
}

/// One environment's step: its transition, the next normalised observation, and the episode it
/// finished, if any.
type SlotStep = (Transition, Vec<f32>, Option<FinishedEpisode>);

impl VecEnv {
    /// `num_envs` environments whose policy sees observations normalised by `scales`.
    pub fn new(
        setup: Arc<Setup>,
        reward: RewardConfig,
        scales: ObsScales,
        num_envs: usize,
        base_seed: u64,
    ) -> Result<Self> {
        let preview = scales.features.needs_preview();
        let mut slots: Vec<Slot> = (0..num_envs)
            .map(|_| Slot {
                env: MatchTimingEnv::new(setup.clone(), reward).with_preview(preview),
                episode: 0,
                seed: 0,
                ret: 0.0,
                shaped: 0.0,
                actions: Vec::new(),
            })
            .collect();
        for (i, s) in slots.iter_mut().enumerate() {
            s.seed = training_seed(base_seed, num_envs, i, 0);
            s.env.reset(s.seed)?;
        }
        Ok(VecEnv {
            slots,
            base_seed,
            scales,
        })
    }

    /// Where every environment is (what an exact resume needs).
    pub fn positions(&self) -> Vec<EnvPosition> {
        self.slots
            .iter()
            .map(|s| EnvPosition {
                episode: s.episode,
                actions: s
                    .actions
                    .iter()
                    .map(|&a| if a { '1' } else { '0' })
                    .collect(),
            })
            .collect()
    }

    /// Puts every environment where [`VecEnv::positions`] said it was: at the start of its
    /// episode, then replays that episode's actions.
    pub fn resume_at(&mut self, positions: &[EnvPosition]) -> Result<()> {
        ensure!(
            positions.len() == self.slots.len(),
            "resume state has {} environments, the run {}",
            positions.len(),
            self.slots.len()
        );
        let n = self.slots.len();
        let base = self.base_seed;
        self.slots
            .par_iter_mut()
            .zip(positions.par_iter())
            .enumerate()
            .try_for_each(|(i, (slot, p))| -> Result<()> {
                slot.episode = p.episode;
                slot.seed = training_seed(base, n, i, p.episode);
                slot.ret = 0.0;
                slot.shaped = 0.0;
                slot.actions.clear();
                slot.env.reset(slot.seed)?;
                for c in p.actions.chars() {
                    ensure!(
                        c == '0' || c == '1',
                        "resume state: action `{c}` is not 0 or 1"
                    );
                    let a = c == '1';
                    let tr = slot.env.step(a)?;
                    ensure!(
                        !tr.done,
                        "resume state: environment {i}'s episode ends before its recorded actions"
                    );
                    slot.ret += tr.reward;
                    slot.shaped += tr.shaped_reward;
                    slot.actions.push(a);
                }
                Ok(())
            })
    }

    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }

    pub fn scales(&self) -> &ObsScales {
        &self.scales
    }

    /// Length of one observation.
    pub fn obs_dim(&self) -> usize {
        self.scales.dim()
    }

    /// Current normalised observations, row-major `num_envs × obs_dim`.
    pub fn observations(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.slots.len() * self.obs_dim());
        for s in &self.slots {
            normalise_into(s.env.observation(), &self.scales, &mut out);
        }
        out
    }

    /// Steps every environment with its action (in parallel).
    pub fn step(&mut self, actions: &[bool]) -> Result<VecStep> {
        let n = self.slots.len();
        let (base, scales) = (self.base_seed, self.scales);
        let results: Vec<Result<SlotStep>> = self
            .slots
            .par_iter_mut()
            .zip(actions.par_iter())
            .enumerate()
            .map(|(i, (slot, &a))| {
                let tr = slot.env.step(a)?;
                slot.ret += tr.reward;
                slot.shaped += tr.shaped_reward;
                slot.actions.push(a);
                let mut finished = None;
                if tr.done {
                    let metrics = slot.env.world().expect("running").metrics();
                    finished = Some(FinishedEpisode {
                        env: i,
                        seed: slot.seed,
                        episode_return: slot.ret,
                        shaped_return: slot.shaped,
                        metrics,
                    });
                    slot.episode += 1;
                    slot.seed = training_seed(base, n, i, slot.episode);
                    slot.ret = 0.0;
                    slot.shaped = 0.0;
                    slot.actions.clear();
                    slot.env.reset(slot.seed)?;
                }
                let mut obs = Vec::with_capacity(scales.dim());
                normalise_into(slot.env.observation(), &scales, &mut obs);
                Ok((tr, obs, finished))
            })
            .collect();
        let mut out = VecStep {
            obs: Vec::with_capacity(n * self.scales.dim()),
            rewards: Vec::with_capacity(n),
            dones: Vec::with_capacity(n),
            finished: Vec::new(),
        };
        for r in results {
            let (tr, obs, fin) = r?;
            out.obs.extend(obs);
            out.rewards.push(tr.shaped_reward);
            out.dones.push(tr.done);
            out.finished.extend(fin);
        }
        Ok(out)
    }
}
