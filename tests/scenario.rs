//! Scenario files, warm-up, drain, the drained headline metric, per-rider f_pick and exact world
//! clones.

mod common;

use ridematch::eval::experiment::{compare, run_episode};
use ridematch::matching::{solve_batch, MatchParams, Mode, PickupCost};
use ridematch::policy::Observation;
use ridematch::policy::{PolicySpec, TimingPolicy};
use ridematch::sim::demand::{RateShape, ScenarioConfig, Shock};
use ridematch::sim::metrics::MeanCi;
use ridematch::sim::scenario::{episode_seed, Sampled, ScenarioSpec, SeedPurpose, Setup};
use ridematch::sim::world::WorldConfig;

fn shipped(name: &str) -> ScenarioSpec {
    ScenarioSpec::load(name, &common::data_dir()).unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

fn setup_of(spec: &ScenarioSpec, mode: Mode) -> Setup {
    let (data, _) = common::manhattan();
    Setup::from_spec(data, spec.clone(), spec.world(Some(mode))).unwrap()
}

/// The `simulate --json` summaries of the previous main (before scenario files), committed under
/// tests/fixtures: paper.toml must give exactly these numbers, hailing as is and pooling with the
/// per-vehicle pickup cost that main computed.
#[test]
fn paper_toml_reproduces_the_previous_tables_bit_for_bit() {
    for (mode, fixture, pickup) in [
        (Mode::Hailing, "paper-hailing-v1.json", PickupCost::PerRider),
        (
            Mode::Pooling,
            "paper-pooling-v1.json",
            PickupCost::PerVehicle,
        ),
    ] {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("tests/fixtures").join(fixture);
        let old: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let mut spec = shipped("paper");
        spec.pickup_cost = pickup;
        let setup = setup_of(&spec, mode);
        let names: Vec<String> = old["results"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["policy"].as_str().unwrap().to_string())
            .collect();
        let specs: Vec<PolicySpec> = names
            .iter()
            .map(|n| {
                let spec = match n.as_str() {
                    n if n.starts_with("rule:") => n.to_string(),
                    // The policies shipped when the fixtures were written (since replaced by the
                    // day-trained ones), committed with their runs.
                    n if n.starts_with("ppo:") => format!(
                        "ppo:{}",
                        root.join(match mode {
                            Mode::Hailing =>
                                "runs/hailing-nopbrs-r1e5-s10/checkpoints/final.safetensors",
                            Mode::Pooling =>
                                "runs/pooling-pbrs-tc-r1e5-s10/checkpoints/final.safetensors",
                        })
                        .display()
                    ),
                    n => n.to_string(),
                };
                PolicySpec::parse(&spec, mode, &common::data_dir()).unwrap()
            })
            .collect();
        let episodes = old["episodes"].as_u64().unwrap();
        let new = compare(
            &setup,
            &specs,
            episodes,
            SeedPurpose::Evaluation,
            old["seed"].as_u64().unwrap(),
            None,
        )
        .unwrap();
        for (r, o) in new.iter().zip(old["results"].as_array().unwrap()) {
            // Through the same text form as the fixture (serde_json's float parsing is not exact,
            // so both sides take the same path; equal doubles print identically).
            let now: serde_json::Value =
                serde_json::from_str(&serde_json::to_string(&r.summary).unwrap()).unwrap();
            for (field, value) in o["summary"].as_object().unwrap() {
                assert_eq!(&now[field], value, "{fixture}: {} {field}", r.policy);
            }
        }
    }
}

#[test]
fn shipped_scenarios_parse_and_day_varies_per_episode() {
    let paper = shipped("paper");
    assert!(paper.is_fixed());
    assert_eq!(
        paper.resolve(1),
        ScenarioConfig {
            cancel_penalty_s: 300.0,
            ..ScenarioConfig::default()
        }
    );
    let day = shipped("day");
    assert!(
        !day.is_fixed() && day.drain && day.warmup_s > 0 && day.rates == RateShape::Interpolated
    );
    let configs: Vec<ScenarioConfig> = (0..200)
        .map(|i| day.resolve(episode_seed(SeedPurpose::Evaluation, 1, i)))
        .collect();
    // Deterministic per seed, different across seeds, within the file's ranges.
    assert_eq!(
        configs[7],
        day.resolve(episode_seed(SeedPurpose::Evaluation, 1, 7))
    );
    let weekdays: std::collections::BTreeSet<u8> = configs.iter().map(|c| c.weekday).collect();
    assert_eq!(weekdays.len(), 5);
    assert!(configs
        .iter()
        .all(|c| (7 * 3600..=22 * 3600).contains(&c.start_s)));
    assert!(configs
        .iter()
        .all(|c| (0.8..=1.5).contains(&c.supply_scale)));
    let (early, late) = (
        configs.iter().filter(|c| c.start_s < 10 * 3600).count(),
        configs.iter().filter(|c| c.start_s > 19 * 3600).count(),
    );
    assert!(
        early > 20 && late > 20,
        "starts spread over the day: {early} before 10:00, {late} after 19:00"
    );
    let shock = shipped("shock");
    assert_eq!(shock.shocks.len(), 1);
    let starts: std::collections::BTreeSet<u32> = (0..50)
        .map(|i| shock.resolve(i).shocks[0].start_s)
        .collect();
    assert!(starts.len() > 10 && starts.iter().all(|&s| s <= 300));
}

#[test]
fn bad_scenario_files_fail_naming_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(ScenarioSpec::locate("paper", &common::data_dir())).unwrap();
    let cases: [(&str, String, &str); 6] = [
        (
            "unknown-field",
            format!("{base}\nsurge = 2\n"),
            "unknown field `surge`",
        ),
        (
            "reversed",
            base.replace(
                "supply_scale = 1.0",
                "supply_scale = { from = 1.5, to = 0.8 }",
            ),
            "field `supply_scale`: range reversed",
        ),
        (
            "weekday",
            base.replace("[\"wed\"]", "[\"sun\"]"),
            "field `weekdays`",
        ),
        (
            "start",
            base.replace("\"08:30\"", "\"8h30\""),
            "field `start`",
        ),
        (
            "ddr",
            base.replace("min_ddr = 0.5", "min_ddr = 1.5"),
            "field `min_ddr`",
        ),
        (
            "zone",
            format!(
                "{base}\n[[shocks]]\nzones = [999]\nstart_s = 0\nlength_s = 60\nmultiplier = 2.0\n"
            ),
            "zone 999",
        ),
    ];
    let (data, _) = common::manhattan();
    for (name, text, expected) in cases {
        let path = dir.path().join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let err = ScenarioSpec::load(path.to_str().unwrap(), &common::data_dir())
            .and_then(|s| Setup::from_spec(data, s.clone(), s.world(None)).map(|_| ()));
        let msg = format!("{:#}", err.expect_err(name));
        assert!(
            msg.contains(&format!("{name}.toml")),
            "{name}: the file is named: {msg}"
        );
        assert!(msg.contains(expected), "{name}: `{expected}` in: {msg}");
    }
    let missing = format!(
        "{:#}",
        ScenarioSpec::load("no-such-scenario", &common::data_dir()).unwrap_err()
    );
    assert!(
        missing.contains("no-such-scenario.toml") && missing.contains("paper"),
        "{missing}"
    );
}

