//! `ridematch results`: regenerate `docs/RESULTS.md` and its plots from training runs.
//!
//! Reads every run directory under `--runs` (`config.json`, `episodes.csv`, `updates.csv`,
//! `checkpoints/`). Runs named `<configuration>-s<seed>` are seeds of one configuration. Per mode:
//!
//! 1. **Validation** (never the evaluation episodes): the fixed-interval grid, first-dispatch and
//!    the tuned rule, and every checkpoint of every run, on the validation episodes. A checkpoint
//!    whose greedy policy is worse than 1.5 × the best fixed interval on one of the first
//!    [`SCREEN_EPISODES`] validation episodes is rejected there (its episode is stopped as soon as
//!    its cost passes that bound: a policy that never matches would otherwise spend minutes per
//!    episode matching pools of thousands). Each run keeps its best checkpoint; the configuration
//!    with the best mean over its seeds wins, and its best seed's checkpoint is the one to ship.
//! 2. **Evaluation**: the chosen policy, the best fixed interval (chosen on validation),
//!    first-dispatch and the tuned rule on the held-out evaluation episodes, paired; the fraction
//!    of the clairvoyant lookahead's headroom captured, against `docs/headroom/<scenario>-<mode>.json`
//!    (same episodes: its first `lookahead_episodes` evaluation episodes).
//! 3. **Seeds and ablation**: every run's chosen checkpoint on the first `--spread-episodes`
//!    evaluation episodes, paired with the best fixed interval there; spread across seeds per
//!    configuration; learning speed (validation metric at each checkpoint) with PBRS on and off.
//!
//! Every number is the scenario's headline ([`Yardstick::for_drain`]). Nothing is typed by hand.

use crate::data::CityData;
use crate::eval::experiment::{compare, PolicyResult};
use crate::eval::report::paper_table;
use crate::matching::Mode;
use crate::policy::features::Features;
use crate::policy::{PolicySpec, TimingPolicy};
use crate::rl::env::RewardConfig;
use crate::sim::demand::ScenarioConfig;
use crate::sim::metrics::Yardstick;
use crate::sim::metrics::{EpisodeMetrics, MeanCi};
use crate::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use crate::sim::world::WorldConfig;
use anyhow::{ensure, Context, Result};
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Validation episodes every checkpoint runs on first ("screening"): it must stay within
/// `screen_factor` (default [`SCREEN_FACTOR`]) × the best fixed interval on each, and the run's
/// best `validate_top` by their mean are then validated on all validation episodes.
pub const SCREEN_EPISODES: u64 = 20;
/// See [`SCREEN_EPISODES`].
pub const SCREEN_FACTOR: f64 = 1.5;

/// One training run as found on disk.
#[derive(Debug, Clone)]
pub struct Run {
    pub name: String,
    /// The name without its `-s<seed>` suffix: runs that differ only in the seed share it.
    pub config: String,
    pub dir: PathBuf,
    pub mode: Mode,
    pub pbrs: bool,
    pub features: Features,
    pub seed: u64,
    pub total_timesteps: u64,
    pub reward_scale: f64,
    pub norm_reward: bool,
    /// (global step, episode seed, headline metric of the episode) of every logged training
    /// episode, in order (runs logged before the drained column: their average total waiting per
    /// served passenger). Runs of the same `--seed` train on the same episode seeds.
    pub curve: Vec<(u64, u64, f64)>,
    /// The reward the run was trained on.
    pub reward: RewardConfig,
    /// `checkpoints/*.safetensors`, by training progress (the final one last).
    pub checkpoints: Vec<PathBuf>,
    /// The scenario the run trained on (runs written before scenario files: their one fixed episode configuration).
    pub scenario: ScenarioSpec,
    pub world: WorldConfig,
    /// Mean SPS of the run (last logged update) and the explained variance averaged over its
    /// last 100 updates.
    pub sps: Option<f64>,
    pub explained_variance: Option<f64>,
}

