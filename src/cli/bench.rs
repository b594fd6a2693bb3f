//! `ridematch bench`: simulator throughput and matcher solve times, optionally side by side with
//! the Python reference (SciPy, networkx) on the same instances.

use anyhow::Result;
use ridematch::data;
use ridematch::eval::bench::{self, BenchConfig};
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
    /// Episodes per simulator measurement (single thread).
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    /// Repetitions per solver measurement (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Directory the benchmark instances are written to (for the Python reference).
    #[arg(long, default_value = "target/bench-instances")]
    pub instances: PathBuf,
    /// Also run the Python reference (SciPy, networkx) with this interpreter and print ratios.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Skip the simulator part.
    #[arg(long)]
    pub solvers_only: bool,
    /// Write all measurements as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: BenchArgs) -> Result<()> {
    let cfg = BenchConfig {
        data: args.data,
        episodes: args.episodes,
        repeats: args.repeats,
        instances: args.instances,
        reference: args.reference,
        solvers_only: args.solvers_only,
    };
    let report = bench::run(&cfg, &mut |line| println!("{line}"))?;
    println!(
        "\n{:<16} {:<28} {:>12} {:>18} {:>12}",
        "instance", "solver", "median ms", "objective", "vs ridematch"
    );
    for s in &report.solve {
        let ours = report
            .solve
            .iter()
            .find(|o| o.instance == s.instance && o.solver.starts_with("ridematch"));
        let ratio = ours.map_or(f64::NAN, |o| s.median_ms / o.median_ms);
        println!(
            "{:<16} {:<28} {:>12.3} {:>18.3} {:>11.2}×",
            s.instance, s.solver, s.median_ms, s.objective, ratio
        );
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}
