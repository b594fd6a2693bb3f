//! `ridematch results`: regenerate `docs/RESULTS.md` and its plots from training runs.
//!
//! Reads every run directory under `--runs` (`config.json`, `episodes.csv`, `checkpoints/`),
//! draws the training curves (episode return, moving mean over 50 episodes, one line per run,
//! PBRS on/off distinguished), evaluates each run's final checkpoint and the baselines on the same
//! held-out evaluation episodes, and writes the tables. Nothing in the file is typed by hand.

use crate::data::CityData;
use crate::demand::ScenarioConfig;
use crate::experiment::{compare, PolicyResult};
use crate::matching::Mode;
use crate::policy::PolicySpec;
use crate::rl::env::{MatchTimingEnv, RewardConfig};
use crate::scenario::{ScenarioSpec, SeedPurpose, Setup};
use crate::world::WorldConfig;
use anyhow::{ensure, Context, Result};
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One training run as found on disk.
#[derive(Debug, Clone)]
pub struct Run {
    pub name: String,
    pub dir: PathBuf,
    pub mode: Mode,
    pub pbrs: bool,
    pub seed: u64,
    pub total_timesteps: u64,
    pub reward_scale: f64,
    /// (episode, return) in order.
    pub returns: Vec<(u64, f64)>,
    /// Scenario seed of each logged episode, in the same order.
    pub episode_seeds: Vec<u64>,
    /// The reward the run was trained on (its logged returns are of this reward).
    pub reward: RewardConfig,
    pub final_checkpoint: Option<PathBuf>,
    /// The scenario the run trained on (runs written before scenario files: their one fixed episode configuration).
    pub scenario: ScenarioSpec,
    pub world: WorldConfig,
    /// Mean SPS of the last logged update.
    pub sps: Option<f64>,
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
        let (mut returns, mut episode_seeds) = (Vec::new(), Vec::new());
        let mut reader = csv::Reader::from_path(dir.join("episodes.csv"))?;
        for rec in reader.records() {
            let rec = rec?;
            returns.push((rec[0].parse()?, rec[4].parse()?));
            episode_seeds.push(rec[3].parse()?);
        }
        let sps = std::fs::read_to_string(dir.join("updates.csv"))
            .ok()
            .and_then(|t| {
                t.lines()
                    .last()
                    .and_then(|l| l.split(',').nth(2))
                    .and_then(|v| v.parse().ok())
            });
        let final_checkpoint =
            Some(dir.join("checkpoints/final.safetensors")).filter(|p| p.exists());
        runs.push(Run {
            name: e.file_name().to_string_lossy().into_owned(),
            mode: world.params.mode,
            pbrs: reward.pbrs,
            reward,
            episode_seeds,
            seed: c["ppo"]["seed"].as_u64().unwrap_or(0),
            total_timesteps: c["ppo"]["total_timesteps"].as_u64().unwrap_or(0),
            reward_scale: c["ppo"]["reward_scale"].as_f64().unwrap_or(1.0),
            returns,
            final_checkpoint,
            scenario,
            world,
            sps,
            dir,
        });
    }
    Ok(runs)
}