pub fn load_runs(root: &Path) -> Result<Vec<Run>> {
    let mut runs = Vec::new();
    let mut entries: Vec<_> = std::fs::read_dir(root)
        .with_context(|| format!("cannot read {}", root.display()))?
        .flatten()
        .collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let dir = e.path();
        let config = dir.join("config.json");
        if !config.exists() {
            continue;
        }
        let c: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config)?)
            .with_context(|| format!("{}", config.display()))?;
        let world: WorldConfig =
            serde_json::from_value(c["world"].clone()).context("config.json: world")?;
        let scenario: ScenarioSpec = match c.get("scenario_spec") {
            Some(spec) => {
                serde_json::from_value(spec.clone()).context("config.json: scenario_spec")?
            }
            None => ScenarioSpec::fixed(
                &serde_json::from_value::<ScenarioConfig>(c["scenario"].clone())
                    .context("config.json: scenario")?,
                &world,
            ),
        };
        let reward: RewardConfig = serde_json::from_value(c["train"]["reward"].clone())
            .context("config.json: train.reward")?;
        let features: Features =
            serde_json::from_value(c["train"]["features"].clone()).unwrap_or_default();
        let mut curve = Vec::new();
        let episodes = dir.join("episodes.csv");
        let mut reader = csv::Reader::from_path(&episodes)
            .with_context(|| format!("cannot read {}", episodes.display()))?;
        let headers = reader.headers()?.clone();
        let col = |name: &str| headers.iter().position(|h| h == name);
        let metric = col("avg_wait_drained_s")
            .or_else(|| col("avg_total_waiting_s"))
            .with_context(|| format!("{}: no metric column", episodes.display()))?;
        let step = col("global_step").context("episodes.csv: no global_step")?;
        let seed_col = col("seed").context("episodes.csv: no seed")?;
        for rec in reader.records() {
            let rec = rec?;
            curve.push((
                rec[step].parse()?,
                rec[seed_col].parse()?,
                rec[metric].parse()?,
            ));
        }
        let updates = std::fs::read_to_string(dir.join("updates.csv")).unwrap_or_default();
        let rows: Vec<Vec<&str>> = updates
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        let sps = rows
            .last()
            .and_then(|r| r.get(2))
            .and_then(|v| v.parse().ok());
        let ev: Vec<f64> = rows
            .iter()
            .rev()
            .take(100)
            .filter_map(|r| r.get(10).and_then(|v| v.parse::<f64>().ok()))
            .filter(|v| v.is_finite())
            .collect();
        let explained_variance = (!ev.is_empty()).then(|| ev.iter().sum::<f64>() / ev.len() as f64);
        let mut checkpoints: Vec<PathBuf> = std::fs::read_dir(dir.join("checkpoints"))
            .map(|d| {
                d.flatten()
                    .map(|e| e.path())
                    .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                    .collect()
            })
            .unwrap_or_default();
        // episode_00050 < … < episode_04800 < final.
        checkpoints.sort_by_key(|p| {
            let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned());
            (stem.as_deref() == Some("final"), stem)
        });
        let name = e.file_name().to_string_lossy().into_owned();
        let seed = c["ppo"]["seed"].as_u64().unwrap_or(0);
        let config = match name.rsplit_once("-s") {
            Some((c, s)) if s.parse::<u64>().is_ok() => c.to_string(),
            _ => name.clone(),
        };
        runs.push(Run {
            name,
            config,
            mode: world.params.mode,
            pbrs: reward.pbrs,
            features,
            reward,
            seed,
            total_timesteps: c["ppo"]["total_timesteps"].as_u64().unwrap_or(0),
            reward_scale: c["ppo"]["reward_scale"].as_f64().unwrap_or(1.0),
            norm_reward: c["ppo"]["norm_reward"].as_bool().unwrap_or(false),
            curve,
            checkpoints,
            scenario,
            world,
            sps,
            explained_variance,
            dir,
        });
    }
    Ok(runs)
}

/// Moving mean over `window` points.
fn moving_mean(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut sum = 0.0;
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= points[i - window].1;
        }
        let n = (i + 1).min(window) as f64;
        out.push((x, sum / n));
    }
    out
}

/// Every [`CURVE_SUBSAMPLE`]-th training episode (by seed) is paired with the reference policy
/// in the training plot.
pub const CURVE_SUBSAMPLE: u64 = 4;

/// The reference policy's headline on the training episodes the plot pairs with (seeds divisible
/// by [`CURVE_SUBSAMPLE`]): conditions vary far more between episodes than policies differ, so a
/// raw training curve shows the weather, a paired one the learning.
fn reference_on_training_episodes(
    setup: &Setup,
    runs: &[&Run],
    reference: &PolicySpec,
    yardstick: Yardstick,
) -> Result<std::collections::HashMap<u64, f64>> {
    let mut seeds: Vec<u64> = runs
        .iter()
        .flat_map(|r| r.curve.iter().map(|c| c.1))
        .filter(|s| s.is_multiple_of(CURVE_SUBSAMPLE))
        .collect();
    seeds.sort_unstable();
    seeds.dedup();
    seeds
        .par_iter()
        .map(|&seed| {
            let mut p = reference.build();
            let m = crate::eval::experiment::run_episode(
                setup,
                setup.scenario(seed),
                seed,
                p.as_mut(),
            )?;
            Ok((seed, yardstick.of(&m)))
        })
        .collect()
}

/// One run's curve on the training plot: per training episode, the run's (sampled) policy minus
/// the reference policy on the same episode, moving mean over 50 such pairs.
#[derive(Debug, Clone)]
pub struct TrainingCurve {
    pub label: String,
    /// Index of the run's configuration (one colour each).
    pub config_index: usize,
    /// Rank of the run's seed within its configuration (one line style each).
    pub seed_rank: usize,
    /// (environment steps, Δ seconds)
    pub points: Vec<(f64, f64)>,
}

/// What the training plot of one mode shows; drawn by a [`PlotTraining`] the caller supplies (the
/// library computes, the CLI draws).
#[derive(Debug, Clone)]
pub struct TrainingPlot {
    pub title: String,
    pub y_label: String,
    pub reference_name: String,
    pub curves: Vec<TrainingCurve>,
}

/// Draws a [`TrainingPlot`] into a file (SVG).
pub type PlotTraining<'a> = &'a (dyn Fn(&TrainingPlot, &Path) -> Result<()> + Sync);

