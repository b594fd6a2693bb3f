//! World rules on hand-built scenarios in a synthetic grid city (100 m blocks).

mod common;

use ridematch::matching::{MatchParams, Mode};
use ridematch::policy::{Baseline, TimingPolicy};
use ridematch::sim::city::RoadNetwork;
use ridematch::sim::demand::{DriverSpec, RequestSpec, Scenario};
use ridematch::sim::world::{ApplyError, Assignment, Event, Fleet, World, WorldConfig};
use std::sync::Arc;

const SIDE: u32 = 10;
const SPEED: f64 = 40.0 / 3.6;

fn net() -> Arc<RoadNetwork> {
    Arc::new(RoadNetwork::new(&common::grid_city(SIDE, 10.0)).unwrap())
}

#[test]
fn a_cached_distance_table_equals_the_built_one_and_a_bad_cache_is_rebuilt() {
    let city = common::grid_city(SIDE, 10.0);
    let built = RoadNetwork::new(&city).unwrap();
    let cache = tempfile::tempdir().unwrap();
    let first = RoadNetwork::cached(&city, cache.path()).unwrap();
    let files: Vec<_> = std::fs::read_dir(cache.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(
        files.len(),
        1,
        "one table file, no temporary left: {files:?}"
    );
    let second = RoadNetwork::cached(&city, cache.path()).unwrap();
    let n = built.node_count() as u32;
    for a in 0..n {
        for b in 0..n {
            assert_eq!(first.distance_m(a, b), built.distance_m(a, b));
            assert_eq!(second.distance_m(a, b), built.distance_m(a, b));
        }
    }
    // A truncated table is ignored and rewritten.
    let len = std::fs::metadata(&files[0]).unwrap().len();
    std::fs::write(&files[0], b"RMDIST01 truncated").unwrap();
    let third = RoadNetwork::cached(&city, cache.path()).unwrap();
    assert_eq!(third.distance_m(0, n - 1), built.distance_m(0, n - 1));
    assert_eq!(std::fs::metadata(&files[0]).unwrap().len(), len);
    // Another graph gets its own file.
    let mut longer = city.clone();
    longer.edges[0].length_m += 1.0;
    RoadNetwork::cached(&longer, cache.path()).unwrap();
    assert_eq!(std::fs::read_dir(cache.path()).unwrap().count(), 2);
}

fn node(x: u32, y: u32) -> u32 {
    y * SIDE + x
}

fn world(
    mode: Mode,
    fleet: Fleet,
    duration_s: u32,
    requests: Vec<RequestSpec>,
    drivers: Vec<DriverSpec>,
) -> World {
    let mut config = WorldConfig::new(MatchParams::new(mode));
    config.fleet = fleet;
    let mut w = World::new(
        net(),
        config,
        Scenario {
            duration_s,
            requests,
            drivers,
            ..Default::default()
        },
    );
    w.record_events(true);
    w
}

fn run(w: &mut World, policy: &mut dyn TimingPolicy) -> Vec<Event> {
    let mut events = Vec::new();
    while !w.is_done() {
        w.step(|o| policy.decide(o)).unwrap();
        events.extend(w.drain_events());
    }
    events
}

fn req(id: u64, t: u32, origin: u32, destination: u32) -> RequestSpec {
    RequestSpec {
        id,
        t,
        origin,
        destination,
    }
}

#[test]
fn unmatched_request_cancels_exactly_300_s_after_request() {
    let mut w = world(
        Mode::Hailing,
        Fleet::Exogenous,
        400,
        vec![req(1, 3, node(0, 0), node(5, 5))],
        vec![],
    );
    let mut max_wait_seen = 0.0f64;
    let mut cancel_tick = None;
    while !w.is_done() {
        let (obs, _) = w.step(|_| true).unwrap();
        max_wait_seen = max_wait_seen.max(obs.max_wait_s);
        for e in w.drain_events() {
            if let Event::Cancelled { t, request: 1 } = e {
                cancel_tick = Some(t);
            }
        }
    }
    assert_eq!(cancel_tick, Some(303));
    assert_eq!(
        max_wait_seen, 299.0,
        "observed waiting tops out one tick before cancellation"
    );
    let m = w.metrics();
    assert_eq!(
        (m.requests, m.cancelled, m.served, m.still_waiting),
        (1, 1, 0, 0)
    );
}

#[test]
fn idle_driver_leaves_after_600_s() {
    let mut w = world(
        Mode::Hailing,
        Fleet::Exogenous,
        700,
        vec![],
        vec![DriverSpec {
            id: 9,
            t: 5,
            node: node(1, 1),
        }],
    );
    let events = run(&mut w, &mut Baseline::Fixed(1));
    assert!(events.contains(&Event::DriverLeft { t: 605, driver: 9 }));
    let m = w.metrics();
    assert_eq!(
        (m.drivers_arrived, m.drivers_left, m.driver_idle_s),
        (1, 1, 600.0)
    );
}

#[test]
fn single_ride_lifecycle_and_metrics() {
    // Driver at (0,0); request (2,0) → (2,3): pickup 200 m = 18 s, ride 300 m = 27 s.
    let mut w = world(
        Mode::Hailing,
        Fleet::Exogenous,
        60,
        vec![req(1, 4, node(2, 0), node(2, 3))],
        vec![DriverSpec {
            id: 7,
            t: 0,
            node: node(0, 0),
        }],
    );
    let events = run(&mut w, &mut Baseline::Fixed(10));
    // fixed:10 decides at t = 9: matching time 5 s; pickup at 9 + 18 = 27; drop-off at 9 + 45 = 54.
    let expected = [
        Event::DriverIdle {
            t: 0,
            driver: 7,
            node: node(0, 0),
        },
        Event::Requested { t: 4, request: 1 },
        Event::Matched {
            t: 9,
            request: 1,
            driver: 7,
            pickup_s: 200.0 / SPEED,
            detour_s: 0.0,
        },
        Event::PickedUp {
            t: 27,
            request: 1,
            driver: 7,
        },
        Event::DroppedOff {
            t: 54,
            request: 1,
            driver: 7,
        },
        Event::VehicleFree {
            t: 54,
            driver: 7,
            node: node(2, 3),
        },
    ];
    assert_eq!(events, expected);
    let m = w.metrics();
    assert_eq!(m.served, 1);
    assert!((m.avg_matching_s() - 5.0).abs() < 1e-12);
    assert!((m.avg_pickup_s() - 200.0 / SPEED).abs() < 1e-9);
    assert_eq!(m.avg_detour_s(), 0.0);
    assert!((m.avg_total_waiting_s() - (5.0 + 200.0 / SPEED)).abs() < 1e-9);
    assert_eq!(m.driver_idle_s, 9.0);
    assert_eq!(m.intervals, vec![10, 10, 10, 10, 10, 10]);
}

#[test]
fn persistent_driver_serves_again_from_the_drop_off() {
    let requests = vec![
        req(1, 0, node(1, 0), node(5, 0)),
        req(2, 100, node(5, 2), node(0, 0)),
    ];
    let drivers = vec![DriverSpec {
        id: 3,
        t: 0,
        node: node(0, 0),
    }];
    let mut w = world(
        Mode::Hailing,
        Fleet::Persistent,
        200,
        requests.clone(),
        drivers.clone(),
    );
    let events = run(&mut w, &mut Baseline::Fixed(1));
    assert!(events.iter().any(|e| matches!(
        e,
        Event::Matched {
            t: 100,
            request: 2,
            driver: 3,
            ..
        }
    )));
    // Second pickup drives from the first drop-off (5,0) to (5,2): 200 m.
    let m = w.metrics();
    assert_eq!(m.served, 2);
    let first_pickup = 100.0 / SPEED;
    assert!((m.total_pickup_s - (first_pickup + 200.0 / SPEED)).abs() < 1e-9);
    // The same streams with the paper's exogenous supply: the driver leaves, request 2 cancels.
    let mut w = world(Mode::Hailing, Fleet::Exogenous, 450, requests, drivers);
    run(&mut w, &mut Baseline::Fixed(1));
    let m = w.metrics();
    assert_eq!((m.served, m.cancelled), (1, 1));
}

#[test]
fn pooled_pair_follows_its_sequence_with_hand_computed_detours() {
    // i: (0,0) → (6,0), j: (1,0) → (5,0): j nested in i, case (b): Oi Oj Dj Di, no detour.
    // k: (0,9) → (0,5) is far and rides alone.
    let requests = vec![
        req(1, 0, node(0, 0), node(6, 0)),
        req(2, 0, node(1, 0), node(5, 0)),
        req(3, 0, node(0, 9), node(0, 5)),
    ];
    let drivers = vec![
        DriverSpec {
            id: 1,
            t: 0,
            node: node(0, 1),
        },
        DriverSpec {
            id: 2,
            t: 0,
            node: node(1, 9),
        },
    ];
    let mut w = world(Mode::Pooling, Fleet::Exogenous, 120, requests, drivers);
    let events = run(&mut w, &mut Baseline::Fixed(1));
    assert!(events.iter().any(|e| matches!(
        e,
        Event::Matched {
            t: 0,
            request: 1,
            driver: 1,
            ..
        }
    )));
    assert!(events.iter().any(|e| matches!(
        e,
        Event::Matched {
            t: 0,
            request: 2,
            driver: 1,
            ..
        }
    )));
    assert!(events.iter().any(|e| matches!(
        e,
        Event::Matched {
            t: 0,
            request: 3,
            driver: 2,
            ..
        }
    )));
    // Driver 1: (0,1) → (0,0) 100 m → (1,0) 100 m → (5,0) drop j at 600 m → (6,0) drop i at 700 m.
    let t = |m: f64| (m / SPEED).ceil() as u32;
    assert!(events.contains(&Event::PickedUp {
        t: t(100.0),
        request: 1,
        driver: 1
    }));
    assert!(events.contains(&Event::PickedUp {
        t: t(200.0),
        request: 2,
        driver: 1
    }));
    assert!(events.contains(&Event::DroppedOff {
        t: t(600.0),
        request: 2,
        driver: 1
    }));
    assert!(events.contains(&Event::DroppedOff {
        t: t(700.0),
        request: 1,
        driver: 1
    }));
    let m = w.metrics();
    // Pickups: i 100 m, j 200 m, k 100 m; detours all zero.
    assert!((m.total_pickup_s - 400.0 / SPEED).abs() < 1e-9);
    assert_eq!(m.total_detour_s, 0.0);
}

#[test]
fn pooled_pair_with_detour_counts_it() {
    // i: (0,0) → (4,0) and j: (0,2) → (4,2). Every sequence detours 400 m in total.
    let requests = vec![
        req(1, 0, node(0, 0), node(4, 0)),
        req(2, 0, node(0, 2), node(4, 2)),
    ];
    let drivers = vec![DriverSpec {
        id: 1,
        t: 0,
        node: node(0, 0),
    }];
    let mut w = world(Mode::Pooling, Fleet::Exogenous, 100, requests, drivers);
    run(&mut w, &mut Baseline::Fixed(1));
    let m = w.metrics();
    assert_eq!(m.served, 2);
    // Case (a), i first: i rides (0,0)→(0,2)→(4,0) = 200 + 600 = 800 m (DDR 0.5, detour 400);
    // j rides (0,2)→(4,0)→(4,2) = 600 + 200 = 800 m (DDR 0.5, detour 400).
    // Case (b), i first: i rides 200 + 400 + 200 = 800 m (DDR 0.5), j direct.
    // Every order has DDR 0.5 = min_ddr (feasible); ties keep case (a): total detour 800 m.
    assert!(
        (m.total_detour_s - 800.0 / SPEED).abs() < 1e-9,
        "{}",
        m.total_detour_s * SPEED
    );
}

#[test]
fn apply_assignments_validates_everything_before_applying() {
    let requests = vec![
        req(1, 0, node(0, 0), node(3, 0)),
        req(2, 0, node(1, 1), node(3, 3)),
    ];
    let drivers = vec![
        DriverSpec {
            id: 5,
            t: 0,
            node: node(0, 1),
        },
        DriverSpec {
            id: 6,
            t: 0,
            node: node(2, 2),
        },
    ];
    let mut w = world(Mode::Hailing, Fleet::Exogenous, 10, requests, drivers);
    w.begin_tick();
    let a = |driver, requests: Vec<u64>| Assignment {
        driver,
        requests,
        sequence: None,
    };
    assert_eq!(
        w.apply_assignments(&[a(9, vec![1])]),
        Err(ApplyError::DriverNotIdle(9))
    );
    assert_eq!(
        w.apply_assignments(&[a(5, vec![42])]),
        Err(ApplyError::RequestNotWaiting(42))
    );
    assert_eq!(
        w.apply_assignments(&[a(5, vec![1, 2])]),
        Err(ApplyError::BadSize(5, 2))
    );
    assert_eq!(
        w.apply_assignments(&[a(5, vec![1]), a(6, vec![1])]),
        Err(ApplyError::Duplicate(1))
    );
    assert_eq!(
        w.apply_assignments(&[a(5, vec![1]), a(5, vec![2])]),
        Err(ApplyError::DriverNotIdle(5))
    );
    assert_eq!(w.metrics().served, 0, "nothing applied after errors");
    let report = w.apply_assignments(&[a(5, vec![1])]).unwrap();
    assert_eq!((report.requests_matched, report.unmatched_after), (1, 1));
    assert_eq!(
        w.apply_assignments(&[a(5, vec![2])]),
        Err(ApplyError::DriverNotIdle(5)),
        "driver 5 is busy now"
    );
}

#[test]
fn observation_follows_the_pools() {
    let requests = vec![
        req(1, 0, node(0, 0), node(3, 0)),
        req(2, 2, node(1, 1), node(3, 3)),
    ];
    let mut w = world(
        Mode::Hailing,
        Fleet::Exogenous,
        10,
        requests,
        vec![DriverSpec {
            id: 1,
            t: 4,
            node: node(0, 0),
        }],
    );
    let mut seen = Vec::new();
    while !w.is_done() {
        let (obs, _) = w.step(|o| o.t == 5).unwrap();
        seen.push(obs);
    }
    assert_eq!(seen[3].t, 3);
    assert_eq!(
        (
            seen[3].unmatched,
            seen[3].mean_wait_s,
            seen[3].max_wait_s,
            seen[3].idle_drivers
        ),
        (2, 2.0, 3.0, 0)
    );
    assert_eq!(seen[3].since_last_match_s, 4);
    assert_eq!(
        (seen[5].unmatched, seen[5].idle_drivers),
        (2, 1),
        "observation is taken before the decision"
    );
    assert_eq!(
        (
            seen[6].unmatched,
            seen[6].idle_drivers,
            seen[6].since_last_match_s
        ),
        (1, 0, 1)
    );
}

#[test]
fn cached_hypothetical_batch_always_equals_a_fresh_solve() {
    use ridematch::matching::solve_batch;
    use ridematch::sim::scenario::{episode_seed, SeedPurpose, Setup};
    let (data, _) = common::manhattan();
    let setup = Setup::new(
        data,
        Default::default(),
        WorldConfig::new(MatchParams::new(Mode::Pooling)),
    )
    .unwrap();
    let mut w = setup.world(setup.scenario(episode_seed(SeedPurpose::Evaluation, 3, 0)));
    let policy = Baseline::Fixed(20);
    let mut compared = 0;
    while !w.is_done() {
        let obs = w.begin_tick();
        if obs.t.is_multiple_of(7) || policy.decide(&obs) {
            let (requests, drivers) = w.pool_snapshot();
            let trips: Vec<_> = requests.iter().map(|r| (r.origin, r.destination)).collect();
            let positions: Vec<_> = drivers.iter().map(|d| d.1).collect();
            let net = w.network();
            let fresh = solve_batch(&w.config().params, &trips, &positions, |&a, &b| {
                net.distance_m(a, b)
            })
            .unwrap();
            assert_eq!(w.hypothetical_batch().unwrap(), &fresh, "tick {}", obs.t);
            compared += 1;
        }
        w.act(policy.decide(&obs)).unwrap();
        w.end_tick();
    }
    assert!(compared > 100);
}

/// The match-maker feeds `RecentActivity` from DDS, where requests of one tick may arrive in any
/// order and warm-up requests ahead of their tick: the counts still follow the definition.
#[test]
fn recent_activity_counts_requests_arriving_out_of_order() {
    use ridematch::policy::{Observation, RECENT_S};
    use ridematch::sim::world::RecentActivity;
    let mut a = RecentActivity::new(RecentActivity::clock_at_tick0(8 * 3600, 100));
    for t in [5, 3, 70, 4, 69, 11, 70] {
        a.request_arrived(t);
    }
    let mut obs = Observation {
        idle_drivers: 7,
        ..Default::default()
    };
    a.decision_tick(70, 7);
    a.fill(&mut obs, 70);
    let expected = [5, 3, 70, 4, 69, 11, 70]
        .iter()
        .filter(|&&r| r <= 70 && r + RECENT_S > 70)
        .count() as u32;
    assert_eq!(obs.arrivals_recent, expected);
    assert_eq!(obs.clock_s, 8 * 3600 - 100 + 70);
    assert_eq!((obs.idle_trend, obs.since_dispatch_s), (0, 71));
    a.dispatched(72);
    a.decision_tick(131, 2);
    let mut later = Observation {
        idle_drivers: 2,
        ..Default::default()
    };
    a.fill(&mut later, 131);
    // 61 s after tick 70 its idle count has left the window: the trend counts from tick 131 itself.
    assert_eq!((later.idle_trend, later.since_dispatch_s), (0, 59));
}
