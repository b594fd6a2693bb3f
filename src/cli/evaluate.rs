//! `ridematch evaluate`: the paper's metrics of a recorded bag, and replays of its demand.

use anyhow::{Context, Result};
use clap::Args;
use ridematch::data::{self};
use ridematch::sim::metrics::Yardstick;
use std::path::PathBuf;

#[derive(Args)]
pub struct EvaluateArgs {
    /// Bag directory (or its .mcap file).
    #[arg(long)]
    pub bag: PathBuf,
    /// Also run the recorded demand and supply through this policy in-process (repeatable).
    #[arg(long = "replay-policy")]
    pub replay_policies: Vec<String>,
    /// Learned replay policies sample their actions.
    #[arg(long)]
    pub sample: bool,
    /// Evaluate a bag that is cut short, damaged, incomplete or without valid metadata (what it
    /// holds; each problem is reported) instead of refusing it.
    #[arg(long)]
    pub allow_partial: bool,
    /// Also write one CSV row per recorded request: times of request, match, pickup, drop-off
    /// or cancellation (simulated seconds), driver, pooled partner, planned pickup and detour.
    #[arg(long, value_name = "FILE")]
    pub requests_csv: Option<PathBuf>,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

pub fn evaluate(args: EvaluateArgs) -> Result<()> {
    use ridematch::eval::replay::{request_rows, BagEvaluation};
    let mut evaluation = BagEvaluation::open(&args.bag)?;
    if let Some(path) = &args.requests_csv {
        let rows = request_rows(&evaluation.recording)?;
        let mut w = csv::Writer::from_path(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        for row in &rows {
            w.serialize(row)?;
        }
        w.flush()?;
        eprintln!("wrote {} requests to {}", rows.len(), path.display());
    }
    evaluation.check(args.allow_partial)?;
    for p in &evaluation.problems {
        eprintln!("warning: {p}; evaluating what the bag holds");
    }
    evaluation.evaluate(&args.replay_policies, args.sample, &args.data)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&evaluation.to_json()?)?);
        return Ok(());
    }
    let rec = &evaluation.recording;
    let e = rec.episode()?;
    println!(
        "{} · run {} · ride-{} · seed {} · {} ticks{}",
        args.bag.display(),
        e.run_id,
        e.mode,
        e.seed,
        rec.end_tick()?,
        if rec.complete() { "" } else { " (incomplete)" }
    );
    print!(
        "{}",
        ridematch::eval::report::paper_table(
            rec.mode()?,
            &evaluation.results,
            Yardstick::for_drain(e.drain)
        )
    );
    Ok(())
}
