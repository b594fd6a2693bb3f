//! `num_envs` environments with distinct episode seeds, stepped in parallel, auto-resetting.
//!
//! Environment `i`'s `k`-th episode uses the training seed
//! [`episode_seed`]`(Training, base_seed, k · num_envs + i)`: every episode of a run is distinct,
//! and none is an evaluation episode.

use super::env::{normalise, MatchTimingEnv, ObsScales, RewardConfig, Transition, OBS_DIM};
use crate::metrics::EpisodeMetrics;
use crate::scenario::{episode_seed, SeedPurpose, Setup};
use anyhow::Result;
use rayon::prelude::*;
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
}

pub struct VecEnv {
    slots: Vec<Slot>,
    base_seed: u64,
    scales: ObsScales,
}

/// One step of all environments.
pub struct VecStep {
    /// Next observations (normalised), `num_envs × OBS_DIM`; after a `done`, the new episode's s_0.
    pub obs: Vec<[f32; OBS_DIM]>,
    /// Rewards the learner sees (shaped when PBRS is on).
    pub rewards: Vec<f64>,
    pub dones: Vec<bool>,
    pub finished: Vec<FinishedEpisode>,
}

/// One environment's step: its transition, the next normalised observation, and the episode it
/// finished, if any.
type SlotStep = (Transition, [f32; OBS_DIM], Option<FinishedEpisode>);

impl VecEnv {
    pub fn new(
        setup: Arc<Setup>,
        reward: RewardConfig,
        num_envs: usize,
        base_seed: u64,
    ) -> Result<Self> {
        let scales = ObsScales::for_setup(&setup);
        let mut slots: Vec<Slot> = (0..num_envs)
            .map(|_| Slot {
                env: MatchTimingEnv::new(setup.clone(), reward),
                episode: 0,
                seed: 0,
                ret: 0.0,
                shaped: 0.0,
            })
            .collect();
        for (i, s) in slots.iter_mut().enumerate() {
            s.seed = episode_seed(SeedPurpose::Training, base_seed, i as u64);
            s.env.reset(s.seed)?;
        }
        Ok(VecEnv {
            slots,
            base_seed,
            scales,
        })
    }

    /// Episodes finished by each environment so far (what a resume needs).
    pub fn episode_indices(&self) -> Vec<u64> {
        self.slots.iter().map(|s| s.episode).collect()
    }

    /// Restarts every environment at the start of its `episodes[i]`-th episode.
    pub fn resume_at(&mut self, episodes: &[u64]) -> Result<()> {
        anyhow::ensure!(
            episodes.len() == self.slots.len(),
            "resume state has {} environments, the run {}",
            episodes.len(),
            self.slots.len()
        );
        let n = self.slots.len() as u64;
        for (i, (slot, &e)) in self.slots.iter_mut().zip(episodes).enumerate() {
            slot.episode = e;
            slot.seed = episode_seed(SeedPurpose::Training, self.base_seed, e * n + i as u64);
            slot.ret = 0.0;
            slot.shaped = 0.0;
            slot.env.reset(slot.seed)?;
        }
        Ok(())
    }

    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Replaces the observation scales (e.g. to hide T_t).
    pub fn with_scales(mut self, scales: ObsScales) -> Self {
        self.scales = scales;
        self
    }

    pub fn scales(&self) -> &ObsScales {
        &self.scales
    }

    /// Current normalised observations.
    pub fn observations(&self) -> Vec<[f32; OBS_DIM]> {
        self.slots
            .iter()
            .map(|s| normalise(s.env.observation(), &self.scales))
            .collect()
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
                    slot.seed = episode_seed(
                        SeedPurpose::Training,
                        base,
                        slot.episode * n as u64 + i as u64,
                    );
                    slot.ret = 0.0;
                    slot.shaped = 0.0;
                    slot.env.reset(slot.seed)?;
                }
                Ok((tr, normalise(slot.env.observation(), &scales), finished))
            })
            .collect();
        let mut out = VecStep {
            obs: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            dones: Vec::with_capacity(n),
            finished: Vec::new(),
        };
        for r in results {
            let (tr, obs, fin) = r?;
            out.obs.push(obs);
            out.rewards.push(tr.shaped_reward);
            out.dones.push(tr.done);
            out.finished.extend(fin);
        }
        Ok(out)
    }
}
