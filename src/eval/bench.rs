//! `ridematch bench`: throughput of the simulator and solve times of the matchers, optionally side
//! by side with SciPy's `linear_sum_assignment` and networkx's `max_weight_matching` run by
//! `tests/python/bench_reference.py` on the *same* instances (written to `--instances`).

use crate::data::CityData;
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

/// What `ridematch bench` measures and where it writes its instances.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// The data directory (or `embedded`).
    pub data: PathBuf,
    /// Episodes per simulator measurement (single thread).
    pub episodes: u64,
    /// Repetitions per solver measurement (the median is reported).
    pub repeats: usize,
    /// Directory the benchmark instances are written to (for the Python reference).
    pub instances: PathBuf,
    /// The Python interpreter of the reference (SciPy, networkx), if any.
    pub reference: Option<PathBuf>,
    /// Skip the simulator part.
    pub solvers_only: bool,
}

/// Everything one benchmark run measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// Seconds to build the all-pairs distance table, and to read it back from the disk cache.
    pub table_build_s: f64,
    pub table_cached_s: f64,
    pub sim: Vec<SimMeasurement>,
    pub solve: Vec<SolveMeasurement>,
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

/// Environment steps per second of [`crate::rl::vec_env::VecEnv`] (`num_envs` environments
/// stepped in parallel, as `train` steps them) under uniformly random actions, over `vec_steps`
/// vector steps: the yardstick of the Python package's vector environment, which steps the same
/// MDP.
pub fn vec_env_steps_per_s(
    setup: std::sync::Arc<Setup>,
    num_envs: usize,
    vec_steps: u64,
    seed: u64,
) -> Result<f64> {
    use crate::rl::env::{RewardConfig, RewardTarget};
    ensure!(num_envs > 0 && vec_steps > 0, "nothing to measure");
    let reward = RewardConfig {
        target: RewardTarget::for_drain(setup.spec.drain),
        ..RewardConfig::default()
    };
    let scales = setup.obs_scales();
    let mut envs = crate::rl::vec_env::VecEnv::new(setup, reward, scales, num_envs, seed)?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let start = Instant::now();
    for _ in 0..vec_steps {
        let actions: Vec<bool> = (0..num_envs).map(|_| rng.random_bool(0.5)).collect();
        envs.step(&actions)?;
    }
    Ok((vec_steps * num_envs as u64) as f64 / start.elapsed().as_secs_f64())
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

/// The whole benchmark, phase by phase; `say` hears one line per measurement as it is taken.
pub fn run(cfg: &BenchConfig, say: &mut dyn FnMut(String)) -> Result<BenchReport> {
    ensure!(
        cfg.repeats > 0 && cfg.episodes > 0,
        "--repeats and --episodes must be positive"
    );
    let data = CityData::load(&cfg.data)?;
    let (net, table_build_s, table_cached_s) = distance_table(&data, say)?;
    let sim = if cfg.solvers_only {
        Vec::new()
    } else {
        simulator(&data, cfg.episodes, say)?
    };
    std::fs::create_dir_all(&cfg.instances)?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2024);
    let mut index = Vec::new();
    let mut solve = assignments(&net, &mut rng, cfg, &mut index)?;
    solve.extend(pairings(&net, &mut rng, cfg, &mut index, say)?);
    std::fs::write(
        cfg.instances.join("index.json"),
        serde_json::to_string_pretty(&index)?,
    )?;
    if let Some(python) = &cfg.reference {
        solve.extend(python_reference(python, cfg)?);
    }
    Ok(BenchReport {
        table_build_s,
        table_cached_s,
        sim,
        solve,
    })
}

/// Builds the distance table, then reads it back from a fresh disk cache (what every later
/// process pays instead); seconds of both.
fn distance_table(data: &CityData, say: &mut dyn FnMut(String)) -> Result<(RoadNetwork, f64, f64)> {
    let t0 = Instant::now();
    let net = RoadNetwork::new(data)?;
    let table_s = t0.elapsed().as_secs_f64();
    say(format!(
        "distance table: {} nodes, {:.1} MB, built in {:.2} s ({} rayon threads)",
        net.node_count(),
        net.table_bytes() as f64 / 1e6,
        table_s,
        rayon::current_num_threads()
    ));
    let cache = std::env::temp_dir().join(format!("ridematch-bench-cache.{}", std::process::id()));
    RoadNetwork::cached(data, &cache)?;
    let t0 = Instant::now();
    let cached = RoadNetwork::cached(data, &cache)?;
    let cached_s = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&cache);
    ensure!(
        cached.distance_m(0, (cached.node_count() - 1) as u32)
            == net.distance_m(0, (net.node_count() - 1) as u32),
        "the cached distance table differs from the built one"
    );
    say(format!(
        "distance table read back from the cache in {cached_s:.3} s"
    ));
    Ok((net, table_s, cached_s))
}

/// Simulator ticks/s in both modes: first-dispatch, a fixed interval, and the same with a
/// hypothetical match every tick.
fn simulator(
    data: &CityData,
    episodes: u64,
    say: &mut dyn FnMut(String),
) -> Result<Vec<SimMeasurement>> {
    let mut sims = Vec::new();
    for mode in [Mode::Hailing, Mode::Pooling] {
        let setup = Setup::default_for(data, mode)?;
        let fixed = if mode == Mode::Hailing { 15 } else { 20 };
        for (spec, hyp) in [
            (PolicySpec::FirstDispatch, false),
            (PolicySpec::Fixed(fixed), false),
            (PolicySpec::Fixed(fixed), true),
        ] {
            let m = sim_ticks_per_s(&setup, &spec, episodes, hyp)?;
            say(format!(
                "sim {:<8} {:<15} hypothetical match every tick: {:<5} {:>10.0} ticks/s",
                mode.as_str(),
                m.policy,
                hyp,
                m.ticks_per_s
            ));
            sims.push(m);
        }
    }
    Ok(sims)
}