/// The training curves of one mode, paired with `reference` on the same training episodes.
pub fn training_plot(
    runs: &[&Run],
    mode: Mode,
    yardstick: Yardstick,
    reference_name: &str,
    reference: &std::collections::HashMap<u64, f64>,
) -> Result<TrainingPlot> {
    let configs = unique(runs.iter().map(|r| r.config.as_str()));
    let curves: Vec<TrainingCurve> = runs
        .iter()
        .map(|r| {
            let paired: Vec<(f64, f64)> = r
                .curve
                .iter()
                .filter_map(|&(step, seed, v)| reference.get(&seed).map(|b| (step as f64, v - b)))
                .filter(|p| p.1.is_finite())
                .collect();
            TrainingCurve {
                label: format!(
                    "{} (PBRS {}, {} observation)",
                    r.name,
                    if r.pbrs { "on" } else { "off" },
                    r.features.as_str()
                ),
                config_index: configs.iter().position(|c| *c == r.config).unwrap_or(0),
                seed_rank: runs
                    .iter()
                    .filter(|o| o.config == r.config && o.seed < r.seed)
                    .count(),
                points: moving_mean(&paired, 50)
                    .into_iter()
                    .filter(|p| p.1.is_finite())
                    .collect(),
            }
        })
        .collect();
    ensure!(
        curves.iter().any(|c| !c.points.is_empty()),
        "no paired training episodes to plot for {}",
        mode.as_str()
    );
    Ok(TrainingPlot {
        title: format!(
            "Training, ride-{}: policy − {reference_name} on the same training episode (moving mean over 50)",
            mode.as_str(),
        ),
        y_label: format!("Δ {} (s; < 0 = better)", yardstick.label()),
        reference_name: reference_name.to_string(),
        curves,
    })
}

/// Baselines compared in the paper's tables (the paper's intervals, first-dispatch, the tuned rule).
pub fn baselines(mode: Mode) -> Vec<String> {
    let fixed: &[u32] = match mode {
        Mode::Hailing => &[5, 15, 30, 60],
        Mode::Pooling => &[10, 20, 40, 80],
    };
    let mut v = vec!["first-dispatch".to_string()];
    v.extend(fixed.iter().map(|k| format!("fixed:{k}")));
    v.push("rule".into());
    v
}

/// What `ridematch results` evaluates, and where.
#[derive(Debug, Clone)]
pub struct ResultsConfig {
    pub runs_dir: PathBuf,
    pub data_dir: PathBuf,
    pub out: PathBuf,
    /// Held-out evaluation episodes of the headline table.
    pub eval_episodes: u64,
    /// Base seed of the evaluation and validation episodes.
    pub seed: u64,
    /// Validation episodes per checkpoint.
    pub validation_episodes: u64,
    /// Evaluation episodes for the per-run (seed spread, ablation) table.
    pub spread_episodes: u64,
    /// A checkpoint worse than this × the best fixed interval on one screening episode is
    /// rejected ([`SCREEN_EPISODES`]).
    pub screen_factor: f64,
    /// Checkpoints per run validated on all validation episodes (the best by the screening mean).
    pub validate_top: usize,
    /// Copy each mode's chosen checkpoint to `data_dir/policies/ppo-<mode>.*` (what `--policy ppo`,
    /// the demo and the nodes use).
    pub ship: bool,
    /// The command line, for the file's header.
    pub command: String,
}

/// Runs `spec` on one episode; `None` when its drained numerator (Σ of the scored requests'
/// drained waits) exceeds `give_up_s`. The episode stops as soon as that happens: the numerator
/// only grows (a waiting request's wait does, and ends as a wait plus pickup, or 300 s plus the
/// penalty), so a stopped episode is certainly over the bound.
fn bounded_episode(
    setup: &Setup,
    spec: &PolicySpec,
    seed: u64,
    give_up_s: f64,
) -> Result<Option<EpisodeMetrics>> {
    let mut policy: Box<dyn TimingPolicy> = spec.build();
    policy.reset(seed);
    let mut world = setup.warmed_up_world(setup.scenario(seed))?;
    let preview = policy.wants_preview();
    let over = |m: &EpisodeMetrics| m.avg_wait_drained_s() * m.requests as f64 > give_up_s;
    while !world.is_done() {
        world.step_previewed(preview, |o| policy.decide(o))?;
        if world.tick().is_multiple_of(50) && over(&world.metrics()) {
            return Ok(None);
        }
    }
    let m = world.metrics();
    Ok((!over(&m)).then_some(m))
}

/// One checkpoint's validation.
#[derive(Debug, Clone)]
struct Validated {
    checkpoint: PathBuf,
    /// Mean headline over the first [`SCREEN_EPISODES`] validation episodes; `None` = rejected
    /// there.
    screen: Option<f64>,
    /// Mean headline over all validation episodes: only for the run's best `validate_top`
    /// checkpoints by `screen`.
    mean: Option<f64>,
}

fn checkpoint_label(path: &Path) -> String {
    path.file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned())
}

fn ppo_spec(path: &Path, mode: Mode, data_dir: &Path) -> Result<PolicySpec> {
    PolicySpec::parse(&format!("ppo:{}", path.display()), mode, data_dir)
}

