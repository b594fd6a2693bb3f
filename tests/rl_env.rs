//! The MDP: reward terms on hand-built states, and PBRS invariance Σ R' = Σ R on whole episodes.

mod common;

use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use ridematch::matching::{MatchParams, Mode};
use ridematch::policy::features::Features;
use ridematch::rl::env::{MatchTimingEnv, RewardConfig, RewardTarget};
use ridematch::sim::demand::{DriverSpec, RequestSpec, Scenario, ScenarioConfig};
use ridematch::sim::scenario::Setup;
use ridematch::sim::world::WorldConfig;
use std::sync::Arc;

fn manhattan_setup(mode: Mode) -> Arc<Setup> {
    short_setup(mode, 600)
}

fn short_setup(mode: Mode, duration_s: u32) -> Arc<Setup> {
    let (data, _) = common::manhattan();
    let scenario = ScenarioConfig {
        duration_s,
        ..Default::default()
    };
    Arc::new(Setup::new(data, scenario, WorldConfig::new(MatchParams::new(mode))).unwrap())
}

#[test]
fn shaped_return_equals_natural_return_for_any_policy() {
    for mode in [Mode::Hailing, Mode::Pooling] {
        let setup = manhattan_setup(mode);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        type Decide = Box<dyn FnMut(u32) -> bool>;
        let policies: Vec<(&str, Decide)> = vec![
            ("first-dispatch", Box::new(|_| true)),
            ("fixed:15", Box::new(|t| (t + 1) % 15 == 0)),
            // Never matching lets the pools grow without bound (until cancellations): a hypothetical
            // batch over hundreds of requests every tick, so "never" runs on 120-s episodes.
            ("never", Box::new(move |_| false)),
            ("random", Box::new(move |_| rng.random_bool(0.2))),
        ];
        for (name, mut policy) in policies {
            let duration = if name == "never" { 120 } else { 600 };
            let setup = if name == "never" {
                short_setup(mode, duration)
            } else {
                setup.clone()
            };
            for (seed, reward) in [
                (1, RewardConfig::default()),
                (
                    2,
                    RewardConfig {
                        phi: 2.0,
                        tau: 0.5,
                        pbrs: true,
                        terminal_cost: true,
                        target: RewardTarget::Paper,
                    },
                ),
            ] {
                let mut env = MatchTimingEnv::new(setup.clone(), reward);
                let mut obs = env.reset(seed).unwrap();
                let (mut natural, mut shaped, mut steps, mut differs) = (0.0, 0.0, 0, false);
                loop {
                    let tr = env.step(policy(obs.t)).unwrap();
                    natural += tr.reward;
                    shaped += tr.shaped_reward;
                    differs |= (tr.reward - tr.shaped_reward).abs() > 1e-9;
                    steps += 1;
                    obs = tr.obs;
                    if tr.done {
                        break;
                    }
                }
                assert_eq!(steps, duration);
                let tol = 1e-9 * natural.abs().max(1.0);
                assert!(
                    (natural - shaped).abs() < tol,
                    "{mode:?} {name}: Σ R = {natural}, Σ R' = {shaped}"
                );
                if name != "never" {
                    assert!(differs, "{mode:?} {name}: shaping never changed a reward");
                }
                assert!(natural < 0.0);
            }
        }
    }
}

#[test]
fn without_pbrs_the_learner_sees_the_natural_reward() {
    let setup = manhattan_setup(Mode::Hailing);
    let mut env = MatchTimingEnv::new(
        setup,
        RewardConfig {
            pbrs: false,
            ..Default::default()
        },
    );
    env.reset(5).unwrap();
    for t in 0..600 {
        let tr = env.step(t % 10 == 9).unwrap();
        assert_eq!(tr.reward, tr.shaped_reward);
    }
}

