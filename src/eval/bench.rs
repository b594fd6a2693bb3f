//! `ridematch bench`: throughput of the simulator and solve times of the matchers, optionally side
//! by side with SciPy's `linear_sum_assignment` and networkx's `max_weight_matching` run by
//! `tests/python/bench_reference.py` on the *same* instances (written to `--instances`).

use crate::data::{self, CityData};
use crate::matching::{min_cost_assignment, pairing, MatchParams, Mode};
use crate::policy::{PolicySpec, TimingPolicy};
use crate::sim::city::{NodeId, RoadNetwork};
use crate::sim::scenario::{episode_seed, SeedPurpose, Setup};
use anyhow::{ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The Python reference (SciPy's `linear_sum_assignment`, networkx's `max_weight_matching`).
const REFERENCE_SCRIPT: &str = include_str!("../../tests/python/bench_reference.py");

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

#[derive(Debug, Clone, Serialize)]
pub struct SimMeasurement {
    pub mode: Mode,
    pub policy: String,
    pub hypothetical_every_tick: bool,
    pub ticks: u64,
    pub ticks_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SolveMeasurement {
    pub instance: String,
    pub solver: String,
    pub median_ms: f64,
    pub objective: f64,
}

fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

/// Single-threaded ticks/s of whole episodes; with `hypothetical`, a batch on the current pools is
/// also solved every tick (what PBRS's potential costs).
pub fn sim_ticks_per_s(
    setup: &Setup,
    spec: &PolicySpec,
    episodes: u64,
    hypothetical: bool,
) -> Result<SimMeasurement> {
    let scenarios: Vec<_> = (0..episodes)
        .map(|i| setup.scenario(episode_seed(SeedPurpose::Training, 7, i)))
        .collect();
    let mut ticks = 0u64;
    let start = Instant::now();
    for scenario in scenarios {
        let mut policy: Box<dyn TimingPolicy> = spec.build();
        let mut world = setup.world(scenario);
        while !world.is_done() {
            let obs = world.begin_tick_previewed(hypothetical || policy.wants_preview())?;
            world.act(policy.decide(&obs))?;
            world.end_tick();
            ticks += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(SimMeasurement {
        mode: setup.world.params.mode,
        policy: spec.name(),
        hypothetical_every_tick: hypothetical,
        ticks,
        ticks_per_s: ticks as f64 / secs,
    })
}

/// Random road nodes (deterministic).
fn random_nodes(rng: &mut Xoshiro256PlusPlus, net: &RoadNetwork, n: usize) -> Vec<NodeId> {
    (0..n)
        .map(|_| rng.random_range(0..net.node_count() as u32))
        .collect()
}

/// Writes a row-major f64 matrix as little-endian bytes.
fn write_f64(path: &Path, values: &[f64]) -> Result<()> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

pub fn run(args: &BenchArgs) -> Result<()> {
    ensure!(
        args.repeats > 0 && args.episodes > 0,
        "--repeats and --episodes must be positive"
    );
    let data = CityData::load(&args.data)?;
    let t0 = Instant::now();
    let net = RoadNetwork::new(&data)?;
    let table_s = t0.elapsed().as_secs_f64();
    println!(
        "distance table: {} nodes, {:.1} MB, built in {:.2} s ({} rayon threads)",
        net.node_count(),
        net.table_bytes() as f64 / 1e6,
        table_s,
        rayon::current_num_threads()
    );
    // What every later process pays instead: the same table read back from the on-disk cache.
    let cache = std::env::temp_dir().join(format!("ridematch-bench-cache.{}", std::process::id()));
    RoadNetwork::cached(&data, &cache)?;
    let t0 = Instant::now();
    let cached = RoadNetwork::cached(&data, &cache)?;
    let cached_s = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&cache);
    ensure!(
        cached.distance_m(0, (cached.node_count() - 1) as u32)
            == net.distance_m(0, (net.node_count() - 1) as u32),
        "the cached distance table differs from the built one"
    );
    println!("distance table read back from the cache in {cached_s:.3} s");

    let mut sims = Vec::new();
    if !args.solvers_only {
        for mode in [Mode::Hailing, Mode::Pooling] {
            let setup = Setup::default_for(&data, mode)?;
            let fixed = if mode == Mode::Hailing { 15 } else { 20 };
            for (spec, hyp) in [
                (PolicySpec::FirstDispatch, false),
                (PolicySpec::Fixed(fixed), false),
                (PolicySpec::Fixed(fixed), true),
            ] {
                let m = sim_ticks_per_s(&setup, &spec, args.episodes, hyp)?;
                println!(
                    "sim {:<8} {:<15} hypothetical match every tick: {:<5} {:>10.0} ticks/s",
                    mode.as_str(),
                    m.policy,
                    hyp,
                    m.ticks_per_s
                );
                sims.push(m);
            }
        }
    }

    std::fs::create_dir_all(&args.instances)?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2024);
    let speed = MatchParams::new(Mode::Hailing).speed_mps;
    let mut solves = Vec::new();
    let mut index = Vec::new();
    for (rows, cols) in [(50usize, 300usize), (200, 1000), (2000, 2000)] {
        let req = random_nodes(&mut rng, &net, rows);
        let drv = random_nodes(&mut rng, &net, cols);
        let cost: Vec<f64> = req
            .iter()
            .flat_map(|&r| drv.iter().map(move |&d| (d, r)))
            .map(|(d, r)| net.distance_m(d, r) / speed)
            .collect();
        let name = format!("assign_{rows}x{cols}");
        write_f64(&args.instances.join(format!("{name}.f64")), &cost)?;
        index.push(
            serde_json::json!({"kind": "assignment", "name": name, "rows": rows, "cols": cols}),
        );
        let mut times = Vec::new();
        let mut objective = 0.0;
        for _ in 0..args.repeats {
            let t = Instant::now();
            let pairs = min_cost_assignment(rows, cols, &cost)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            objective = pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum();
        }
        solves.push(SolveMeasurement {
            instance: name.clone(),
            solver: "ridematch (lap)".into(),
            median_ms: median_ms(times),
            objective,
        });
        // pathfinding's Kuhn–Munkres on integer milliseconds, for reference (maximises, so negate).
        if rows * cols <= 200 * 1000 {
            let weights = pathfinding::matrix::Matrix::from_vec(
                rows,
                cols,
                cost.iter().map(|c| -(c * 1000.0).round() as i64).collect(),
            )?;
            let mut times = Vec::new();
            let mut objective = 0.0;
            for _ in 0..args.repeats {
                let t = Instant::now();
                let (total, _) = pathfinding::kuhn_munkres::kuhn_munkres(&weights);
                times.push(t.elapsed().as_secs_f64() * 1e3);
                objective = -total as f64 / 1000.0;
            }
            solves.push(SolveMeasurement {
                instance: name,
                solver: "pathfinding kuhn_munkres".into(),
                median_ms: median_ms(times),
                objective,
            });
        }
    }
    for n in [100usize, 1000] {
        let o = random_nodes(&mut rng, &net, n);
        let d = random_nodes(&mut rng, &net, n);
        let trips: Vec<(NodeId, NodeId)> = o.into_iter().zip(d).collect();
        let dist = |a: &NodeId, b: &NodeId| net.distance_m(*a, *b);
        let name = format!("pair_{n}");
        let t = Instant::now();
        let candidates = pairing::feasible_pairs(&trips, &dist, crate::matching::DEFAULT_MIN_DDR);
        let enum_ms = t.elapsed().as_secs_f64() * 1e3;
        let edges: Vec<f64> = candidates
            .iter()
            .flat_map(|p| {
                [
                    p.first as f64,
                    p.second as f64,
                    (p.ddr * pairing::DDR_WEIGHT_SCALE).round(),
                ]
            })
            .collect();
        write_f64(&args.instances.join(format!("{name}.f64")), &edges)?;
        index.push(serde_json::json!({"kind": "pairing", "name": name, "vertices": n, "edges": candidates.len()}));
        let mut times = Vec::new();
        let mut objective = 0.0;
        for _ in 0..args.repeats {
            let t = Instant::now();
            let chosen = pairing::max_ddr_pairing(&candidates);
            times.push(t.elapsed().as_secs_f64() * 1e3);
            objective = chosen
                .iter()
                .map(|p| (p.ddr * pairing::DDR_WEIGHT_SCALE).round())
                .sum();
        }
        println!(
            "pairing {n} requests: {} feasible pairs enumerated in {enum_ms:.1} ms",
            candidates.len()
        );
        solves.push(SolveMeasurement {
            instance: name,
            solver: "ridematch (mwmatching)".into(),
            median_ms: median_ms(times),
            objective,
        });
    }
    std::fs::write(
        args.instances.join("index.json"),
        serde_json::to_string_pretty(&index)?,
    )?;

    if let Some(python) = &args.reference {
        // The reference script is built in, so an installed binary benchmarks from anywhere.
        let script = args.instances.join("bench_reference.py");
        std::fs::write(&script, REFERENCE_SCRIPT)
            .with_context(|| format!("cannot write {}", script.display()))?;
        let out = std::process::Command::new(python)
            .arg(&script)
            .arg(&args.instances)
            .arg(args.repeats.to_string())
            .output()
            .with_context(|| format!("cannot run {}", python.display()))?;
        ensure!(
            out.status.success(),
            "reference benchmark failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let reference: Vec<SolveMeasurement> =
            serde_json::from_slice::<Vec<serde_json::Value>>(&out.stdout)?
                .into_iter()
                .map(|v| SolveMeasurement {
                    instance: v["instance"].as_str().unwrap_or_default().into(),
                    solver: v["solver"].as_str().unwrap_or_default().into(),
                    median_ms: v["median_ms"].as_f64().unwrap_or(f64::NAN),
                    objective: v["objective"].as_f64().unwrap_or(f64::NAN),
                })
                .collect();
        solves.extend(reference);
    }
    println!(
        "\n{:<16} {:<28} {:>12} {:>18} {:>12}",
        "instance", "solver", "median ms", "objective", "vs ridematch"
    );
    for s in &solves {
        let ours = solves
            .iter()
            .find(|o| o.instance == s.instance && o.solver.starts_with("ridematch"));
        let ratio = ours.map_or(f64::NAN, |o| s.median_ms / o.median_ms);
        println!(
            "{:<16} {:<28} {:>12.3} {:>18.3} {:>11.2}×",
            s.instance, s.solver, s.median_ms, s.objective, ratio
        );
    }
    if let Some(path) = &args.json {
        std::fs::write(
            path,
            serde_json::to_string_pretty(
                &serde_json::json!({"table_build_s": table_s, "table_cached_s": cached_s, "sim": sims, "solve": solves}),
            )?,
        )?;
    }
    Ok(())
}