/// Screens every checkpoint of `run` on the first validation episodes, then validates its best
/// `cfg.validate_top` in full.
fn validate_run(
    setup: &Setup,
    run: &Run,
    cfg: &ResultsConfig,
    best_fixed: &[EpisodeMetrics],
    yardstick: Yardstick,
) -> Result<Vec<Validated>> {
    let screen_n = cfg.validation_episodes.min(SCREEN_EPISODES);
    let mut out = Vec::new();
    for c in &run.checkpoints {
        let spec = ppo_spec(c, run.mode, &cfg.data_dir)?;
        let passed: Vec<Option<EpisodeMetrics>> = (0..screen_n)
            .into_par_iter()
            .map(|i| {
                let b = &best_fixed[i as usize];
                let bound = cfg.screen_factor * b.avg_wait_drained_s() * b.requests as f64;
                bounded_episode(
                    setup,
                    &spec,
                    episode_seed(SeedPurpose::Validation, cfg.seed, i),
                    bound,
                )
            })
            .collect::<Result<_>>()?;
        let screen = passed
            .iter()
            .map(|p| p.as_ref().map(|m| yardstick.of(m)))
            .collect::<Option<Vec<f64>>>()
            .map(|v| MeanCi::of(v).mean);
        out.push(Validated {
            checkpoint: c.clone(),
            screen,
            mean: None,
        });
    }
    let mut ranked: Vec<usize> = (0..out.len())
        .filter(|&k| out[k].screen.is_some())
        .collect();
    let screened = |k: usize| out[k].screen.unwrap_or(f64::INFINITY);
    ranked.sort_by(|&a, &b| screened(a).total_cmp(&screened(b)));
    for &k in ranked.iter().take(cfg.validate_top) {
        let spec = ppo_spec(&out[k].checkpoint, run.mode, &cfg.data_dir)?;
        let r = compare(
            setup,
            std::slice::from_ref(&spec),
            cfg.validation_episodes,
            SeedPurpose::Validation,
            cfg.seed,
            None,
        )?;
        out[k].mean = Some(yardstick.of_summary(&r[0].summary).mean);
    }
    Ok(out)
}

/// Regenerates `out/RESULTS.md` and `out/training-<mode>.svg` (drawn by `plot`); `stage` hears
/// what is being computed (the job takes about an hour on the full grid).
pub fn write_results(
    cfg: &ResultsConfig,
    stage: &(dyn Fn(&str) + Sync),
    plot: PlotTraining<'_>,
) -> Result<()> {
    let runs = load_runs(&cfg.runs_dir)?;
    ensure!(
        !runs.is_empty(),
        "no training runs under {}",
        cfg.runs_dir.display()
    );
    ensure!(
        cfg.eval_episodes > 0 && cfg.validation_episodes > 0 && cfg.spread_episodes > 0,
        "--episodes, --validation-episodes and --spread-episodes must be positive"
    );
    ensure!(
        cfg.screen_factor > 1.0 && cfg.screen_factor.is_finite(),
        "--screen-factor must be a number above 1"
    );
    if cfg.ship {
        crate::data::ensure_writable(&cfg.data_dir, "--ship")?;
    }
    std::fs::create_dir_all(&cfg.out)?;
    let data = CityData::load(&cfg.data_dir)?;
    let mut md = format!(
        "# Results\n\nGenerated by `{}` from the runs under `{}`; do not edit by hand.\n\n\
         Checkpoints and configurations are chosen on {} validation episodes; the tables report \
         {} held-out evaluation episodes (base seed {}); neither set is ever trained on. Every \
         policy runs on the same episodes; Δ = per-episode (paired) difference, mean ± 95 % CI.\n",
        cfg.command,
        cfg.runs_dir.display(),
        cfg.validation_episodes,
        cfg.eval_episodes,
        cfg.seed
    );
    for mode in [Mode::Hailing, Mode::Pooling] {
        let mode_runs: Vec<&Run> = runs.iter().filter(|r| r.mode == mode).collect();
        if mode_runs.is_empty() {
            continue;
        }
        md += &mode_section(&data, cfg, mode, &mode_runs, stage, plot)?;
    }
    std::fs::write(cfg.out.join("RESULTS.md"), md)?;
    Ok(())
}

fn mode_section(
    data: &CityData,
    cfg: &ResultsConfig,
    mode: Mode,
    runs: &[&Run],
    stage: &(dyn Fn(&str) + Sync),
    plot: PlotTraining<'_>,
) -> Result<String> {
    let setup = common_setup(data, runs)?;
    let yardstick = Yardstick::for_drain(setup.spec.drain);
    let mut s = format!(
        "\n## Ride-{} on `{}`\n\n{}\n\nMetric: {}.\n",
        mode.as_str(),
        setup.spec.name,
        setup.describe(),
        yardstick.label()
    );
    let base = Baselines::on_validation(&setup, cfg, mode, yardstick, stage)?;
    let mut validated: Vec<(&Run, Vec<Validated>)> = Vec::new();
    for (k, r) in runs.iter().enumerate() {
        stage(&format!(
            "{}: validating the checkpoints of {} ({}/{})",
            mode.as_str(),
            r.name,
            k + 1,
            runs.len()
        ));
        validated.push((
            r,
            validate_run(
                &setup,
                r,
                cfg,
                &base.val_grid[base.best_k].episodes,
                yardstick,
            )?,
        ));
    }
    let shipped = choose_shipped(&validated);
    let eval = headline(
        &mut s,
        &setup,
        cfg,
        mode,
        yardstick,
        &base,
        shipped.as_ref(),
        stage,
    )?;
    let fixed_eval = eval
        .iter()
        .find(|r| r.policy == base.best_fixed.name())
        .expect("evaluated");
    let per_config = every_run(
        &mut s, &setup, cfg, mode, yardstick, &validated, &base, fixed_eval, stage,
    )?;
    across_seeds(&mut s, &per_config, &base.best_fixed);
    s += &learning_speed_table(&validated, cfg.screen_factor);
    let svg = format!("training-{}.svg", mode.as_str());
    stage(&format!(
        "{}: {} on the training episodes of the plot",
        mode.as_str(),
        base.best_fixed.name()
    ));
    let reference = reference_on_training_episodes(&setup, runs, &base.best_fixed, yardstick)?;
    let curves = training_plot(runs, mode, yardstick, &base.best_fixed.name(), &reference)?;
    plot(&curves, &cfg.out.join(&svg))?;
    let _ = write!(
        s,
        "\n![training curves]({svg})\n\n(Training curves: each logged training episode whose seed is divisible by {CURVE_SUBSAMPLE}, the run's sampled policy minus `{}` on that same episode; runs of one seed train on the same episodes.)\n",
        base.best_fixed.name()
    );
    Ok(s)
}