#[test]
fn reward_terms_on_a_hand_built_state() {
    // Grid city, 100 m blocks. Two requests and one driver present at t = 0.
    let data = common::grid_city(10, 10.0);
    let speed = 40.0 / 3.6;
    let setup = Setup::new(
        &data,
        ScenarioConfig {
            duration_s: 3,
            ..Default::default()
        },
        WorldConfig::new(MatchParams::new(Mode::Hailing)),
    )
    .unwrap();
    let scenario = Scenario {
        duration_s: 3,
        requests: vec![
            RequestSpec {
                id: 1,
                t: 0,
                origin: 2,
                destination: 8,
            }, // (2,0) → (8,0)
            RequestSpec {
                id: 2,
                t: 0,
                origin: 55,
                destination: 5,
            }, // (5,5) → (5,0)
        ],
        drivers: vec![DriverSpec {
            id: 1,
            t: 0,
            node: 0,
        }], // (0,0)
        ..Default::default()
    };
    let setup = Arc::new(setup);
    let reward = RewardConfig {
        phi: 2.0,
        tau: 1.0,
        pbrs: true,
        terminal_cost: false,
        target: RewardTarget::Paper,
    };
    let mut env = MatchTimingEnv::with_scenario(setup, reward, false, scenario).unwrap();
    // s_0: Φ(s_0) = −f_pick = −(driver (0,0) → request 1 at (2,0): 200 m) / v.
    let phi0 = -200.0 / speed;
    // a_0 = skip: R = −φ·2 unmatched = −4; s_1 has the same pools, so Φ(s_1) = Φ(s_0): R' = R.
    let tr = env.step(false).unwrap();
    assert_eq!(tr.reward, -4.0);
    assert!((tr.shaped_reward - -4.0).abs() < 1e-12);
    // a_1 = match: request 1 served (f_pick = 200 m / v), request 2 left: R = −(2·1 + 200/v).
    let tr = env.step(true).unwrap();
    let r1 = -(2.0 + 200.0 / speed);
    assert!((tr.reward - r1).abs() < 1e-9);
    // s_2: no idle driver: Φ(s_2) = 0 ⇒ R' = R + 0 − Φ(s_1).
    assert!((tr.shaped_reward - (r1 - phi0)).abs() < 1e-9);
    // a_2 (t = T−1) = match with no driver: R = −2; R' = R − Φ(s_2) + Φ(s_0) = −2 + Φ(s_0).
    let tr = env.step(true).unwrap();
    assert!(tr.done);
    assert_eq!(tr.reward, -2.0);
    assert!((tr.shaped_reward - (-2.0 + phi0)).abs() < 1e-9);
}

#[test]
fn terminal_cost_charges_the_leftover_pool_its_pickup_time() {
    // One request, one driver 200 m away, never matched: the last reward carries 200 m / v extra.
    let data = common::grid_city(10, 10.0);
    let speed = 40.0 / 3.6;
    let setup = Arc::new(
        Setup::new(
            &data,
            ScenarioConfig {
                duration_s: 2,
                ..Default::default()
            },
            WorldConfig::new(MatchParams::new(Mode::Hailing)),
        )
        .unwrap(),
    );
    let scenario = Scenario {
        duration_s: 2,
        requests: vec![RequestSpec {
            id: 1,
            t: 0,
            origin: 2,
            destination: 8,
        }],
        drivers: vec![DriverSpec {
            id: 1,
            t: 0,
            node: 0,
        }],
        ..Default::default()
    };
    for (on, extra) in [(false, 0.0), (true, 200.0 / speed)] {
        let reward = RewardConfig {
            phi: 1.0,
            tau: 1.0,
            pbrs: false,
            terminal_cost: on,
            target: RewardTarget::Paper,
        };
        let mut env =
            MatchTimingEnv::with_scenario(setup.clone(), reward, false, scenario.clone()).unwrap();
        assert_eq!(env.step(false).unwrap().reward, -1.0);
        let last = env.step(false).unwrap();
        assert!(last.done);
        assert!(
            (last.reward - (-1.0 - extra)).abs() < 1e-9,
            "terminal cost {on}: {}",
            last.reward
        );
    }
}

#[test]
fn hiding_the_time_zeroes_only_t_and_old_checkpoint_metadata_still_loads() {
    use ridematch::policy::features::{normalise, ObsScales};
    use ridematch::policy::Observation;
    let obs = Observation {
        t: 300,
        since_last_match_s: 30,
        unmatched: 40,
        mean_wait_s: 20.0,
        max_wait_s: 60.0,
        idle_drivers: 10,
        ..Default::default()
    };
    let shown = ObsScales {
        hide_time: false,
        features: Features::Paper,
        duration_s: 600.0,
        interval_s: 60.0,
        count: 160.0,
        wait_s: 300.0,
    };
    let hidden = ObsScales {
        hide_time: true,
        ..shown
    };
    let (a, b) = (normalise(&obs, &shown), normalise(&obs, &hidden));
    assert_eq!(a[0], 0.5);
    assert_eq!(b[0], 0.0);
    assert_eq!(a[1..], b[1..]);
    // Sidecars written before the option existed have no `hide_time`: they mean "shown".
    let old: ObsScales = serde_json::from_str(
        r#"{"duration_s":600.0,"interval_s":60.0,"count":160.0,"wait_s":300.0}"#,
    )
    .unwrap();
    assert_eq!(old, shown);
}

