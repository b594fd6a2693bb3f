//! `ridematch tune-rule` and `ridematch tune-pairing`: thresholds chosen on training episodes.

use super::common::{progress_bar, WorldArgs};
use anyhow::{Context, Result};
use clap::Args;
use ridematch::data::{self};
use ridematch::eval::experiment;
use ridematch::matching::Mode;
use ridematch::policy::{self, PolicySpec, TunedRule};
use ridematch::sim::metrics::Yardstick;
use ridematch::sim::scenario::{self, ScenarioSpec};
use std::path::PathBuf;

#[derive(Args)]
pub struct TunePairingArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Training episodes per (min_ddr, policy).
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Base seed of the training episodes.
    #[arg(long, default_value_t = 10)]
    pub seed: u64,
    /// min_ddr values to sweep.
    #[arg(long, value_delimiter = ',', default_values_t = experiment::PAIRING_GRID_MIN_DDR)]
    pub grid: Vec<f64>,
    /// Timing policies tried under every threshold (the best one counts).
    #[arg(long = "policy", default_values_t = ["first-dispatch".to_string(), "fixed:10".into(), "fixed:20".into(), "fixed:40".into(), "fixed:80".into()])]
    pub policies: Vec<String>,
    /// Print the sweep without writing the scenario file.
    #[arg(long)]
    pub dry_run: bool,
}

#[derive(Args)]
pub struct TuneArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Training episodes per grid point.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Base seed of the training episodes (disjoint from evaluation seeds).
    #[arg(long, default_value_t = 10)]
    pub seed: u64,
    /// Where to write the winner (default: data/policies/rule-<mode>.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn tune_pairing(args: TunePairingArgs) -> Result<()> {
    let mut w = args.world.clone();
    w.mode = Some(Mode::Pooling);
    let setup = w.setup()?;
    let yardstick = Yardstick::for_drain(setup.spec.drain);
    let policies: Vec<PolicySpec> = args
        .policies
        .iter()
        .map(|p| PolicySpec::parse(p, Mode::Pooling, &w.data))
        .collect::<Result<_>>()?;
    let bar = progress_bar(
        args.episodes * args.grid.len() as u64,
        &format!(
            "{} thresholds × {} policies",
            args.grid.len(),
            policies.len()
        ),
    );
    let (rows, best) = experiment::tune_pairing(
        &setup,
        &args.grid,
        &policies,
        args.episodes,
        args.seed,
        yardstick,
        Some(&|n| bar.inc(n)),
    )?;
    bar.finish_and_clear();
    let command = format!(
        "ridematch tune-pairing --scenario {} --episodes {} --seed {} --grid {} {}",
        setup.spec.name,
        args.episodes,
        args.seed,
        args.grid
            .iter()
            .map(|g| g.to_string())
            .collect::<Vec<_>>()
            .join(","),
        args.policies
            .iter()
            .map(|p| format!("--policy {p}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "{} · {} training episodes · seed {} · best timing policy per min_ddr by {}:",
        setup.describe(),
        args.episodes,
        args.seed,
        yardstick.label()
    );
    println!(
        "{:>8} {:>16} {:>20} {:>12}",
        "min_ddr", "best policy", "headline (s)", "pooled"
    );
    for (i, r) in rows.iter().enumerate() {
        println!(
            "{:>8} {:>16} {:>20} {:>11.1}%{}",
            r.min_ddr,
            r.best_policy,
            r.headline.display(),
            r.pooled_share * 100.0,
            if i == best { " *" } else { "" }
        );
    }
    if args.dry_run {
        return Ok(());
    }
    let path = setup
        .spec
        .source
        .clone()
        .context("the scenario was not read from a file")?;
    if path.starts_with(&args.world.data) {
        data::ensure_writable(&args.world.data, "tune-pairing")?;
    }
    let text = std::fs::read_to_string(&path)?;
    let updated = scenario::with_pairing_sweep(&text, rows[best].min_ddr, &command, &rows)?;
    ScenarioSpec::parse(&setup.spec.name, &updated)
        .context("the updated scenario file does not parse (not written)")?;
    std::fs::write(&path, updated).with_context(|| format!("cannot write {}", path.display()))?;
    println!(
        "wrote min_ddr = {} and the sweep into {}",
        rows[best].min_ddr,
        path.display()
    );
    Ok(())
}

pub fn tune(args: TuneArgs) -> Result<()> {
    let w = &args.world;
    let setup = w.setup()?;
    let (pools, waits) = (
        &experiment::RULE_GRID_MIN_PAIRS,
        &experiment::RULE_GRID_MAX_INTERVAL_S,
    );
    let bar = progress_bar(
        args.episodes,
        &format!("tuning {} grid points", pools.len() * waits.len()),
    );
    let yardstick = Yardstick::for_drain(setup.spec.drain);
    let mode = setup.world.params.mode;
    let ranked = experiment::tune_rule(
        &setup,
        pools,
        waits,
        args.episodes,
        args.seed,
        yardstick,
        Some(&|n| bar.inc(n)),
    )?;
    bar.finish_and_clear();
    println!(
        "{} · {} training episodes · seed {} — best 10 of {} by {}:",
        setup.describe(),
        args.episodes,
        args.seed,
        ranked.len(),
        yardstick.label()
    );
    println!(
        "{:>9} {:>15} {:>24} {:>24} {:>20}",
        "min_pairs",
        "max_interval_s",
        "avg total waiting (s)",
        "all requests (s)",
        "avg matching (s)"
    );
    for (t, s) in ranked.iter().take(10) {
        println!(
            "{:>9} {:>15} {:>24} {:>24} {:>20}",
            t.min_pairs,
            t.max_interval_s,
            s.avg_total_waiting_s.display(),
            s.avg_wait_drained_s.display(),
            s.avg_matching_s.display()
        );
    }
    let (best, summary) = &ranked[0];
    let tuned = TunedRule {
        mode,
        thresholds: *best,
        avg_total_waiting_s: summary.avg_total_waiting_s.mean,
        tuned_with: format!(
            "ridematch tune-rule --scenario {} --mode {} --episodes {} --seed {} (training seeds; {}; grid min_pairs {:?} × max_interval_s {:?})",
            w.scenario,
            mode.as_str(),
            args.episodes,
            args.seed,
            setup.describe(),
            pools,
            waits
        ),
    };
    let scenario_name = (setup.spec.name != "paper").then_some(setup.spec.name.as_str());
    let out = match &args.out {
        Some(out) => out.clone(),
        None => {
            data::ensure_writable(&w.data, "tune-rule without --out")?;
            policy::tuned_rule_path(&w.data, mode, scenario_name)
        }
    };
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&out, serde_json::to_string_pretty(&tuned)? + "\n")?;
    println!(
        "wrote {} (rule:{},{})",
        out.display(),
        best.min_pairs,
        best.max_interval_s
    );
    Ok(())
}
