//! The MDP: reward terms on hand-built states, and PBRS invariance Σ R' = Σ R on whole episodes.

mod common;

use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use ridematch::demand::{DriverSpec, RequestSpec, Scenario, ScenarioConfig};
use ridematch::matching::{MatchParams, Mode};
use ridematch::rl::env::{MatchTimingEnv, RewardConfig};
use ridematch::scenario::Setup;
use ridematch::world::WorldConfig;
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
    };
    let mut env = MatchTimingEnv::with_scenario(setup, reward, scenario).unwrap();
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
        };
        let mut env =
            MatchTimingEnv::with_scenario(setup.clone(), reward, scenario.clone()).unwrap();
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
    use ridematch::rl::env::{normalise, ObsScales};
    use ridematch::world::Observation;
    let obs = Observation {
        t: 300,
        since_last_match_s: 30,
        unmatched: 40,
        mean_wait_s: 20.0,
        max_wait_s: 60.0,
        idle_drivers: 10,
    };
    let shown = ObsScales {
        hide_time: false,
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