#[test]
fn a_cloned_world_runs_on_exactly_as_the_original() {
    let setup = setup_of(&shipped("day"), Mode::Pooling);
    let seed = episode_seed(SeedPurpose::Evaluation, 1, 3);
    let mut world = setup.warmed_up_world(setup.scenario(seed)).unwrap();
    world.record_events(true);
    let policy = |o: &Observation| o.since_last_match_s >= 20;
    for _ in 0..150 {
        world.step(policy).unwrap();
    }
    world.drain_events();
    let mut clone = world.clone();
    while !world.is_done() {
        world.step(policy).unwrap();
        clone.step(policy).unwrap();
        assert_eq!(world.drain_events(), clone.drain_events());
    }
    assert!(clone.is_done());
    assert_eq!(world.metrics(), clone.metrics());
}

#[test]
fn warm_up_fills_the_pools_and_only_window_requests_are_scored() {
    let setup = setup_of(&shipped("day"), Mode::Hailing);
    let seed = episode_seed(SeedPurpose::Evaluation, 1, 0);
    let scenario = setup.scenario(seed);
    let (w0, w1) = (scenario.warmup_s, scenario.window_end());
    let in_window = scenario
        .requests
        .iter()
        .filter(|r| (w0..w1).contains(&r.t))
        .count() as u64;
    assert!(
        scenario.requests.iter().any(|r| r.t < w0) && scenario.requests.iter().any(|r| r.t >= w1),
        "warm-up and drain arrivals exist"
    );
    let mut world = setup.warmed_up_world(scenario).unwrap();
    let first = world.begin_tick();
    assert_eq!(first.t, 0, "T_t counts from the window's start");
    assert!(
        first.idle_drivers > 0 && first.since_last_match_s < 30,
        "the first scored decision sees a running world: {first:?}"
    );
    world.act(false).unwrap();
    world.end_tick();
    while !world.is_done() {
        world.step(|o| o.since_last_match_s >= 45).unwrap();
    }
    let m = world.metrics();
    assert_eq!(m.requests, in_window);
    assert_eq!(m.still_waiting, 0, "drained: every scored request ended");
    assert_eq!(m.served + m.cancelled, in_window);
    assert!(
        m.ticks > setup.spec.duration_s,
        "the drain ran past the window: {m:?}"
    );
    assert!(
        m.intervals.iter().all(|&i| i <= 45),
        "no interval counted from before the warm-up's last match"
    );
}