/// The one setup every run of a mode was trained on (runs of another scenario belong elsewhere).
fn common_setup(data: &CityData, runs: &[&Run]) -> Result<Setup> {
    let first = runs[0];
    if let Some(other) = runs
        .iter()
        .find(|r| r.scenario != first.scenario || r.world != first.world)
    {
        anyhow::bail!(
            "runs `{}` and `{}` were trained on different scenarios or world rules; put them under separate --runs directories",
            first.name,
            other.name
        );
    }
    Setup::from_spec(data, first.scenario.clone(), first.world)
}

/// The baselines on validation episodes: the grid of fixed intervals (the best is chosen here)
/// and the rule tuned for the scenario, if there is one.
struct Baselines {
    val_grid: Vec<PolicyResult>,
    best_k: usize,
    best_fixed: PolicySpec,
    best_fixed_val: f64,
    rule_name: String,
    rule: Option<PolicySpec>,
    rule_val: Option<f64>,
}

impl Baselines {
    fn on_validation(
        setup: &Setup,
        cfg: &ResultsConfig,
        mode: Mode,
        yardstick: Yardstick,
        stage: &(dyn Fn(&str) + Sync),
    ) -> Result<Self> {
        let (m, scenario) = (mode.as_str(), &setup.spec.name);
        let rule_name = if scenario == "paper" {
            "rule".to_string()
        } else {
            format!("rule@{scenario}")
        };
        let rule = PolicySpec::parse(&rule_name, mode, &cfg.data_dir).ok();
        let grid: Vec<PolicySpec> = crate::eval::headroom::DEFAULT_GRID
            .iter()
            .map(|&k| {
                if k == 1 {
                    PolicySpec::FirstDispatch
                } else {
                    PolicySpec::Fixed(k)
                }
            })
            .collect();
        stage(&format!(
            "{m}: fixed intervals on {} validation episodes",
            cfg.validation_episodes
        ));
        let val_grid = compare(
            setup,
            &grid,
            cfg.validation_episodes,
            SeedPurpose::Validation,
            cfg.seed,
            None,
        )?;
        let best_k = (0..grid.len())
            .min_by(|&a, &b| {
                yardstick
                    .of_summary(&val_grid[a].summary)
                    .mean
                    .total_cmp(&yardstick.of_summary(&val_grid[b].summary).mean)
            })
            .expect("grid");
        let best_fixed = grid[best_k].clone();
        let best_fixed_val = yardstick.of_summary(&val_grid[best_k].summary).mean;
        let rule_val = match &rule {
            Some(r) => Some(
                yardstick
                    .of_summary(
                        &compare(
                            setup,
                            std::slice::from_ref(r),
                            cfg.validation_episodes,
                            SeedPurpose::Validation,
                            cfg.seed,
                            None,
                        )?[0]
                            .summary,
                    )
                    .mean,
            ),
            None => None,
        };

        Ok(Baselines {
            val_grid,
            best_k,
            best_fixed,
            best_fixed_val,
            rule_name,
            rule,
            rule_val,
        })
    }
}

/// A run's chosen checkpoint: the one with the best mean on all validation episodes.
fn chosen_of(v: &[Validated]) -> Option<(PathBuf, f64)> {
    v.iter()
        .filter_map(|c| c.mean.map(|m| (c.checkpoint.clone(), m)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The checkpoint to ship: configurations ranked by the mean over seeds of each seed's chosen
/// checkpoint, then the best seed of the best configuration.
fn choose_shipped<'r>(validated: &[(&'r Run, Vec<Validated>)]) -> Option<(&'r Run, PathBuf, f64)> {
    // Configurations by their mean over seeds of each seed's chosen checkpoint.
    let mut configs: Vec<(String, Vec<f64>)> = Vec::new();
    for (r, v) in validated {
        if let Some((_, m)) = chosen_of(v) {
            match configs.iter_mut().find(|c| c.0 == r.config) {
                Some(c) => c.1.push(m),
                None => configs.push((r.config.clone(), vec![m])),
            }
        }
    }
    let best_config = configs
        .iter()
        .min_by(|a, b| {
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            mean(&a.1).total_cmp(&mean(&b.1))
        })
        .map(|c| c.0.clone());
    best_config.as_ref().and_then(|bc| {
        validated
            .iter()
            .filter(|(r, _)| &r.config == bc)
            .filter_map(|(r, v)| chosen_of(v).map(|(c, m)| (*r, c, m)))
            .min_by(|a, b| a.2.total_cmp(&b.2))
    })
}