fn day_setup(mode: Mode) -> Arc<Setup> {
    use ridematch::sim::scenario::ScenarioSpec;
    let (data, _) = common::manhattan();
    let spec = ScenarioSpec::load("day", &common::data_dir()).unwrap();
    Arc::new(Setup::from_spec(data, spec.clone(), spec.world(Some(mode))).unwrap())
}

/// The scored reward is the headline: on whole drained episodes (warm-up, window, drain), the
/// undiscounted return equals −(Σ of the scored requests' drained waits) for every policy, with
/// PBRS on or off, and the environment's episode is the one `run_episode` simulates.
#[test]
fn scored_return_equals_minus_the_headline_numerator_on_drained_episodes() {
    use ridematch::eval::experiment::run_episode;
    use ridematch::policy::PolicySpec;
    for mode in [Mode::Hailing, Mode::Pooling] {
        let setup = day_setup(mode);
        for (k, spec) in ["first-dispatch", "fixed:23", "rule:5,37"]
            .into_iter()
            .enumerate()
        {
            let spec = PolicySpec::parse(spec, mode, &common::data_dir()).unwrap();
            for pbrs in [false, true] {
                let seed = 100 + k as u64;
                let reward = RewardConfig {
                    pbrs,
                    target: RewardTarget::Scored,
                    ..Default::default()
                };
                let mut env = MatchTimingEnv::new(setup.clone(), reward);
                let mut obs = env.reset(seed).unwrap();
                let mut policy = spec.build();
                let (mut ret, mut shaped, mut steps) = (0.0, 0.0, 0u32);
                loop {
                    let tr = env.step(policy.decide(&obs)).unwrap();
                    ret += tr.reward;
                    shaped += tr.shaped_reward;
                    steps += 1;
                    obs = tr.obs;
                    if tr.done {
                        break;
                    }
                }
                let m = env.world().unwrap().metrics();
                let headline = m.avg_wait_drained_s() * m.requests as f64;
                assert!(m.requests > 0 && m.still_waiting == 0, "{mode:?}: drained");
                assert!(
                    (ret + headline).abs() < 1e-6 * headline,
                    "{mode:?} {} pbrs {pbrs}: return {ret} vs headline numerator {headline}",
                    spec.name()
                );
                assert!((ret - shaped).abs() < 1e-6 * headline);
                // fixed:23 leaves the window's last requests for the drain, where it still decides.
                if k == 1 {
                    assert!(
                        steps > setup.spec.duration_s,
                        "{mode:?} {}: {steps} steps: the policy decides through the drain",
                        spec.name()
                    );
                }
                let simulated =
                    run_episode(&setup, setup.scenario(seed), seed, spec.build().as_mut()).unwrap();
                assert_eq!(simulated, m, "{mode:?} {}", spec.name());
            }
        }
    }
}

/// Cancellations are charged their 300 s of waiting (through R_m) plus the scenario's penalty,
/// in the step whose expiries cancel them.
#[test]
fn scored_reward_charges_a_cancellation_its_penalty() {
    let data = common::grid_city(10, 10.0);
    let setup = Arc::new(
        Setup::new(
            &data,
            ScenarioConfig {
                duration_s: 10,
                ..Default::default()
            },
            WorldConfig::new(MatchParams::new(Mode::Hailing)),
        )
        .unwrap(),
    );
    // One request at t = 0 and no driver: cancelled at t = 300 (after drain), penalty 50 s.
    let scenario = Scenario {
        duration_s: 10,
        drain: true,
        cancel_penalty_s: 50.0,
        requests: vec![RequestSpec {
            id: 1,
            t: 0,
            origin: 2,
            destination: 8,
        }],
        ..Default::default()
    };
    let reward = RewardConfig {
        pbrs: false,
        target: RewardTarget::Scored,
        ..Default::default()
    };
    let mut env = MatchTimingEnv::with_scenario(setup, reward, false, scenario).unwrap();
    let mut rewards = Vec::new();
    loop {
        let tr = env.step(true).unwrap();
        rewards.push(tr.reward);
        if tr.done {
            break;
        }
    }
    // Ticks 0–299 wait (R_m = −1 each); tick 300's expiry cancels it, charged to step 299; the
    // world then ends the drain after tick 300, which has nothing scored left.
    assert_eq!(rewards.len(), 301, "drained until the cancellation");
    assert!(rewards[..299].iter().all(|&r| r == -1.0));
    assert_eq!(
        rewards[299],
        -1.0 - 50.0,
        "the next tick's expiry cancels it"
    );
    assert_eq!(rewards[300], 0.0);
    let m = env.world().unwrap().metrics();
    assert_eq!((m.cancelled, m.avg_wait_drained_s()), (1, 350.0));
}