fn moving_mean(points: &[(u64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut sum = 0.0;
    for (i, &(ep, r)) in points.iter().enumerate() {
        sum += r;
        if i >= window {
            sum -= points[i - window].1;
        }
        let n = (i + 1).min(window) as f64;
        out.push((ep as f64, sum / n));
    }
    out
}

/// Draws the training curves of one mode as SVG, with the best fixed interval's return as a line.
pub fn plot_training(
    runs: &[&Run],
    mode: Mode,
    baseline: Option<(String, f64)>,
    path: &Path,
) -> Result<()> {
    let curves: Vec<(&Run, Vec<(f64, f64)>)> = runs
        .iter()
        .map(|r| (*r, moving_mean(&r.returns, 50)))
        .collect();
    let (mut x_max, mut y_min, mut y_max) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for (_, c) in &curves {
        for &(x, y) in c {
            x_max = x_max.max(x);
            y_min = y_min.min(y);
            y_max = y_max.max(y);
        }
    }
    if let Some((_, b)) = &baseline {
        y_min = y_min.min(*b);
        y_max = y_max.max(*b);
    }
    ensure!(
        y_min.is_finite(),
        "no episodes to plot for {}",
        mode.as_str()
    );
    let pad = (y_max - y_min).max(1.0) * 0.05;
    let root = SVGBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Training return, ride-{} (moving mean over 50 episodes)",
                mode.as_str()
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc("episode return")
        .draw()?;
    let palette = [&BLUE, &RED, &GREEN, &MAGENTA, &CYAN, &BLACK];
    for (k, (run, c)) in curves.iter().enumerate() {
        let colour = palette[k % palette.len()];
        let style = if run.pbrs {
            colour.stroke_width(2)
        } else {
            colour.mix(0.5).stroke_width(2)
        };
        chart
            .draw_series(LineSeries::new(c.iter().copied(), style))?
            .label(format!(
                "{} (PBRS {})",
                run.name,
                if run.pbrs { "on" } else { "off" }
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
    }
    if let Some((name, b)) = baseline {
        chart
            .draw_series(LineSeries::new(
                vec![(0.0, b), (x_max, b)],
                BLACK.mix(0.6).stroke_width(1),
            ))?
            .label(format!(
                "{name} (mean return on the first 40 training episodes)"
            ))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.6)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Baselines compared in the tables (the paper's intervals, first-dispatch, the tuned rule).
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

/// Regenerates `out/RESULTS.md` and `out/training-<mode>.svg`.
pub fn write_results(
    runs_dir: &Path,
    data_dir: &Path,
    out: &Path,
    episodes: u64,
    seed: u64,
    command: &str,
) -> Result<()> {
    let runs = load_runs(runs_dir)?;
    ensure!(
        !runs.is_empty(),
        "no training runs under {}",
        runs_dir.display()
    );
    std::fs::create_dir_all(out)?;
    let data = CityData::load(data_dir)?;
    let mut md = format!(
        "# Results\n\nGenerated by `{command}` from the runs under `{}`; do not edit by hand.\n\
         Evaluation: {episodes} held-out evaluation episodes (base seed {seed}, never used in training), every policy on the same episodes; mean ± 95 % CI.\n",
        runs_dir.display()
    );
    for mode in [Mode::Hailing, Mode::Pooling] {
        let mode_runs: Vec<&Run> = runs.iter().filter(|r| r.mode == mode).collect();
        if mode_runs.is_empty() {
            continue;
        }
        let first = mode_runs[0];
        // Every run of a mode is evaluated on one setup: runs of another scenario belong elsewhere.
        if let Some(other) = mode_runs
            .iter()
            .find(|r| r.scenario != first.scenario || r.world != first.world)
        {
            anyhow::bail!(
                "runs `{}` and `{}` were trained on different scenarios or world rules; put them under separate --runs directories",
                first.name,
                other.name
            );
        }
        let setup = std::sync::Arc::new(Setup::from_spec(
            &data,
            first.scenario.clone(),
            first.world,
        )?);
        let _ = write!(md, "\n## Ride-{}\n\n### Runs\n\n| run | PBRS | terminal cost | seed | steps | episodes | reward scale | final SPS |\n|---|---|---|---|---|---|---|---|\n", mode.as_str());
        for r in &mode_runs {
            let _ = writeln!(
                md,
                "| `{}` | {} | {} | {} | {} | {} | {} | {} |",
                r.name,
                if r.pbrs { "on" } else { "off" },
                if r.reward.terminal_cost { "on" } else { "off" },
                r.seed,
                r.total_timesteps,
                r.returns.len(),
                r.reward_scale,
                r.sps.map_or("-".into(), |s| format!("{s:.0}"))
            );
        }
        // Best fixed interval's return on training-like episodes, for the plot's reference line.
        let mut specs: Vec<PolicySpec> = baselines(mode)
            .iter()
            .map(|s| PolicySpec::parse(s, mode, data_dir))
            .collect::<Result<_>>()?;
        let mut names: Vec<String> = specs.iter().map(|s| s.name()).collect();
        for r in &mode_runs {
            if let Some(c) = &r.final_checkpoint {
                specs.push(PolicySpec::parse(
                    &format!("ppo:{}", c.display()),
                    mode,
                    data_dir,
                )?);
                names.push(format!("ppo `{}`", r.name));
            }
        }
        let shipped = data_dir
            .join("policies")
            .join(format!("ppo-{}.safetensors", mode.as_str()));
        if shipped.exists() {
            // The shipped default is usually one run's final checkpoint: name it instead of evaluating it twice.
            let bytes = std::fs::read(&shipped)?;
            let twin = mode_runs.iter().position(|r| {
                r.final_checkpoint
                    .as_ref()
                    .is_some_and(|c| std::fs::read(c).is_ok_and(|b| b == bytes))
            });
            match twin {
                Some(i) => {
                    let k = names
                        .iter()
                        .position(|n| n == &format!("ppo `{}`", mode_runs[i].name))
                        .expect("listed above");
                    names[k] += " (= shipped default)";
                }
                None => {
                    specs.push(PolicySpec::parse(
                        &format!("ppo:{}", shipped.display()),
                        mode,
                        data_dir,
                    )?);
                    names.push("ppo (shipped default)".into());
                }
            }
        }
        let results = compare(
            &setup,
            &specs,
            episodes,
            SeedPurpose::Evaluation,
            seed,
            None,
        )?;
        let svg = out.join(format!("training-{}.svg", mode.as_str()));
        let best_fixed = best_fixed_return(&setup, mode, 40, data_dir)?;
        plot_training(&mode_runs, mode, Some(best_fixed), &svg)?;
        let _ = write!(
            md,
            "\n![training curves](training-{}.svg)\n\n### Held-out evaluation\n\n",
            mode.as_str()
        );
        md += &results_table(mode, &names, &results);
        md += &paired_table(&names, &results);
        md += &training_return_table(&setup, &mode_runs, mode, data_dir)?;
        md += &seed_table(&mode_runs, &names, &results);
    }
    std::fs::write(out.join("RESULTS.md"), md)?;
    Ok(())
}

/// The mean natural return of `spec` on the episodes of `seeds` under `reward`.
fn mean_return(
    setup: &std::sync::Arc<Setup>,
    reward: RewardConfig,
    spec: &PolicySpec,
    seeds: &[u64],
) -> Result<f64> {
    use rayon::prelude::*;
    let reward = RewardConfig {
        pbrs: false,
        ..reward
    };
    let returns: Vec<f64> = seeds
        .par_iter()
        .map(|&seed| {
            let mut policy = spec.build();
            let mut env =
                MatchTimingEnv::new(setup.clone(), reward).with_preview(policy.wants_preview());
            let mut obs = env.reset(seed)?;
            let mut total = 0.0;
            loop {
                let tr = env.step(policy.decide(&obs))?;
                total += tr.reward;
                obs = tr.obs;
                if tr.done {
                    return Ok(total);
                }
            }
        })
        .collect::<Result<_>>()?;
    Ok(returns.iter().sum::<f64>() / returns.len().max(1) as f64)
}

/// The fixed interval with the best mean return on `seeds`: (its name, that return).
fn best_fixed_on(
    setup: &std::sync::Arc<Setup>,
    reward: RewardConfig,
    mode: Mode,
    seeds: &[u64],
    data_dir: &Path,
) -> Result<(String, f64)> {
    let mut best = (String::new(), f64::NEG_INFINITY);
    for spec in baselines(mode).iter().filter(|s| s.starts_with("fixed:")) {
        let spec = PolicySpec::parse(spec, mode, data_dir)?;
        let r = mean_return(setup, reward, &spec, seeds)?;
        if r > best.1 {
            best = (spec.name(), r);
        }
    }
    Ok(best)
}

/// The mean episode return (natural reward) of the best fixed interval over `n` training episodes.
fn best_fixed_return(
    setup: &std::sync::Arc<Setup>,
    mode: Mode,
    n: u64,
    data_dir: &Path,
) -> Result<(String, f64)> {
    let seeds: Vec<u64> = (0..n)
        .map(|i| crate::scenario::episode_seed(SeedPurpose::Training, 10, i))
        .collect();
    best_fixed_on(
        setup,
        RewardConfig {
            pbrs: false,
            ..Default::default()
        },
        mode,
        &seeds,
        data_dir,
    )
}

/// The paper's "learns" criterion, on exactly the episodes each run last trained on: its logged
/// (sampled) returns of the last 100 training episodes, its final greedy policy, the best fixed
/// interval and the tuned rule, all on those episodes and under the run's reward.
fn training_return_table(
    setup: &std::sync::Arc<Setup>,
    runs: &[&Run],
    mode: Mode,
    data_dir: &Path,
) -> Result<String> {
    let mut s = String::from(
        "\n### Return on the last 100 training episodes\n\n| run | PPO while training (sampled) | PPO final (greedy) | best fixed interval | rule | final − best fixed |\n|---|---|---|---|---|---|\n",
    );
    let rule = PolicySpec::parse("rule", mode, data_dir)?;
    // Runs of the same seed and budget trained on the same episodes: their baselines are computed once.
    type BaselineKey = (Vec<u64>, [u64; 2], bool);
    let mut baselines: std::collections::HashMap<BaselineKey, ((String, f64), f64)> =
        std::collections::HashMap::new();
    for r in runs {
        let k = r.returns.len().saturating_sub(100);
        let seeds = &r.episode_seeds[k..];
        if seeds.is_empty() {
            continue;
        }
        let logged = r.returns[k..].iter().map(|x| x.1).sum::<f64>() / seeds.len() as f64;
        let greedy = match &r.final_checkpoint {
            Some(c) => Some(mean_return(
                setup,
                r.reward,
                &PolicySpec::parse(&format!("ppo:{}", c.display()), mode, data_dir)?,
                seeds,
            )?),
            None => None,
        };
        // The natural return (PBRS never changes it) depends on φ, τ and the terminal cost only.
        let key = (
            seeds.to_vec(),
            [r.reward.phi.to_bits(), r.reward.tau.to_bits()],
            r.reward.terminal_cost,
        );
        let ((fixed_name, fixed), rule_return) = match baselines.get(&key) {
            Some(b) => b.clone(),
            None => {
                let b = (
                    best_fixed_on(setup, r.reward, mode, seeds, data_dir)?,
                    mean_return(setup, r.reward, &rule, seeds)?,
                );
                baselines.entry(key).or_insert(b).clone()
            }
        };
        let _ = writeln!(
            s,
            "| `{}` | {logged:.0} | {} | {fixed:.0} ({fixed_name}) | {rule_return:.0} | {} |",
            r.name,
            greedy.map_or("-".into(), |g| format!("{g:.0}")),
            greedy.map_or("-".into(), |g| format!("{:+.0}", g - fixed))
        );
    }
    s += "\n(Mean natural return over the run's last 100 training episodes, every policy on those same episodes; higher is better.)\n";
    Ok(s)
}

/// Runs that differ only in their seed (`<config>-s<seed>`), summarised across seeds: the held-out
/// average total waiting of each seed's final policy and its final training return (mean of its
/// last 100 episodes), as mean ± 95 % CI over seeds.
fn seed_table(runs: &[&Run], names: &[String], results: &[PolicyResult]) -> String {
    use crate::metrics::MeanCi;
    let mut groups: std::collections::BTreeMap<String, Vec<(f64, f64)>> =
        std::collections::BTreeMap::new();
    for r in runs {
        let Some(k) = names
            .iter()
            .position(|n| n.starts_with(&format!("ppo `{}`", r.name)))
        else {
            continue;
        };
        let config = match r.name.rsplit_once("-s") {
            Some((c, s)) if s.parse::<u64>().is_ok() => c.to_string(),
            _ => r.name.clone(),
        };
        let tail: Vec<f64> = r.returns.iter().rev().take(100).map(|x| x.1).collect();
        let final_return = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
        groups
            .entry(config)
            .or_default()
            .push((results[k].summary.avg_total_waiting_s.mean, final_return));
    }
    let mut s = String::from("\n### Across seeds\n\n| configuration | seeds | held-out avg total waiting (s) | final training return (last 100 episodes) |\n|---|---|---|---|\n");
    for (config, v) in groups {
        let w = MeanCi::of(v.iter().map(|x| x.0));
        let ret = MeanCi::of(v.iter().map(|x| x.1));
        let _ = writeln!(
            s,
            "| `{config}` | {} | {} | {} |",
            v.len(),
            w.display(),
            if ret.ci95.is_nan() {
                format!("{:.0}", ret.mean)
            } else {
                format!("{:.0} ± {:.0}", ret.mean, ret.ci95)
            }
        );
    }
    s += "\n(95 % CI over seeds, Student t; a single seed has none.)\n";
    s
}

/// Each learned policy against the best fixed interval (best on these episodes, which favours the
/// baseline) and the tuned rule, as paired per-episode differences of the average total waiting.
fn paired_table(names: &[String], results: &[PolicyResult]) -> String {
    use crate::metrics::MeanCi;
    let waiting = |r: &PolicyResult| r.per_episode(|e| e.avg_total_waiting_s());
    let best_fixed = results
        .iter()
        .filter(|r| r.policy.starts_with("fixed:"))
        .min_by(|a, b| {
            a.summary
                .avg_total_waiting_s
                .mean
                .total_cmp(&b.summary.avg_total_waiting_s.mean)
        });
    let rule = results.iter().find(|r| r.policy.starts_with("rule"));
    let baselines: Vec<&PolicyResult> = best_fixed.into_iter().chain(rule).collect();
    if baselines.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "\n### Paired differences (learned − baseline, same episodes)\n\n| strategy |",
    );
    for b in &baselines {
        let _ = write!(s, " Δ vs {} (s) |", b.policy);
    }
    let _ = writeln!(s, "\n|---|{}", "---|".repeat(baselines.len()));
    for (name, r) in names
        .iter()
        .zip(results)
        .filter(|(_, r)| r.policy.starts_with("ppo:"))
    {
        let _ = write!(s, "| {name} |");
        for b in &baselines {
            let d = MeanCi::paired_difference(&waiting(r), &waiting(b));
            let verdict = if d.mean + d.ci95 < 0.0 {
                " (better)"
            } else if d.mean - d.ci95 > 0.0 {
                " (worse)"
            } else {
                " (no significant difference)"
            };
            let _ = write!(
                s,
                " {}{} |",
                d.display(),
                if d.ci95.is_nan() { "" } else { verdict }
            );
        }
        s += "\n";
    }
    s += "\n(Mean ± 95 % CI over episodes of the per-episode difference in average total waiting; negative = the learned policy waits less. Episodes where either policy served nobody are skipped.)\n";
    s
}

fn results_table(mode: Mode, names: &[String], results: &[PolicyResult]) -> String {
    let mut s = String::from("| strategy | avg pickup (s) | avg matching (s) | avg detour (s) | avg total waiting (s) | served | cancelled | waiting at end | decisions |\n|---|---|---|---|---|---|---|---|---|\n");
    let best = results
        .iter()
        .map(|r| r.summary.avg_total_waiting_s.mean)
        .fold(f64::INFINITY, f64::min);
    for (name, r) in names.iter().zip(results) {
        let m = &r.summary;
        let total = m.avg_total_waiting_s.display();
        let total = if m.avg_total_waiting_s.mean == best {
            format!("**{total}**")
        } else {
            total
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |",
            name,
            m.avg_pickup_s.display(),
            m.avg_matching_s.display(),
            if mode == Mode::Hailing {
                "-".into()
            } else {
                m.avg_detour_s.display()
            },
            total,
            m.served.mean,
            m.cancelled.mean,
            m.still_waiting.mean,
            m.decisions.mean
        );
    }
    s
}