/// The held-out evaluation: the baselines and the shipped checkpoint on the evaluation
/// episodes, the paper's table, the paired differences and the headroom captured. Ships the
/// checkpoint with `--ship`.
#[allow(clippy::too_many_arguments)]
fn headline(
    s: &mut String,
    setup: &Setup,
    cfg: &ResultsConfig,
    mode: Mode,
    yardstick: Yardstick,
    base: &Baselines,
    shipped: Option<&(&Run, PathBuf, f64)>,
    stage: &(dyn Fn(&str) + Sync),
) -> Result<Vec<PolicyResult>> {
    let (m, scenario) = (mode.as_str(), &setup.spec.name);
    let Baselines {
        best_fixed,
        best_fixed_val,
        rule_name,
        rule,
        rule_val,
        ..
    } = base;
    let (best_fixed_val, rule_val) = (*best_fixed_val, *rule_val);
    let mut specs = vec![PolicySpec::FirstDispatch];
    if *best_fixed != PolicySpec::FirstDispatch {
        specs.push(best_fixed.clone());
    }
    specs.extend(rule.clone());
    if let Some((_, c, _)) = &shipped {
        specs.push(ppo_spec(c, mode, &cfg.data_dir)?);
    }
    stage(&format!("{m}: {} evaluation episodes", cfg.eval_episodes));
    let eval = compare(
        setup,
        &specs,
        cfg.eval_episodes,
        SeedPurpose::Evaluation,
        cfg.seed,
        None,
    )?;
    let find = |name: &str| eval.iter().find(|r| r.policy == name);
    let fixed_eval = find(&best_fixed.name()).expect("evaluated");
    let rule_eval = rule.as_ref().and_then(|r| find(&r.name()));
    let ppo_eval = eval.iter().find(|r| r.policy.starts_with("ppo:"));
    let per = |r: &PolicyResult, n: usize| -> Vec<f64> {
        r.episodes[..n].iter().map(|e| yardstick.of(e)).collect()
    };
    let n_eval = cfg.eval_episodes as usize;
    let _ = write!(
        s,
        "\n### Held-out evaluation ({} episodes)\n\nBest fixed interval on validation: `{}` ({:.3} s); tuned rule `{}`: {}.\n",
        cfg.eval_episodes,
        best_fixed.name(),
        best_fixed_val,
        rule_name,
        rule_val.map_or("not tuned on this scenario".into(), |v| format!("{v:.3} s on validation"))
    );
    match shipped {
        Some((r, c, m)) => {
            let _ = writeln!(
                s,
                "Chosen on validation: configuration `{}`, run `{}`, checkpoint `{}` ({m:.3} s).\n",
                r.config,
                r.name,
                checkpoint_label(c)
            );
            if cfg.ship {
                let to = crate::policy::shipped_ppo_path(&cfg.data_dir, mode);
                std::fs::copy(c, &to)
                    .with_context(|| format!("cannot ship {} to {}", c.display(), to.display()))?;
                std::fs::copy(
                    crate::policy::learned::meta_path(c),
                    crate::policy::learned::meta_path(&to),
                )?;
                let _ = writeln!(
                    s,
                    "Shipped as `data/policies/{}` (`--policy ppo`, the demo and the nodes).\n",
                    to.file_name()
                        .map_or_else(String::new, |f| f.to_string_lossy().into_owned())
                );
            }
        }
        None => *s += "No checkpoint passed validation.\n\n",
    }
    *s += "```text\n";
    *s += &paper_table(mode, &eval, yardstick);
    *s += "```\n";
    if let Some(p) = ppo_eval {
        *s += "\n| chosen PPO − baseline | Δ (s) | verdict |\n|---|---|---|\n";
        for b in [Some(fixed_eval), rule_eval].into_iter().flatten() {
            let d = MeanCi::paired_difference(&per(p, n_eval), &per(b, n_eval));
            let _ = writeln!(
                s,
                "| vs `{}` | {} | {} |",
                b.policy,
                d.display(),
                verdict(&d)
            );
        }
        *s += &headroom_section(cfg, scenario, mode, &eval, p, fixed_eval, yardstick)?;
    }

    Ok(eval)
}

/// Each configuration's (evaluation mean, Δ vs the best fixed interval), one pair per seed.
type PerConfig = Vec<(String, Vec<(f64, f64)>)>;

