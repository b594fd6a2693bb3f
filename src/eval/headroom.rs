//! How much adaptive timing *could* gain on a scenario: yardsticks that no deployable policy can
//! beat, measured on the same episodes as the policies they judge (`ridematch headroom`).
//!
//! * **Best fixed interval**: the fixed interval of the grid with the lowest mean headline metric
//!   over the episodes. It is chosen on the very episodes it is reported on, which can only favour
//!   it, so the headroom below is, if anything, understated.
//! * **Hindsight fixed interval**: for every episode separately, the best interval of the grid on
//!   that episode. It knows which conditions the episode will have — a policy that only adapts to
//!   the conditions (time of day, supply level) can at best reach it.
//! * **Lookahead** (clairvoyant, [`lookahead_episode`]): at every tick of the scored window and the
//!   drain it clones the world — same future demand — and rolls out "match now" and "wait", each
//!   followed for `horizon_s` seconds by every base policy in turn; an action's cost is that of its
//!   best continuation, and the cheaper action is taken (a rollout policy over several base
//!   heuristics: at least as good as the best of them, up to the horizon). The cost of a
//!   rollout is the growth of the headline numerator (matching, pickup and detour waiting of
//!   scored requests, cancellations with their penalty) plus the pickup and detour cost of the batch
//!   that would clear the pool at the rollout's end (so that postponing a match past the horizon
//!   is not free). It is a yardstick, not a deployable policy.
//!
//! The fraction of the headroom a policy captures is (best fixed − policy) / (best fixed − lookahead).

use crate::eval::experiment::{compare, PolicyResult, Progress};
use crate::policy::{PolicySpec, TimingPolicy};
use crate::sim::metrics::Yardstick;
use crate::sim::metrics::{EpisodeMetrics, MeanCi, Summary};
use crate::sim::scenario::{episode_seed, SeedPurpose, Setup};
use crate::sim::world::World;
use anyhow::Result;
use rayon::prelude::*;
use serde::Serialize;

/// The default grid of fixed intervals, seconds (1 = first-dispatch).
pub const DEFAULT_GRID: [u32; 10] = [1, 5, 10, 15, 20, 30, 40, 60, 90, 120];

/// Settings of the lookahead reference.
#[derive(Debug, Clone)]
pub struct Lookahead {
    /// Seconds each rollout looks ahead.
    pub horizon_s: u32,
    /// The policies that decide inside the rollouts after their first action.
    pub bases: Vec<PolicySpec>,
}

/// The headline numerator of the world so far: Σ over scored requests of their waiting, a
/// cancellation charged its penalty, a waiting request its wait so far.
fn numerator(world: &World) -> f64 {
    let m = world.metrics();
    m.total_waiting_s() + m.unserved_wait_s + m.cancelled as f64 * m.cancel_penalty_s
}

/// Cost of taking `do_match` now in `world` (positioned after `begin_tick`), then following
/// `base` for the rest of the horizon.
fn rollout_cost(
    world: &World,
    do_match: bool,
    horizon_s: u32,
    base: &mut dyn TimingPolicy,
) -> Result<f64> {
    let mut w = world.clone();
    w.act(do_match)?;
    w.end_tick();
    for _ in 1..horizon_s {
        if w.is_done() {
            break;
        }
        let preview = base.wants_preview();
        w.step_previewed(preview, |obs| base.decide(obs))?;
    }
    let leftover = if w.is_done() {
        0.0
    } else {
        let _ = w.begin_tick();
        let b = w.hypothetical_batch()?;
        b.f_pick_s + b.f_detour_s
    };
    Ok(numerator(&w) + leftover)
}

/// Runs one episode of `setup` under the clairvoyant lookahead; returns its metrics.
pub fn lookahead_episode(setup: &Setup, seed: u64, la: &Lookahead) -> Result<EpisodeMetrics> {
    lookahead_run(setup.warmed_up_world(setup.scenario(seed))?, seed, la)
}

/// Runs `world` (e.g. warmed up, or hand-built) to its end under the clairvoyant lookahead.
pub fn lookahead_run(mut world: World, seed: u64, la: &Lookahead) -> Result<EpisodeMetrics> {
    let mut bases: Vec<Box<dyn TimingPolicy>> = la.bases.iter().map(|b| b.build()).collect();
    for b in &mut bases {
        b.reset(seed);
    }
    let mut best_of = |world: &World, do_match: bool| -> Result<f64> {
        let mut best = f64::INFINITY;
        for b in &mut bases {
            best = best.min(rollout_cost(world, do_match, la.horizon_s, b.as_mut())?);
        }
        Ok(best)
    };
    while !world.is_done() {
        let obs = world.begin_tick();
        // With nothing to match, matching changes nothing but the clock of the base policy.
        let do_match = if obs.unmatched == 0 || obs.idle_drivers == 0 {
            false
        } else {
            // Solved once here, so every clone (and the real match, if chosen) reuses the batch.
            world.hypothetical_batch()?;
            best_of(&world, true)? < best_of(&world, false)?
        };
        world.act(do_match)?;
        world.end_tick();
    }
    Ok(world.metrics())
}

