//! `ridematch evaluate`: the paper's metrics of a recorded bag, and replays of its demand.

use anyhow::{Context, Result};
use clap::Args;
use ridematch::data::{self};
use ridematch::eval::experiment;
use ridematch::policy::PolicySpec;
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
    use ridematch::eval::replay::{replay, request_rows, Recording};
    let contents = ridematch::bag::read_bag(&args.bag)?;
    let mut problems = ridematch::bag::metadata_problems(&args.bag, &contents);
    let rec = Recording::from_contents(contents);
    if let Some(path) = &args.requests_csv {
        let rows = request_rows(&rec)?;
        let mut w = csv::Writer::from_path(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        for row in &rows {
            w.serialize(row)?;
        }
        w.flush()?;
        eprintln!("wrote {} requests to {}", rows.len(), path.display());
    }
    if let Some(why) = &rec.truncated {
        problems.push(format!("the bag is cut short ({why})"));
    }
    if rec.undecodable > 0 {
        problems.push(format!(
            "{} messages did not decode (first: {})",
            rec.undecodable,
            rec.first_decode_error.as_deref().unwrap_or("?")
        ));
    }
    if rec.episode.is_some() && !rec.complete() {
        problems.push("the recording ends before the episode's last tick".into());
    }
    for (first, last) in rec.gaps() {
        problems.push(format!(
            "ticks {first}–{last} are missing ({} ticks: the recorder was away and rejoined)",
            last - first + 1
        ));
    }
    if !problems.is_empty() {
        if !args.allow_partial {
            anyhow::bail!(
                "{} is not a complete, intact bag:\n  {}\n(--allow-partial evaluates what it holds)",
                args.bag.display(),
                problems.join("\n  ")
            );
        }
        for p in &problems {
            eprintln!("warning: {p}; evaluating what the bag holds");
        }
    }
    let mode = rec.mode()?;
    let recorded = rec.metrics()?;
    let name = format!("{} (recorded)", rec.policy().unwrap_or("unknown policy"));
    let mut results = vec![experiment::PolicyResult {
        policy: name,
        summary: ridematch::sim::metrics::Summary::of(std::slice::from_ref(&recorded)),
        episodes: vec![recorded.clone()],
    }];
    let specs: Vec<PolicySpec> = args
        .replay_policies
        .iter()
        .map(|p| PolicySpec::parse(p, mode, &args.data).map(|s| s.sampling(args.sample)))
        .collect::<Result<_>>()?;
    if !specs.is_empty() {
        results.extend(replay(&rec, &args.data, &specs)?);
    }
    let e = rec.episode()?;
    if args.json {
        let rows: Vec<_> = results
            .iter()
            .map(|r| serde_json::json!({ "policy": r.policy, "metrics": r.episodes[0] }))
            .collect();
        let out = serde_json::json!({
            "bag": args.bag,
            "run_id": e.run_id,
            "mode": e.mode,
            "seed": e.seed,
            "complete": rec.complete(),
            "truncated": rec.truncated,
            "gaps": rec.gaps(),
            "undecodable": rec.undecodable,
            "results": rows,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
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
                mode,
                &results,
                Yardstick::for_drain(rec.episode()?.drain)
            )
        );
    }
    Ok(())
}