/// `fixed:k` until `stop_s` before the window's end, then never again.
struct StopsEarly {
    k: u32,
    stop_at: u32,
}

impl TimingPolicy for StopsEarly {
    fn name(&self) -> String {
        format!("fixed:{} until {}", self.k, self.stop_at)
    }
    fn decide(&mut self, obs: &Observation) -> bool {
        obs.t < self.stop_at && obs.since_last_match_s >= self.k
    }
}

#[test]
fn stopping_early_pays_under_the_paper_metric_but_not_under_the_drained_one() {
    let paper = shipped("paper");
    let mut drained = paper.clone();
    drained.drain = true;
    let episodes = 12;
    let mean = |spec: &ScenarioSpec,
                stop_at: u32,
                metric: fn(&ridematch::sim::metrics::EpisodeMetrics) -> f64| {
        let setup = setup_of(spec, Mode::Hailing);
        let values: Vec<f64> = (0..episodes)
            .map(|i| {
                let seed = episode_seed(SeedPurpose::Evaluation, 1, i);
                metric(
                    &run_episode(
                        &setup,
                        setup.scenario(seed),
                        seed,
                        &mut StopsEarly { k: 30, stop_at },
                    )
                    .unwrap(),
                )
            })
            .collect();
        MeanCi::of(values).mean
    };
    let per_served = |e: &ridematch::sim::metrics::EpisodeMetrics| e.avg_total_waiting_s();
    let headline = |e: &ridematch::sim::metrics::EpisodeMetrics| e.avg_wait_drained_s();
    let paper_gap = mean(&paper, 540, per_served) - mean(&paper, u32::MAX, per_served);
    let drained_gap = mean(&drained, 540, headline) - mean(&drained, u32::MAX, headline);
    eprintln!("stopping 60 s early: per served {paper_gap:+.3} s, drained {drained_gap:+.3} s");
    // Per served passenger, stopping early costs next to nothing: the requests it strands simply
    // do not count. Drained, they are followed to their cancellation and it costs a lot.
    assert!(paper_gap.abs() < 2.0, "per-served gap {paper_gap}");
    assert!(drained_gap > 20.0, "drained gap {drained_gap}");
}

#[test]
fn a_pairs_pickup_counts_both_riders_waits_or_one_per_vehicle() {
    // Points on a line: driver at 0; riders from 100 → 1100 and 150 → 1000 (they pool).
    let requests = [(100.0, 1100.0), (150.0, 1000.0)];
    let drivers = [0.0];
    let dist = |a: &f64, b: &f64| (a - b).abs();
    let mut params = MatchParams::new(Mode::Pooling);
    assert_eq!(params.pickup_cost, PickupCost::PerRider);
    let out = solve_batch(&params, &requests, &drivers, dist).unwrap();
    assert_eq!(out.dispatches.len(), 1);
    let v = params.speed_mps;
    // First rider waits 100 m of driving, the second 100 + 50 m.
    assert!(
        (out.f_pick_s - (100.0 + 150.0) / v).abs() < 1e-9,
        "{}",
        out.f_pick_s
    );
    params.pickup_cost = PickupCost::PerVehicle;
    let out = solve_batch(&params, &requests, &drivers, dist).unwrap();
    assert!((out.f_pick_s - 100.0 / v).abs() < 1e-9);
}