/// One row of the headroom table.
#[derive(Debug, Clone, Serialize)]
pub struct HeadroomRow {
    pub policy: String,
    pub summary: Summary,
    /// Paired difference to the best fixed interval on the same episodes (headline metric).
    pub vs_best_fixed: MeanCi,
    /// (best fixed − policy) / (best fixed − lookahead), on the lookahead's episodes.
    pub headroom_captured: Option<f64>,
    #[serde(skip)]
    pub episodes: Vec<EpisodeMetrics>,
}

/// Everything `ridematch headroom` reports.
#[derive(Debug, Clone, Serialize)]
pub struct HeadroomReport {
    pub yardstick: String,
    pub episodes: u64,
    pub lookahead_episodes: u64,
    pub grid: Vec<u32>,
    /// Mean headline metric of every grid interval over all episodes.
    pub grid_means: Vec<(u32, f64)>,
    pub best_fixed: u32,
    /// How often each interval was the hindsight choice.
    pub hindsight_choices: Vec<(u32, u64)>,
    pub lookahead_horizon_s: u32,
    pub lookahead_bases: String,
    /// Best fixed, hindsight fixed, lookahead, then the other policies, all on the lookahead's
    /// episodes (the first `lookahead_episodes`).
    pub rows: Vec<HeadroomRow>,
    /// Best fixed and hindsight fixed on all `episodes`.
    pub all_episode_rows: Vec<HeadroomRow>,
}

fn spec_of(k: u32) -> PolicySpec {
    if k == 1 {
        PolicySpec::FirstDispatch
    } else {
        PolicySpec::Fixed(k)
    }
}

fn row(
    policy: String,
    eps: Vec<EpisodeMetrics>,
    best: &[f64],
    yardstick: Yardstick,
) -> HeadroomRow {
    let mine: Vec<f64> = eps.iter().map(|e| yardstick.of(e)).collect();
    HeadroomRow {
        policy,
        summary: Summary::of(&eps),
        vs_best_fixed: MeanCi::paired_difference(&mine, &best[..mine.len()]),
        headroom_captured: None,
        episodes: eps,
    }
}

/// Best fixed and hindsight fixed over `episodes`, the lookahead (bases: `bases`, or when empty
/// first-dispatch, the best fixed interval k and fixed:2k) over the first `lookahead_episodes`, and `policies` on those.
#[allow(clippy::too_many_arguments)]
pub fn headroom(
    setup: &Setup,
    grid: &[u32],
    episodes: u64,
    lookahead_episodes: u64,
    horizon_s: u32,
    bases: Vec<PolicySpec>,
    policies: &[PolicySpec],
    purpose: SeedPurpose,
    base_seed: u64,
    progress: Option<(Progress<'_>, Progress<'_>)>,
) -> Result<HeadroomReport> {
    anyhow::ensure!(!grid.is_empty(), "the grid of fixed intervals is empty");
    anyhow::ensure!(horizon_s > 0, "the lookahead horizon must be at least 1 s");
    let lookahead_episodes = lookahead_episodes.min(episodes);
    let yardstick = Yardstick::for_drain(setup.spec.drain);
    let specs: Vec<PolicySpec> = grid.iter().map(|&k| spec_of(k)).collect();
    let grid_results: Vec<PolicyResult> = compare(
        setup,
        &specs,
        episodes,
        purpose,
        base_seed,
        progress.map(|p| p.0),
    )?;
    let per_k: Vec<Vec<f64>> = grid_results
        .iter()
        .map(|r| r.per_episode(|e| yardstick.of(e)))
        .collect();
    let means: Vec<f64> = per_k
        .iter()
        .map(|v| MeanCi::of(v.iter().copied()).mean)
        .collect();
    let best_k = (0..grid.len())
        .min_by(|&a, &b| means[a].total_cmp(&means[b]))
        .expect("grid is not empty");
    let best = per_k[best_k].clone();
    // Hindsight: per episode, the interval with the lowest headline value.
    let mut choices = vec![0u64; grid.len()];
    let hindsight_eps: Vec<EpisodeMetrics> = (0..episodes as usize)
        .map(|i| {
            let k = (0..grid.len())
                .min_by(|&a, &b| per_k[a][i].total_cmp(&per_k[b][i]))
                .expect("grid is not empty");
            choices[k] += 1;
            grid_results[k].episodes[i].clone()
        })
        .collect();
    let best_name = grid_results[best_k].policy.clone();
    let all_episode_rows = vec![
        row(
            format!("best fixed ({best_name})"),
            grid_results[best_k].episodes.clone(),
            &best,
            yardstick,
        ),
        row(
            "hindsight fixed (per episode)".into(),
            hindsight_eps.clone(),
            &best,
            yardstick,
        ),
    ];

    let bases = if bases.is_empty() {
        let k = grid[best_k];
        let mut v = vec![PolicySpec::FirstDispatch];
        if k > 1 {
            v.push(PolicySpec::Fixed(k));
        }
        v.push(PolicySpec::Fixed(2 * k));
        v
    } else {
        bases
    };
    let base_names = bases
        .iter()
        .map(|b| b.name())
        .collect::<Vec<_>>()
        .join(", ");
    let la = Lookahead { horizon_s, bases };
    let n = lookahead_episodes as usize;
    let look_eps: Vec<EpisodeMetrics> = (0..lookahead_episodes)
        .into_par_iter()
        .map(|i| {
            let out = lookahead_episode(setup, episode_seed(purpose, base_seed, i), &la);
            if let Some(p) = progress {
                (p.1)(1);
            }
            out
        })
        .collect::<Result<_>>()?;
    let others = compare(
        setup,
        policies,
        lookahead_episodes,
        purpose,
        base_seed,
        None,
    )?;
    let mut rows = vec![
        row(
            format!("best fixed ({best_name})"),
            grid_results[best_k].episodes[..n].to_vec(),
            &best,
            yardstick,
        ),
        row(
            "hindsight fixed (per episode)".into(),
            hindsight_eps[..n].to_vec(),
            &best,
            yardstick,
        ),
        row(
            format!("lookahead (H = {horizon_s} s; {base_names})"),
            look_eps,
            &best,
            yardstick,
        ),
    ];
    rows.extend(
        others
            .into_iter()
            .map(|r| row(r.policy, r.episodes, &best, yardstick)),
    );
    let mean = |r: &HeadroomRow| MeanCi::of(r.episodes.iter().map(|e| yardstick.of(e))).mean;
    let (b, l) = (mean(&rows[0]), mean(&rows[2]));
    for r in rows.iter_mut().skip(1) {
        let m = mean(r);
        r.headroom_captured = (b - l > 0.0).then(|| (b - m) / (b - l));
    }
    Ok(HeadroomReport {
        yardstick: yardstick.label().into(),
        episodes,
        lookahead_episodes,
        grid: grid.to_vec(),
        grid_means: grid.iter().copied().zip(means).collect(),
        best_fixed: grid[best_k],
        hindsight_choices: grid.iter().copied().zip(choices).collect(),
        lookahead_horizon_s: horizon_s,
        lookahead_bases: base_names,
        rows,
        all_episode_rows,
    })
}