/// The median of `repeats` timed runs of `solve` (ms) and the objective of the last.
fn timed(repeats: usize, mut solve: impl FnMut() -> Result<f64>) -> Result<(f64, f64)> {
    let mut times = Vec::with_capacity(repeats);
    let mut objective = 0.0;
    for _ in 0..repeats {
        let t = Instant::now();
        objective = solve()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok((median_ms(times), objective))
}

/// Assignment instances on random road nodes: ours, and pathfinding's Kuhn–Munkres where it
/// finishes in reasonable time.
fn assignments(
    net: &RoadNetwork,
    rng: &mut Xoshiro256PlusPlus,
    cfg: &BenchConfig,
    index: &mut Vec<serde_json::Value>,
) -> Result<Vec<SolveMeasurement>> {
    let speed = MatchParams::new(Mode::Hailing).speed_mps;
    let mut solves = Vec::new();
    for (rows, cols) in [(50usize, 300usize), (200, 1000), (2000, 2000)] {
        let req = random_nodes(rng, net, rows);
        let drv = random_nodes(rng, net, cols);
        let cost: Vec<f64> = req
            .iter()
            .flat_map(|&r| drv.iter().map(move |&d| (d, r)))
            .map(|(d, r)| net.distance_m(d, r) / speed)
            .collect();
        let name = format!("assign_{rows}x{cols}");
        write_f64(&cfg.instances.join(format!("{name}.f64")), &cost)?;
        index.push(
            serde_json::json!({"kind": "assignment", "name": name, "rows": rows, "cols": cols}),
        );
        let (median_ms, objective) = timed(cfg.repeats, || {
            let pairs = min_cost_assignment(rows, cols, &cost)?;
            Ok(pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum())
        })?;
        solves.push(SolveMeasurement {
            instance: name.clone(),
            solver: "ridematch (lap)".into(),
            median_ms,
            objective,
        });
        // pathfinding's Kuhn–Munkres on integer milliseconds, for reference (maximises, so negate).
        if rows * cols <= 200 * 1000 {
            let weights = pathfinding::matrix::Matrix::from_vec(
                rows,
                cols,
                cost.iter().map(|c| -(c * 1000.0).round() as i64).collect(),
            )?;
            let (median_ms, objective) = timed(cfg.repeats, || {
                let (total, _) = pathfinding::kuhn_munkres::kuhn_munkres(&weights);
                Ok(-total as f64 / 1000.0)
            })?;
            solves.push(SolveMeasurement {
                instance: name,
                solver: "pathfinding kuhn_munkres".into(),
                median_ms,
                objective,
            });
        }
    }
    Ok(solves)
}

/// Pairing instances: random trips, their feasible pairs, the maximum-DDR matching.
fn pairings(
    net: &RoadNetwork,
    rng: &mut Xoshiro256PlusPlus,
    cfg: &BenchConfig,
    index: &mut Vec<serde_json::Value>,
    say: &mut dyn FnMut(String),
) -> Result<Vec<SolveMeasurement>> {
    let mut solves = Vec::new();
    for n in [100usize, 1000] {
        let o = random_nodes(rng, net, n);
        let d = random_nodes(rng, net, n);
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
        write_f64(&cfg.instances.join(format!("{name}.f64")), &edges)?;
        index.push(serde_json::json!({"kind": "pairing", "name": name, "vertices": n, "edges": candidates.len()}));
        let (median_ms, objective) = timed(cfg.repeats, || {
            let chosen = pairing::max_ddr_pairing(&candidates);
            Ok(chosen
                .iter()
                .map(|p| (p.ddr * pairing::DDR_WEIGHT_SCALE).round())
                .sum())
        })?;
        say(format!(
            "pairing {n} requests: {} feasible pairs enumerated in {enum_ms:.1} ms",
            candidates.len()
        ));
        solves.push(SolveMeasurement {
            instance: name,
            solver: "ridematch (mwmatching)".into(),
            median_ms,
            objective,
        });
    }
    Ok(solves)
}

/// SciPy and networkx on the same instance files, run by `python`.
fn python_reference(python: &Path, cfg: &BenchConfig) -> Result<Vec<SolveMeasurement>> {
    // The reference script is built in, so an installed binary benchmarks from anywhere.
    let script = cfg.instances.join("bench_reference.py");
    std::fs::write(&script, REFERENCE_SCRIPT)
        .with_context(|| format!("cannot write {}", script.display()))?;
    let out = std::process::Command::new(python)
        .arg(&script)
        .arg(&cfg.instances)
        .arg(cfg.repeats.to_string())
        .output()
        .with_context(|| format!("cannot run {}", python.display()))?;
    ensure!(
        out.status.success(),
        "reference benchmark failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(
        serde_json::from_slice::<Vec<serde_json::Value>>(&out.stdout)?
            .into_iter()
            .map(|v| SolveMeasurement {
                instance: v["instance"].as_str().unwrap_or_default().into(),
                solver: v["solver"].as_str().unwrap_or_default().into(),
                median_ms: v["median_ms"].as_f64().unwrap_or(f64::NAN),
                objective: v["objective"].as_f64().unwrap_or(f64::NAN),
            })
            .collect(),
    )
}