#[test]
fn the_world_charges_the_batch_f_pick_of_its_pickup_cost() {
    let (data, _) = common::manhattan();
    for cost in [PickupCost::PerRider, PickupCost::PerVehicle] {
        let mut world_cfg = WorldConfig::new(MatchParams::new(Mode::Pooling));
        world_cfg.params.pickup_cost = cost;
        let setup = Setup::new(data, ScenarioConfig::default(), world_cfg).unwrap();
        let mut world = setup.world(setup.scenario(5));
        let mut checked = 0;
        while !world.is_done() {
            let obs = world.begin_tick();
            let matching = obs.since_last_match_s >= 30;
            let expected = if matching {
                Some(world.hypothetical_batch().unwrap().f_pick_s)
            } else {
                None
            };
            let report = world.act(matching).unwrap();
            if let Some(f) = expected {
                assert!(
                    (report.f_pick_s - f).abs() < 1e-6 * f.max(1.0),
                    "{cost:?}: world {} vs batch {f}",
                    report.f_pick_s
                );
                checked += 1;
            }
            world.end_tick();
        }
        assert!(checked >= 19);
    }
}

#[test]
fn interpolated_rates_are_continuous_and_shocks_multiply_their_zones() {
    let (data, net) = common::manhattan();
    let world = WorldConfig::new(MatchParams::new(Mode::Hailing));
    // Expected requests in 60-s windows just before and after the 08:45 bin edge.
    let counts = |rates: RateShape, start_s: u32| {
        let config = ScenarioConfig {
            start_s,
            duration_s: 60,
            rates,
            ..ScenarioConfig::default()
        };
        ridematch::sim::demand::DemandModel::new(data, config.clone())
            .unwrap()
            .expected_counts_of(&config)
            .unwrap()
            .0
    };
    let edge = 8 * 3600 + 45 * 60;
    let jump = |shape| (counts(shape, edge) - counts(shape, edge - 60)).abs();
    assert!(
        jump(RateShape::Interpolated) < jump(RateShape::Step) / 4.0,
        "step {} vs interpolated {}",
        jump(RateShape::Step),
        jump(RateShape::Interpolated)
    );
    // A 4× shock on Midtown Center for the second half of a 10-minute window.
    let zone = 161;
    let shocked = ScenarioConfig {
        shocks: vec![Shock {
            zones: vec![zone],
            start_s: 300,
            length_s: 300,
            multiplier: 4.0,
        }],
        ..ScenarioConfig::default()
    };
    let setup = Setup::new(data, shocked, world).unwrap();
    let (mut first, mut second) = (0usize, 0usize);
    for seed in 0..40 {
        for r in setup
            .scenario(seed)
            .requests
            .iter()
            .filter(|r| net.zone_of(r.origin) == zone)
        {
            if r.t < 300 {
                first += 1;
            } else {
                second += 1;
            }
        }
    }
    let ratio = second as f64 / first as f64;
    assert!(
        (3.3..4.8).contains(&ratio),
        "shocked half / normal half = {ratio} ({second} / {first})"
    );
}