/// The extended observation: its history fields follow their definitions on a real episode, the
/// preview is the batch a match would make, and the normalised vector has 13 entries.
#[test]
fn extended_observation_follows_its_definitions() {
    use ridematch::policy::features::{normalise, ObsScales};
    use ridematch::policy::RECENT_S;
    let setup = day_setup(Mode::Pooling);
    let scenario = setup.scenario(7);
    let requests = scenario.requests.clone();
    let (warmup, start) = (scenario.warmup_s, scenario.start_s);
    let mut env = MatchTimingEnv::new(setup.clone(), RewardConfig::default()).with_preview(true);
    let mut obs = env.reset(7).unwrap();
    let scales = ObsScales {
        features: Features::Extended,
        ..setup.obs_scales()
    };
    let mut idle_history = Vec::new();
    let mut last_dispatch: Option<u32> = None;
    for step in 0..400u32 {
        let tick = warmup + step;
        assert_eq!(
            obs.clock_s,
            (start + step) % 86_400,
            "clock at window tick {step}"
        );
        let recent = requests
            .iter()
            .filter(|r| r.t <= tick && r.t + RECENT_S > tick)
            .count() as u32;
        assert_eq!(obs.arrivals_recent, recent);
        idle_history.push(obs.idle_drivers);
        let then = idle_history[step.saturating_sub(RECENT_S) as usize];
        assert_eq!(obs.idle_trend, obs.idle_drivers as i32 - then as i32);
        if let Some(d) = last_dispatch {
            assert_eq!(obs.since_dispatch_s, tick - d);
        }
        let preview = obs.preview.expect("preview on");
        assert!(preview.riders <= obs.unmatched);
        let x = normalise(&obs, &scales);
        assert_eq!(x.len(), 13);
        assert!(x.iter().all(|v| v.is_finite()));
        // Matching now dispatches exactly the previewed batch.
        let mut probe = env.world().unwrap().clone();
        let report = probe.act(true).unwrap();
        assert_eq!(report.requests_matched, preview.riders);
        assert!(
            (report.f_pick_s - preview.f_pick_s).abs() < 1e-9
                && (report.f_detour_s - preview.f_detour_s).abs() < 1e-9,
            "{report:?} vs {preview:?}"
        );
        let do_match = step % 7 == 0;
        if do_match && preview.riders > 0 {
            last_dispatch = Some(tick);
        }
        obs = env.step(do_match).unwrap().obs;
    }
}

/// gym's `NormalizeReward` on a hand-computed example: returns accumulate per environment, the
/// running variance starts at 1 with count 1e-4, and a `done` restarts the return.
#[test]
fn reward_normalizer_follows_gyms_semantics() {
    use ridematch::rl::normalize::{RewardNormalizer, RunningMeanStd};
    let mut n = RewardNormalizer::new(2, 1.0);
    let mut r = [-2.0, -4.0];
    n.normalise(&mut r, &[false, true]);
    // Returns [-2, -4]: batch mean −3, var 1; merged with (0, 1, 1e-4).
    let mut rms = RunningMeanStd::default();
    rms.update(&[-2.0, -4.0]);
    let expected = (rms.var + 1e-8).sqrt();
    assert!((r[0] - -2.0 / expected).abs() < 1e-12 && (r[1] - -4.0 / expected).abs() < 1e-12);
    assert_eq!(n.returns, vec![-2.0, 0.0], "env 1's episode ended");
    // Chan's merge equals the variance of the pooled samples (up to the 1e-4 prior).
    let mut big = RunningMeanStd::default();
    let xs: Vec<f64> = (0..1000)
        .map(|i| (i as f64 * 0.37).sin() * 5.0 + 2.0)
        .collect();
    for c in xs.chunks(7) {
        big.update(c);
    }
    let mean = xs.iter().sum::<f64>() / 1000.0;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 1000.0;
    assert!(
        (big.mean - mean).abs() < 1e-6 && (big.var - var).abs() < 1e-3,
        "{big:?}"
    );
}