/// The table of every run's chosen checkpoint on the first `spread_episodes` evaluation
/// episodes (seed spread, ablation); each configuration's (evaluation, Δ) per seed.
#[allow(clippy::too_many_arguments)]
fn every_run(
    s: &mut String,
    setup: &Setup,
    cfg: &ResultsConfig,
    mode: Mode,
    yardstick: Yardstick,
    validated: &[(&Run, Vec<Validated>)],
    base: &Baselines,
    fixed_eval: &PolicyResult,
    stage: &(dyn Fn(&str) + Sync),
) -> Result<PerConfig> {
    let (m, best_fixed) = (mode.as_str(), &base.best_fixed);
    let per = |r: &PolicyResult, n: usize| -> Vec<f64> {
        r.episodes[..n].iter().map(|e| yardstick.of(e)).collect()
    };
    let n_spread = cfg.spread_episodes.min(cfg.eval_episodes) as usize;
    let chosen: Vec<(&Run, PathBuf, f64)> = validated
        .iter()
        .filter_map(|(r, v)| chosen_of(v).map(|(c, m)| (*r, c, m)))
        .collect();
    let chosen_specs: Vec<PolicySpec> = chosen
        .iter()
        .map(|(_, c, _)| ppo_spec(c, mode, &cfg.data_dir))
        .collect::<Result<_>>()?;
    stage(&format!(
        "{m}: every run's chosen checkpoint on {n_spread} evaluation episodes"
    ));
    let spread = compare(
        setup,
        &chosen_specs,
        n_spread as u64,
        SeedPurpose::Evaluation,
        cfg.seed,
        None,
    )?;
    let _ = write!(
        s,
        "\n### Every run (chosen checkpoint; first {n_spread} evaluation episodes)\n\n\
         | run | PBRS | observation | checkpoint | validation (s) | evaluation (s) | Δ vs `{}` (s) | served | cancelled | explained variance (last 100 updates) | SPS | wall time |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        best_fixed.name()
    );
    let fixed_spread = per(fixed_eval, n_spread);
    let mut per_config: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for ((r, c, m), res) in chosen.iter().zip(&spread) {
        let mine = per(res, n_spread);
        let d = MeanCi::paired_difference(&mine, &fixed_spread);
        let e = yardstick.of_summary(&res.summary);
        let _ = writeln!(
            s,
            "| `{}` | {} | {} | `{}` | {m:.3} | {} | {} | {:.1} | {:.1} | {} | {} | {} |",
            r.name,
            if r.pbrs { "on" } else { "off" },
            r.features.as_str(),
            checkpoint_label(c),
            e.display(),
            d.display(),
            res.summary.served.mean,
            res.summary.cancelled.mean,
            r.explained_variance
                .map_or("-".into(), |v| format!("{v:.3}")),
            r.sps.map_or("-".into(), |v| format!("{v:.0}")),
            r.sps.map_or("-".into(), |v| format!(
                "{:.1} min",
                r.total_timesteps as f64 / v / 60.0
            )),
        );
        match per_config.iter_mut().find(|x| x.0 == r.config) {
            Some(x) => x.1.push((e.mean, d.mean)),
            None => per_config.push((r.config.clone(), vec![(e.mean, d.mean)])),
        }
    }
    for (r, v) in validated {
        if chosen_of(v).is_none() {
            let _ = writeln!(
                s,
                "| `{}` | {} | {} | none passed validation | - | - | - | - | - | - | - | - |",
                r.name,
                if r.pbrs { "on" } else { "off" },
                r.features.as_str()
            );
        }
    }
    Ok(per_config)
}

/// Each configuration's evaluation mean over seeds, its spread, and its mean Δ.
fn across_seeds(s: &mut String, per_config: &PerConfig, best_fixed: &PolicySpec) {
    let _ = write!(
        s,
        "\n### Across seeds (configuration = run name without `-s<seed>`)\n\n\
         | configuration | seeds | evaluation mean (s) | spread across seeds: sd (min – max) | Δ vs `{}`: mean over seeds (s) |\n|---|---|---|---|---|\n",
        best_fixed.name()
    );
    for (config, v) in per_config {
        let vals: Vec<f64> = v.iter().map(|x| x.0).collect();
        let n = vals.len() as f64;
        let mean = vals.iter().sum::<f64>() / n;
        let sd = if vals.len() > 1 {
            (vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            f64::NAN
        };
        let (lo, hi) = vals
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, &x| {
                (a.0.min(x), a.1.max(x))
            });
        let _ = writeln!(
            s,
            "| `{config}` | {} | {mean:.3} | {} ({lo:.3} – {hi:.3}) | {:+.3} |",
            vals.len(),
            if sd.is_nan() {
                "-".into()
            } else {
                format!("{sd:.3}")
            },
            v.iter().map(|x| x.1).sum::<f64>() / n
        );
    }
}

/// The distinct items, in order of first appearance.
fn unique<'a>(items: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

fn verdict(d: &MeanCi) -> &'static str {
    if d.ci95.is_nan() {
        "-"
    } else if d.mean + d.ci95 < 0.0 {
        "better (CI excludes 0)"
    } else if d.mean - d.ci95 > 0.0 {
        "worse (CI excludes 0)"
    } else {
        "no significant difference"
    }
}