impl HeadroomReport {
    /// The report as text tables.
    pub fn to_text(&self, yardstick: Yardstick) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Fixed intervals, mean {} over {} episodes:",
            self.yardstick, self.episodes
        );
        for (k, m) in &self.grid_means {
            let chosen = self
                .hindsight_choices
                .iter()
                .find(|c| c.0 == *k)
                .map_or(0, |c| c.1);
            let _ = writeln!(
                s,
                "  {:>10} {:>10.3} s{}   hindsight choice in {chosen} episodes",
                spec_of(*k).name(),
                m,
                if *k == self.best_fixed { " *" } else { "  " }
            );
        }
        let table = |s: &mut String, rows: &[HeadroomRow], n: u64| {
            let w = rows
                .iter()
                .map(|r| r.policy.chars().count())
                .max()
                .unwrap_or(0)
                .max(20);
            let _ = writeln!(
                s,
                "\n{:<w$} {:>20} {:>22} {:>9} {:>10} {:>10} {:>10} {:>12}   ({n} episodes)",
                "Policy",
                "Headline (s)",
                "Δ vs best fixed",
                "Served",
                "Cancelled",
                "Unresolved",
                "Decisions",
                "Captured"
            );
            for r in rows {
                let h = MeanCi::of(r.episodes.iter().map(|e| yardstick.of(e)));
                let _ = writeln!(
                    s,
                    "{:<w$} {:>20} {:>22} {:>9.1} {:>10.1} {:>10.1} {:>10.1} {:>12}",
                    r.policy,
                    h.display(),
                    if r.policy.starts_with("best fixed") {
                        "-".to_string()
                    } else {
                        r.vs_best_fixed.display()
                    },
                    r.summary.served.mean,
                    r.summary.cancelled.mean,
                    r.summary.still_waiting.mean,
                    r.summary.decisions.mean,
                    r.headroom_captured
                        .map_or("-".to_string(), |f| format!("{:.0} %", f * 100.0))
                );
            }
        };
        table(&mut s, &self.all_episode_rows, self.episodes);
        if self.lookahead_episodes > 0 {
            table(&mut s, &self.rows, self.lookahead_episodes);
        }
        let _ = writeln!(
            s,
            "(headline = {}; mean ± 95% CI; Δ = paired per-episode difference to the best fixed interval;\n Captured = (best fixed − policy) / (best fixed − lookahead))",
            self.yardstick
        );
        s
    }
}