#[test]
fn command_line_flags_override_the_scenario_file() {
    let out = std::process::Command::new(common::ridematch_bin())
        .args([
            "simulate",
            "--scenario",
            "day",
            "--weekday",
            "fri",
            "--start",
            "18:00",
            "--supply-scale",
            "1.2",
            "--drain",
            "off",
        ])
        .args([
            "--warmup",
            "0",
            "--policy",
            "fixed:30",
            "--episodes",
            "2",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &v["scenario"];
    assert_eq!(
        (
            s["name"].as_str(),
            s["weekdays"][0].as_u64(),
            s["drain"].as_bool(),
            s["warmup_s"].as_u64()
        ),
        (Some("day"), Some(4), Some(false), Some(0))
    );
    assert_eq!(s["start_s"], serde_json::json!({ "fixed": 18 * 3600 }));
    assert_eq!(s["supply_scale"], serde_json::json!({ "fixed": 1.2 }));
    assert_eq!(
        s["rates"], "interpolated",
        "fields without a flag keep the file's value"
    );
    let bad = std::process::Command::new(common::ridematch_bin())
        .args([
            "simulate",
            "--scenario",
            "day",
            "--min-ddr",
            "2",
            "--policy",
            "fixed:30",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("min_ddr"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

#[test]
fn sampled_values_are_checked() {
    let mut spec = shipped("paper");
    spec.start_s = Sampled::List(vec![]);
    assert!(format!("{:#}", spec.check().unwrap_err()).contains("`start`"));
}

#[test]
fn the_lookahead_waits_for_a_closer_driver_it_knows_is_coming() {
    use ridematch::eval::headroom::{lookahead_run, Lookahead};
    use ridematch::sim::demand::{DriverSpec, RequestSpec, Scenario};
    use ridematch::sim::world::World;
    // 10 × 10 grid of 100-m blocks: node (x, y) = 10·y + x. One request at (0,0) at t = 0; a driver
    // idle 900 m away from t = 0, and one 100 m away from t = 10.
    let data = common::grid_city(10, 0.0);
    let net = std::sync::Arc::new(ridematch::sim::city::RoadNetwork::new(&data).unwrap());
    let world = || {
        let scenario = Scenario {
            duration_s: 60,
            drain: true,
            requests: vec![RequestSpec {
                id: 1,
                t: 0,
                origin: 0,
                destination: 99,
            }],
            drivers: vec![
                DriverSpec {
                    id: 1,
                    t: 0,
                    node: 9,
                },
                DriverSpec {
                    id: 2,
                    t: 10,
                    node: 10,
                },
            ],
            ..Default::default()
        };
        World::new(
            net.clone(),
            WorldConfig::new(MatchParams::new(Mode::Hailing)),
            scenario,
        )
    };
    let v = 40.0 / 3.6;
    // First-dispatch takes the far driver at once: 900 m of pickup.
    let mut greedy = world();
    while !greedy.is_done() {
        greedy.step(|_| true).unwrap();
    }
    assert!((greedy.metrics().avg_wait_drained_s() - 900.0 / v).abs() < 1e-9);
    // The lookahead sees the near driver coming: 10 s of waiting + 100 m of pickup. (It is a
    // rollout policy: it needs a continuation that waits long enough, here fixed:15; under
    // first-dispatch alone "wait" would mean taking the far driver a second later.)
    let bases = vec![PolicySpec::FirstDispatch, PolicySpec::Fixed(15)];
    let la = Lookahead {
        horizon_s: 30,
        bases: bases.clone(),
    };
    let m = lookahead_run(world(), 0, &la).unwrap();
    assert_eq!((m.served, m.decisions), (1, 1));
    assert!(
        (m.avg_wait_drained_s() - (10.0 + 100.0 / v)).abs() < 1e-9,
        "{}",
        m.avg_wait_drained_s()
    );
    // With a horizon too short to see it, it matches at once like first-dispatch.
    let short = Lookahead {
        horizon_s: 5,
        bases,
    };
    assert!(
        (lookahead_run(world(), 0, &short)
            .unwrap()
            .avg_wait_drained_s()
            - 900.0 / v)
            .abs()
            < 1e-9
    );
}

#[test]
fn tune_pairing_rewrites_min_ddr_and_its_sweep_and_keeps_everything_else() {
    use ridematch::sim::scenario::PairingRow;
    let text = std::fs::read_to_string(ScenarioSpec::locate("shock", &common::data_dir())).unwrap();
    let row = |d: f64| PairingRow {
        min_ddr: d,
        best_policy: "fixed:20".into(),
        headline: MeanCi {
            mean: 100.0 + d,
            ci95: 1.0,
            n: 30,
        },
        pooled_share: 0.5,
    };
    let once = ridematch::sim::scenario::with_pairing_sweep(
        &text,
        0.7,
        "ridematch tune-pairing --scenario shock",
        &[row(0.5), row(0.7)],
    )
    .unwrap();
    let twice = ridematch::sim::scenario::with_pairing_sweep(
        &once,
        0.8,
        "ridematch tune-pairing --scenario shock",
        &[row(0.8)],
    )
    .unwrap();
    for (t, ddr) in [(&once, 0.7), (&twice, 0.8)] {
        let spec = ScenarioSpec::parse("shock", t).unwrap();
        assert_eq!(spec.min_ddr, ddr);
        let original = ScenarioSpec::parse("shock", &text).unwrap();
        assert_eq!(
            ScenarioSpec {
                min_ddr: original.min_ddr,
                ..spec
            },
            original,
            "only min_ddr changed"
        );
    }
    assert_eq!(twice.matches("[pairing_sweep]").count(), 1);
    assert_eq!(
        twice
            .matches("# Written by `ridematch tune-pairing`")
            .count(),
        1
    );
    assert!(twice.contains("min_ddr = 0.8, best_policy = \"fixed:20\""));
    assert!(
        twice.contains("# A demand surge in Midtown"),
        "comments kept"
    );
}