/// The validation metric of every checkpoint, averaged over the seeds of each configuration: how
/// fast each configuration learns at equal budget (PBRS on vs off, observation).
fn learning_speed_table(validated: &[(&Run, Vec<Validated>)], screen_factor: f64) -> String {
    let mut labels: Vec<String> = Vec::new();
    for (_, v) in validated {
        for c in v {
            let l = checkpoint_label(&c.checkpoint);
            if !labels.contains(&l) {
                labels.push(l);
            }
        }
    }
    labels.sort_by_key(|l| (l == "final", l.clone()));
    let mut s = String::from(
        "\n### Learning speed (each checkpoint on the first screening validation episodes, mean over seeds; lower is better)\n\n| configuration |",
    );
    for l in &labels {
        let _ = write!(s, " {l} |");
    }
    let _ = writeln!(s, "\n|---|{}", "---|".repeat(labels.len()));
    let configs = unique(validated.iter().map(|(r, _)| r.config.as_str()));
    for config in configs {
        let _ = write!(s, "| `{config}` |");
        for l in &labels {
            let vals: Vec<Option<f64>> = validated
                .iter()
                .filter(|(r, _)| r.config == config)
                .filter_map(|(_, v)| v.iter().find(|c| checkpoint_label(&c.checkpoint) == *l))
                .map(|c| c.screen)
                .collect();
            let ok: Vec<f64> = vals.iter().flatten().copied().collect();
            let rejected = vals.len() - ok.len();
            let cell = if ok.is_empty() {
                if rejected > 0 {
                    "rejected".into()
                } else {
                    "-".into()
                }
            } else {
                let m = ok.iter().sum::<f64>() / ok.len() as f64;
                if rejected > 0 {
                    format!("{m:.2} ({rejected} rejected)")
                } else {
                    format!("{m:.2}")
                }
            };
            let _ = write!(s, " {cell} |");
        }
        s += "\n";
    }
    let _ = writeln!(
        s,
        "\n(Each column is a checkpoint the runs saved, named by its training episodes: the paper's 50, 500, 1,000, 2,000 and 4,800, every `--checkpoint-every`, and `final` at the end. \
         \"rejected\": the greedy policy was worse than {screen_factor} × the best fixed interval on one of the first {SCREEN_EPISODES} validation episodes.)"
    );
    s
}

/// The fraction of the lookahead's headroom the chosen policy captures, on the lookahead's
/// episodes, from the committed `docs/headroom/<scenario>-<mode>.json`.
fn headroom_section(
    cfg: &ResultsConfig,
    scenario: &str,
    mode: Mode,
    eval: &[PolicyResult],
    ppo: &PolicyResult,
    fixed: &PolicyResult,
    yardstick: Yardstick,
) -> Result<String> {
    let path = cfg
        .out
        .join("headroom")
        .join(format!("{scenario}-{}.json", mode.as_str()));
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(format!(
            "\n(No headroom report at `{}`: run `ridematch headroom --scenario {scenario} --mode {}` for the captured fraction.)\n",
            path.display(),
            mode.as_str()
        ));
    };
    let h: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    let n = h["report"]["lookahead_episodes"].as_u64().unwrap_or(0) as usize;
    let same_family = h["split"] == "evaluation" && h["seed"].as_u64() == Some(cfg.seed);
    let rows = h["report"]["rows"].as_array().cloned().unwrap_or_default();
    let mean_of = |row: &serde_json::Value| {
        row["summary"][match yardstick {
            Yardstick::Drained => "avg_wait_drained_s",
            Yardstick::PerServed => "avg_total_waiting_s",
        }]["mean"]
            .as_f64()
    };
    let (Some(b_h), Some(look), Some(hind)) = (
        rows.first().and_then(mean_of),
        rows.get(2).and_then(mean_of),
        rows.get(1).and_then(mean_of),
    ) else {
        return Ok(format!("\n(`{}` has no lookahead rows.)\n", path.display()));
    };
    if !same_family || n == 0 || n > eval[0].episodes.len() {
        return Ok(format!(
            "\n(`{}` was computed on other episodes (split {}, seed {}, {n} episodes): no captured fraction.)\n",
            path.display(),
            h["split"],
            h["seed"]
        ));
    }
    let mean = |r: &PolicyResult| MeanCi::of(r.episodes[..n].iter().map(|e| yardstick.of(e))).mean;
    let (b, m) = (mean(fixed), mean(ppo));
    let mut s = format!(
        "\n#### Headroom (first {n} evaluation episodes, those of `{}`)\n\n\
         | policy | {} (s) | gain over `{}` (s) | share of the lookahead's gain |\n|---|---|---|---|\n",
        path.strip_prefix(&cfg.out).unwrap_or(&path).display(),
        yardstick.label(),
        fixed.policy
    );
    let best_fixed_there = h["report"]["best_fixed"].as_u64();
    let _ = writeln!(s, "| `{}` | {b:.3} | - | - |", fixed.policy);
    for (name, v) in [
        ("hindsight fixed (per episode, clairvoyant)", hind),
        ("lookahead (clairvoyant)", look),
    ] {
        let _ = writeln!(
            s,
            "| {name} | {v:.3} | {:.3} | {:.0} % |",
            b_h - v,
            100.0 * (b_h - v) / (b_h - look)
        );
    }
    let _ = writeln!(
        s,
        "| **`{}`** | {m:.3} | {:.3} | **{:.0} %** |",
        ppo.policy,
        b - m,
        100.0 * (b - m) / (b_h - look)
    );
    if best_fixed_there.map(|k| {
        fixed.policy != format!("fixed:{k}") && !(k == 1 && fixed.policy == "first-dispatch")
    }) == Some(true)
    {
        let _ = writeln!(
            s,
            "\n(The headroom report's best fixed interval is {}; ours, chosen on validation, is `{}`, so the gains above are measured from different references: {b_h:.3} s there, {b:.3} s here.)",
            best_fixed_there.unwrap_or(0),
            fixed.policy
        );
    }
    Ok(s)
}
