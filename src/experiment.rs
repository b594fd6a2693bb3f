//! Running policies on episodes: the engine behind `simulate` and `tune-rule`.
//!
//! Episode `i` of a run with base seed `s` uses the scenario of [`episode_seed`]`(purpose, s, i)`;
//! every policy of a comparison runs on that same scenario (common random numbers). Episodes run
//! in parallel (rayon) and are collected in index order, so results do not depend on thread count.

use crate::city::RoadNetwork;
use crate::data::CityData;
use crate::demand::{DemandModel, Scenario, ScenarioConfig};
use crate::metrics::{EpisodeMetrics, Summary};
use crate::policy::{PolicySpec, RuleThresholds, TimingPolicy};
use crate::world::{World, WorldConfig};
use anyhow::Result;
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// Which family of seeds: training, validation (choosing between trained configurations) and
/// evaluation (the reported tables) episodes never coincide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SeedPurpose {
    Evaluation,
    Training,
    Validation,
}

impl SeedPurpose {
    pub fn as_str(&self) -> &'static str {
        match self {
            SeedPurpose::Evaluation => "evaluation",
            SeedPurpose::Training => "training",
            SeedPurpose::Validation => "validation",
        }
    }
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Scenario seed of episode `index` of a run with base seed `base`.
pub fn episode_seed(purpose: SeedPurpose, base: u64, index: u64) -> u64 {
    let salt = match purpose {
        SeedPurpose::Evaluation => 0x6576_616c,
        SeedPurpose::Training => 0x7472_6169,
        SeedPurpose::Validation => 0x7661_6c69,
    };
    splitmix64(splitmix64(base ^ salt).wrapping_add(index))
}

/// The loaded city plus the scenario and world rules.
pub struct Setup {
    pub net: Arc<RoadNetwork>,
    pub demand: DemandModel,
    pub world: WorldConfig,
}

impl Setup {
    pub fn new(data: &CityData, scenario: ScenarioConfig, world: WorldConfig) -> Result<Self> {
        Ok(Setup { net: Arc::new(RoadNetwork::new(data)?), demand: DemandModel::new(data, scenario)?, world })
    }

    /// The default scenario (Wednesday 08:30, 600 s) and world rules of `mode`: the paper's setting.
    pub fn default_for(data: &CityData, mode: crate::matching::Mode) -> Result<Self> {
        Self::new(data, ScenarioConfig::default(), WorldConfig::new(crate::matching::MatchParams::new(mode)))
    }

    pub fn scenario(&self, seed: u64) -> Scenario {
        self.demand.sample(&self.net, seed)
    }

    pub fn world(&self, scenario: Scenario) -> World {
        World::new(self.net.clone(), self.world, scenario)
    }
}

/// Runs one policy over one whole scenario.
pub fn run_episode(setup: &Setup, scenario: Scenario, seed: u64, policy: &mut dyn TimingPolicy) -> Result<EpisodeMetrics> {
    policy.reset(seed);
    let mut world = setup.world(scenario);
    while !world.is_done() {
        world.step(|obs| policy.decide(obs))?;
    }
    Ok(world.metrics())
}

/// Per-policy episode metrics of a comparison.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyResult {
    pub policy: String,
    pub summary: Summary,
    #[serde(skip)]
    pub episodes: Vec<EpisodeMetrics>,
}

impl PolicyResult {
    /// One metric of every episode, in episode order (the input of paired comparisons).
    pub fn per_episode(&self, metric: impl Fn(&EpisodeMetrics) -> f64) -> Vec<f64> {
        self.episodes.iter().map(metric).collect()
    }
}

/// Runs every policy on the same `episodes` scenarios.
pub fn compare(
    setup: &Setup,
    policies: &[PolicySpec],
    episodes: u64,
    purpose: SeedPurpose,
    base_seed: u64,
    progress: Option<&ProgressBar>,
) -> Result<Vec<PolicyResult>> {
    let per_episode: Vec<Vec<EpisodeMetrics>> = (0..episodes)
        .into_par_iter()
        .map(|i| {
            let seed = episode_seed(purpose, base_seed, i);
            let scenario = setup.scenario(seed);
            let out = policies
                .iter()
                .map(|spec| run_episode(setup, scenario.clone(), seed, spec.build().as_mut()))
                .collect::<Result<Vec<_>>>();
            if let Some(p) = progress {
                p.inc(1);
            }
            out
        })
        .collect::<Result<_>>()?;
    Ok(policies
        .iter()
        .enumerate()
        .map(|(k, spec)| {
            let eps: Vec<EpisodeMetrics> = per_episode.iter().map(|e| e[k].clone()).collect();
            PolicyResult { policy: spec.name(), summary: Summary::of(&eps), episodes: eps }
        })
        .collect())
}

/// The default grid of `tune-rule`: matchable-pair counts and maximum intervals.
pub const RULE_GRID_MIN_PAIRS: [u32; 10] = [4, 8, 16, 24, 32, 48, 64, 96, 128, 192];
pub const RULE_GRID_MAX_INTERVAL_S: [u32; 10] = [5, 10, 15, 20, 25, 30, 40, 50, 60, 90];

/// Grid search of the rule-based policy on training episodes, ranked by mean average total waiting.
pub fn tune_rule(
    setup: &Setup,
    min_pairs: &[u32],
    max_interval_s: &[u32],
    episodes: u64,
    base_seed: u64,
    progress: Option<&ProgressBar>,
) -> Result<Vec<(RuleThresholds, Summary)>> {
    let specs: Vec<PolicySpec> = min_pairs
        .iter()
        .flat_map(|&n| max_interval_s.iter().map(move |&k| PolicySpec::Rule(RuleThresholds { min_pairs: n, max_interval_s: k })))
        .collect();
    let results = compare(setup, &specs, episodes, SeedPurpose::Training, base_seed, progress)?;
    let mut ranked: Vec<(RuleThresholds, Summary)> = specs
        .iter()
        .zip(results)
        .map(|(s, r)| match s {
            PolicySpec::Rule(t) => (*t, r.summary),
            _ => unreachable!("grid holds rule policies only"),
        })
        .collect();
    ranked.sort_by(|a, b| a.1.avg_total_waiting_s.mean.total_cmp(&b.1.avg_total_waiting_s.mean));
    Ok(ranked)
}
