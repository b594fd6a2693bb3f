//! The match-timing MDP (paper §3) over the world, with potential-based reward shaping.
//!
//! * **State / observation** s_t = [T_t, ΔT_t, N_p, W̄_p, W_max, N_d], taken after the tick's
//!   arrivals and expiries ([`crate::policy::features::Features::Paper`]); [`crate::policy::features::Features::Extended`] adds what a dispatcher
//!   also sees (time of day, recent arrivals, idle-driver trend, time since the last dispatch, and
//!   the quality of the batch a match now would make). The network sees it normalised ([`crate::policy::features::normalise`]).
//! * **Action** a_t ∈ {0 skip, 1 match}.
//! * **Reward** ([`RewardTarget`]). The paper's: R^H = −(φ·R_m + R_w), R^P = −(φ·R_m + τ·R_d + R_w)
//!   with R_m = Δt·N_unmatched after the action, R_w = f_pick and R_d = f_detour of the batch when
//!   a_t = 1 (else 0), over every request in the world. Hailing batches have f_detour = 0, so one
//!   formula serves both modes. The scored target counts the same terms for the *scored* requests
//!   only (pickup per rider) and charges each scored cancellation the scenario's penalty, so that
//!   with φ = τ = 1 the undiscounted return is exactly −(the headline numerator): −Σ over scored
//!   requests of their drained wait ([`crate::sim::metrics::EpisodeMetrics::avg_wait_drained_s`] ×
//!   requests). The policy decides through the drain, so leaving work at the horizon is charged.
//! * Optional **terminal cost** (not in the paper, see [`RewardConfig::terminal_cost`]).
//! * **PBRS** Φ(s) = −(f_pick(s) + f_detour(s)) of the batch a match at s *would* produce
//!   (Φ^h = −f_pick in hailing), and R' = R + Φ(s_{t+1}) − Φ(s_t) for t ≠ T−1,
//!   R' = R − Φ(s_{T−1}) + Φ(s_0) at t = T−1: the shaping terms telescope to zero over the
//!   episode, so Σ R' = Σ R for every policy (checked by `tests/rl_env.rs`).
//!
//! A match at s_t uses exactly the batch Φ(s_t) was computed from (the world caches it), so PBRS
//! costs one extra batch per *skipped* tick only; the extended observation's preview is that
//! same batch.

use crate::policy::Observation;
use crate::sim::scenario::Setup;
use crate::sim::world::World;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

choices! {
    /// What the reward accounts for (see the module docs).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum RewardTarget {
        /// The paper's R^H / R^P over every request in the world, f_pick per the world's pickup cost.
        Paper = "paper",
        /// The headline metric: scored requests only, pickup per rider, cancellations charged the
        /// scenario's penalty. Σ R = −(headline numerator) when φ = τ = 1.
        Scored = "scored",
    }
    default = Paper;
}

impl RewardTarget {
    /// The target that matches a scenario's yardstick: scored when it drains, else the paper's.
    pub fn for_drain(drain: bool) -> Self {
        if drain {
            RewardTarget::Scored
        } else {
            RewardTarget::Paper
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            RewardTarget::Paper => "paper",
            RewardTarget::Scored => "scored",
        }
    }
}

/// Reward and shaping settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RewardConfig {
    /// φ: weight of waiting to be matched relative to waiting for pickup (paper default 1).
    pub phi: f64,
    /// τ: weight of detour delay (pooling; paper default 1).
    pub tau: f64,
    /// Potential-based reward shaping on/off.
    pub pbrs: bool,
    /// Charge the requests still unmatched at the horizon the pickup (and detour) time a match
    /// would cost them, in the last step's reward. Off in the paper: there, leaving requests
    /// unmatched at the end saves their pickup cost, and a policy learns to stop matching early.
    /// (Unneeded with drain: the episode goes on until every scored request has ended.)
    #[serde(default)]
    pub terminal_cost: bool,
    /// Which requests and terms the reward counts. Absent in older runs = the paper's.
    #[serde(default)]
    pub target: RewardTarget,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            phi: 1.0,
            tau: 1.0,
            pbrs: true,
            terminal_cost: false,
            target: RewardTarget::Paper,
        }
    }
}

/// What one step returns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transition {
    /// Observation after the step (of the last tick when `done`).
    pub obs: Observation,
    /// The reward the learner sees: shaped when PBRS is on, else equal to `reward`.
    pub shaped_reward: f64,
    /// The natural reward R^H / R^P.
    pub reward: f64,
    pub done: bool,
}

