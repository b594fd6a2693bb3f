//! Running policies on episodes: the engine behind `simulate` and `tune-rule`.
//!
//! Episode `i` of a run with base seed `s` uses the episode of [`episode_seed`]`(purpose, s, i)`
//! (see [`crate::sim::scenario`]); every policy of a comparison runs on that same episode (common random
//! numbers), after the same warm-up. Episodes run
//! in parallel (rayon) and are collected in index order, so results do not depend on thread count.

use crate::policy::{PolicySpec, RuleThresholds, TimingPolicy};
use crate::sim::demand::Scenario;
use crate::sim::metrics::Yardstick;
use crate::sim::metrics::{EpisodeMetrics, Summary};
use crate::sim::scenario::{episode_seed, PairingRow, SeedPurpose, Setup};
use anyhow::Result;
use rayon::prelude::*;
use serde::Serialize;

/// Called with the number of episodes just finished (the CLI advances a progress bar with it).
pub type Progress<'a> = &'a (dyn Fn(u64) + Sync);

/// Runs one policy over one whole episode (warm-up, window, and drain when the scenario drains).
pub fn run_episode(
    setup: &Setup,
    scenario: Scenario,
    seed: u64,
    policy: &mut dyn TimingPolicy,
) -> Result<EpisodeMetrics> {
    policy.reset(seed);
    let mut world = setup.warmed_up_world(scenario)?;
    let preview = policy.wants_preview();
    while !world.is_done() {
        world.step_previewed(preview, |obs| policy.decide(obs))?;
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
    progress: Option<Progress<'_>>,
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
                p(1);
            }
            out
        })
        .collect::<Result<_>>()?;
    Ok(policies
        .iter()
        .enumerate()
        .map(|(k, spec)| {
            let eps: Vec<EpisodeMetrics> = per_episode.iter().map(|e| e[k].clone()).collect();
            PolicyResult {
                policy: spec.name(),
                summary: Summary::of(&eps),
                episodes: eps,
            }
        })
        .collect())
}

/// The default grid of `tune-rule`: matchable-pair counts and maximum intervals. Intervals start
/// at 1 s (`rule:n,1` is first-dispatch), so a scenario where matching every tick is best (pooling
/// on `day`) gets a rule at least as good as first-dispatch on the tuning episodes.
pub const RULE_GRID_MIN_PAIRS: [u32; 12] = [1, 2, 4, 8, 16, 24, 32, 48, 64, 96, 128, 192];
pub const RULE_GRID_MAX_INTERVAL_S: [u32; 12] = [1, 2, 3, 5, 10, 15, 20, 25, 30, 40, 60, 90];

/// Grid search of the rule-based policy on training episodes, ranked by the mean of `yardstick`.
pub fn tune_rule(
    setup: &Setup,
    min_pairs: &[u32],
    max_interval_s: &[u32],
    episodes: u64,
    base_seed: u64,
    yardstick: Yardstick,
    progress: Option<Progress<'_>>,
) -> Result<Vec<(RuleThresholds, Summary)>> {
    let specs: Vec<PolicySpec> = min_pairs
        .iter()
        .flat_map(|&n| {
            max_interval_s.iter().map(move |&k| {
                PolicySpec::Rule(RuleThresholds {
                    min_pairs: n,
                    max_interval_s: k,
                })
            })
        })
        .collect();
    let results = compare(
        setup,
        &specs,
        episodes,
        SeedPurpose::Training,
        base_seed,
        progress,
    )?;
    let mut ranked: Vec<(RuleThresholds, Summary)> = specs
        .iter()
        .zip(results)
        .map(|(s, r)| match s {
            PolicySpec::Rule(t) => (*t, r.summary),
            _ => unreachable!("grid holds rule policies only"),
        })
        .collect();
    ranked.sort_by(|a, b| {
        yardstick
            .of_summary(&a.1)
            .mean
            .total_cmp(&yardstick.of_summary(&b.1).mean)
    });
    Ok(ranked)
}

/// The default min_ddr values `tune-pairing` sweeps.
pub const PAIRING_GRID_MIN_DDR: [f64; 8] = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];

/// Sweeps the pooling threshold on training episodes: for every `min_ddr`, every timing policy of
/// `policies` on the same episodes; rows in `min_ddr` order, and the index of the best row.
pub fn tune_pairing(
    setup: &Setup,
    min_ddrs: &[f64],
    policies: &[PolicySpec],
    episodes: u64,
    base_seed: u64,
    yardstick: Yardstick,
    progress: Option<Progress<'_>>,
) -> Result<(Vec<PairingRow>, usize)> {
    anyhow::ensure!(
        !min_ddrs.is_empty() && !policies.is_empty(),
        "the sweep needs thresholds and policies"
    );
    let mut rows = Vec::new();
    for &min_ddr in min_ddrs {
        anyhow::ensure!(
            (0.0..=1.0).contains(&min_ddr),
            "min_ddr {min_ddr} is not within [0, 1]"
        );
        let mut world = setup.world;
        world.params.min_ddr = min_ddr;
        let s = setup.with_world(world);
        let results = compare(
            &s,
            policies,
            episodes,
            SeedPurpose::Training,
            base_seed,
            progress,
        )?;
        let mean =
            |r: &PolicyResult| crate::sim::metrics::MeanCi::of(r.per_episode(|e| yardstick.of(e)));
        let best = results
            .iter()
            .min_by(|a, b| mean(a).mean.total_cmp(&mean(b).mean))
            .expect("policies are not empty");
        let (pooled, served) = best
            .episodes
            .iter()
            .fold((0u64, 0u64), |acc, e| (acc.0 + e.pooled, acc.1 + e.served));
        rows.push(PairingRow {
            min_ddr,
            best_policy: best.policy.clone(),
            headline: mean(best),
            pooled_share: if served == 0 {
                0.0
            } else {
                pooled as f64 / served as f64
            },
        });
    }
    let best = (0..rows.len())
        .min_by(|&a, &b| rows[a].headline.mean.total_cmp(&rows[b].headline.mean))
        .expect("rows are not empty");
    Ok((rows, best))
}