/// One environment: episodes drawn from `setup`, one per `reset(seed)`.
pub struct MatchTimingEnv {
    setup: Arc<Setup>,
    reward: RewardConfig,
    /// Fill [`Observation::preview`] (for the extended observation).
    preview: bool,
    world: Option<World>,
    obs: Observation,
    phi_now: f64,
    phi_start: f64,
}

impl MatchTimingEnv {
    pub fn new(setup: Arc<Setup>, reward: RewardConfig) -> Self {
        MatchTimingEnv {
            setup,
            reward,
            preview: false,
            world: None,
            obs: Observation::default(),
            phi_now: 0.0,
            phi_start: 0.0,
        }
    }

    /// Fill [`Observation::preview`] in every observation (the extended observation needs it).
    pub fn with_preview(mut self, on: bool) -> Self {
        self.preview = on;
        self
    }

    pub fn setup(&self) -> &Setup {
        &self.setup
    }

    /// Starts the episode of `seed`; returns s_0.
    pub fn reset(&mut self, seed: u64) -> Result<Observation> {
        let scenario = self.setup.scenario(seed);
        self.reset_to(scenario)
    }

    /// An environment positioned at s_0 of a given scenario (e.g. hand-built, or replayed from a bag).
    pub fn with_scenario(
        setup: Arc<Setup>,
        reward: RewardConfig,
        preview: bool,
        scenario: crate::sim::demand::Scenario,
    ) -> Result<Self> {
        let mut env = Self::new(setup, reward).with_preview(preview);
        env.reset_to(scenario)?;
        Ok(env)
    }

    fn reset_to(&mut self, scenario: crate::sim::demand::Scenario) -> Result<Observation> {
        let mut world = self.setup.warmed_up_world(scenario)?;
        self.obs = self.observe(&mut world)?;
        self.phi_now = self.potential(&mut world)?;
        self.phi_start = self.phi_now;
        self.world = Some(world);
        Ok(self.obs)
    }

    /// Steps 1–3 of the next tick: s_t, with its preview when asked for.
    fn observe(&self, world: &mut World) -> Result<Observation> {
        Ok(world.begin_tick_previewed(self.preview)?)
    }

    fn potential(&self, world: &mut World) -> Result<f64> {
        if !self.reward.pbrs {
            return Ok(0.0);
        }
        let batch = world.hypothetical_batch()?;
        Ok(-(batch.f_pick_s + batch.f_detour_s))
    }

    /// Applies a_t at s_t and advances to s_{t+1}.
    pub fn step(&mut self, do_match: bool) -> Result<Transition> {
        let mut world = self
            .world
            .take()
            .ok_or_else(|| anyhow::anyhow!("step() before reset()"))?;
        let report = world.act(do_match)?;
        let r = self.reward;
        let mut reward = match r.target {
            RewardTarget::Paper => {
                -(r.phi * report.unmatched_after as f64
                    + report.f_pick_s
                    + r.tau * report.f_detour_s)
            }
            RewardTarget::Scored => {
                -(r.phi * report.scored_unmatched_after as f64
                    + report.scored_pick_s
                    + r.tau * report.scored_detour_s)
            }
        };
        world.end_tick();
        let done = world.is_done();
        if done && r.terminal_cost {
            let leftover = world.hypothetical_batch()?;
            reward -= leftover.f_pick_s + r.tau * leftover.f_detour_s;
        }
        let shaped_reward = if done {
            // t = T−1: R − Φ(s_{T−1}) + Φ(s_0).
            reward - self.phi_now + self.phi_start
        } else {
            // Cancellations happen in the next tick's expiries: they are this action's consequence.
            let cancelled_before = world.scored_cancelled();
            self.obs = self.observe(&mut world)?;
            if r.target == RewardTarget::Scored {
                let cancelled = world.scored_cancelled() - cancelled_before;
                reward -= cancelled as f64 * world.scenario().cancel_penalty_s;
            }
            let phi_next = self.potential(&mut world)?;
            let shaped = reward + phi_next - self.phi_now;
            self.phi_now = phi_next;
            shaped
        };
        self.world = Some(world);
        Ok(Transition {
            obs: self.obs,
            shaped_reward: if r.pbrs { shaped_reward } else { reward },
            reward,
            done,
        })
    }

    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// The world of the running episode (metrics, events).
    pub fn world(&self) -> Option<&World> {
        self.world.as_ref()
    }
}
