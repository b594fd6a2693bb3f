//! Topic-level integration tests (nodes as processes in private network namespaces; root and
//! the `ros` feature). Hostile and broken input from the network: bad assignments, intruders, a second world, floods, random fields, malformed pools. Nothing changes the episode and nothing panics.
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ridematch::eval::replay::Recording;
use ridematch::matching::Mode;
use ros_support::*;

#[test]
fn demand_generator_refuses_bad_assignments_and_stale_decisions_and_finishes_the_episode() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "crafted-match-maker",
        "$B node demand-generator --duration 30 --json --decision-timeout 10 > $O/world.json &",
    );
    let out = &files["world"]["outcome"];
    assert_eq!(out["metrics"]["ticks"].as_u64(), Some(30));
    let r = &out["counters"]["rejected"];
    let sent: u64 = peer["bad_assignments_sent"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .sum();
    let assignment_rejects = ["bad_field", "driver_not_idle", "duplicate_id"]
        .iter()
        .map(|k| r[k].as_u64().unwrap_or(0))
        .sum::<u64>();
    assert_eq!(
        assignment_rejects, sent,
        "every bad assignment is refused and counted: {r}"
    );
    assert_eq!(r["time_backwards"].as_u64(), Some(1), "{r}");
    // The one valid assignment of each batch was applied and served.
    let applied = out["applied"].as_array().unwrap();
    assert_eq!(applied.len(), 2);
    assert!(applied.iter().all(|a| a[1].as_array().unwrap().len() == 1));
    assert_eq!(out["metrics"]["served"].as_u64(), Some(2));
}

#[test]
fn an_intruder_on_the_domain_is_refused_and_the_episode_stays_exact() {
    // A foreign participant pre-publishes decisions, joins as a second match_maker, assigns a real
    // idle driver to a real waiting request, forges `done` at tick 300 and a tick 1,000,000, and
    // offers an episode named "../../intruder". None of it may change the episode or the bag.
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let script = format!(
        "O={o}\ntimeout 120 {py} tests/python/dds_peer.py intruder > $O/peer.json & I=$!\n\
         $B node matcher --once --json > $O/matcher.json & M=$!\n\
         $B node match-maker --policy fixed:30 --json > $O/match_maker.json & P=$!\n\
         $B node recorder --out $O/bag --bags-dir $O/bags --json > $O/recorder.json & R=$!\n\
         $B node demand-generator --duration 400 --seed 1 --episode 0 --run-id intruded --with-recorder --json > $O/world.json\n\
         wait $M $P $R $I",
        o = o.display(),
        py = venv_python().display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "a node failed:\n{err}");
    let peer = json_file(o, "peer", &err);
    let sent = &peer["sent"];
    assert_eq!(
        (sent["decisions"].as_u64(), sent["assignments"].as_u64()),
        (Some(21), Some(21)),
        "the intruder did its part: {peer}"
    );
    assert_eq!(peer["done"].as_bool(), Some(true), "{peer}");

    // The episode is exactly the in-process one: nothing of the intruder's was applied.
    let world = json_file(o, "world", &err);
    let (expected, _) = in_process(Mode::Hailing, 400, 0, false, "fixed:30");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(world["outcome"]["metrics"], expected_json, "{err}");
    // The world refused every decision and batch the intruder sent, and its attempt to join.
    let wc = &world["outcome"]["counters"];
    assert_eq!(rejected(wc, "foreign_participant"), 21 + 21 + 1, "{wc}");
    // The match_maker and matcher ignored the forged ticks and the second episode and ran to the
    // real end (the matcher was started with --once: a forged `done` would have ended it early).
    let mm = json_file(o, "match_maker", &err);
    assert_eq!(
        rejected(&mm["counters"], "foreign_participant"),
        2 + 1,
        "{mm}"
    );
    assert_eq!(mm["matches"].as_u64(), Some(expected.decisions));
    assert_eq!(mm["decisions"].as_u64(), Some(expected.ticks as u64));
    let matcher = json_file(o, "matcher", &err);
    assert_eq!(
        rejected(&matcher, "foreign_participant"),
        2 + 1,
        "{matcher}"
    );
    // The recorder refused the path-like run id before anything else, recorded nothing of the
    // intruder's, and its bag holds the whole episode.
    let rc = json_file(o, "recorder", &err);
    assert_eq!(rc["complete"].as_bool(), Some(true));
    assert_eq!(rejected(&rc["counters"], "bad_field"), 1, "{rc}");
    assert_eq!(
        rejected(&rc["counters"], "foreign_participant"),
        21 + 21 + 2 + 1,
        "{rc}"
    );
    assert!(!o.parent().unwrap().join("intruder").exists() && !o.join("bags").exists());
    let rec = Recording::from_bag(&o.join("bag")).unwrap();
    assert!(rec.complete() && rec.truncated.is_none());
    assert_eq!(rec.metrics().unwrap(), expected);
    assert_eq!(rec.decisions.len(), expected.ticks as usize);
    assert_eq!(rec.ticks.len(), expected.ticks as usize + 1);
    assert!(rec.decisions.iter().all(|d| d.policy != "intruder"));
}

#[test]
fn a_second_world_on_the_domain_fails_loudly_and_the_first_stays_exact() {
    // Two demand_generators with the same domain and namespace, one match_maker: the episode the
    // match_maker joins runs exactly; the other world says why it cannot start and exits non-zero.
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let script = format!(
        "O={o}\n\
         (set +e; $B node matcher --once 2> $O/m.err; echo $? > $O/m.rc) &\n\
         $B node match-maker --policy fixed:30 & P=$!\n\
         (set +e; $B node demand-generator --duration 200 --seed 1 --episode 0 --run-id a --startup-timeout 15 --json > $O/a.json 2> $O/a.err; echo $? > $O/a.rc) &\n\
         (set +e; $B node demand-generator --duration 200 --seed 1 --episode 0 --run-id b --startup-timeout 15 --json > $O/b.json 2> $O/b.err; echo $? > $O/b.rc) &\n\
         wait",
        o = o.display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    let read = |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    let (rc_a, rc_b) = (
        read("a.rc").trim().to_string(),
        read("b.rc").trim().to_string(),
    );
    let (won, lost) = match (rc_a.as_str(), rc_b.as_str()) {
        ("0", "1") => ("a", "b"),
        ("1", "0") => ("b", "a"),
        _ => panic!(
            "exactly one world must run: exit codes {rc_a}, {rc_b}\n{}\n{}",
            read("a.err"),
            read("b.err")
        ),
    };
    let (expected, _) = in_process(Mode::Hailing, 200, 0, false, "fixed:30");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    let winner: serde_json::Value = serde_json::from_str(&read(&format!("{won}.json"))).unwrap();
    assert_eq!(winner["outcome"]["metrics"], expected_json);
    // The matcher served the episode its match_maker joined and ended with it.
    assert_eq!(read("m.rc").trim(), "0", "{}", read("m.err"));
    let why = read(&format!("{lost}.err"));
    assert!(
        why.contains(&format!("no match_maker joined episode {lost}"))
            && why.contains("another world")
            || why.contains("a second world is running"),
        "{why}"
    );
}

/// One recorded hailing episode (fixed:30, 300 s) with `peer` (a dds_peer.py scenario, or
/// nothing) beside it; returns the JSON each node and the peer printed.
fn episode_beside(
    peer: Option<&str>,
) -> std::collections::HashMap<&'static str, serde_json::Value> {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let peer_line = peer.map_or(String::new(), |p| {
        format!(
            "timeout 200 {} tests/python/dds_peer.py {p} > $O/peer.json & I=$!\n",
            venv_python().display()
        )
    });
    let script = format!(
        "O={o}\n{peer_line}\
         $B node matcher --once --json > $O/matcher.json & M=$!\n\
         $B node match-maker --policy fixed:30 --json > $O/match_maker.json & P=$!\n\
         $B node recorder --out $O/bag --json > $O/recorder.json & R=$!\n\
         $B node demand-generator --duration 300 --seed 1 --episode 0 --run-id flood --with-recorder --decision-timeout 60 --json > $O/world.json\n\
         wait",
        o = o.display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "a node failed:\n{err}");
    let mut out = std::collections::HashMap::new();
    for name in ["world", "match_maker", "recorder"] {
        out.insert(name, json_file(o, name, &err));
    }
    if peer.is_some() {
        out.insert("peer", json_file(o, "peer", &err));
    }
    let rec = Recording::from_bag(&o.join("bag")).unwrap();
    assert!(rec.complete() && rec.decisions.iter().all(|d| d.policy == "fixed:30"));
    out
}

#[test]
fn a_flood_from_a_foreign_participant_is_refused_and_memory_stays_bounded() {
    let clean = episode_beside(None);
    let flooded = episode_beside(Some("flood"));
    let peer = &flooded["peer"];
    assert_eq!(peer["sent"]["requests"].as_u64(), Some(200_000), "{peer}");
    // The flooded episode is the clean one.
    let metrics = |v: &serde_json::Value| v["outcome"]["metrics"].clone();
    assert_eq!(metrics(&flooded["world"]), metrics(&clean["world"]));
    let (expected, _) = in_process(Mode::Hailing, 300, 0, false, "fixed:30");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(metrics(&clean["world"]), expected_json);
    // Refused, not stored. DDS itself sheds most of a flood (the readers keep KeepLast(16384) of
    // requests and of decisions, and the flooding writer overwrites what is not
    // yet acknowledged): thousands still arrive, and each one taken is counted.
    let refused = |v: &serde_json::Value| rejected(v, "foreign_participant");
    let (w, mm) = (
        refused(&flooded["world"]["outcome"]["counters"]),
        refused(&flooded["match_maker"]["counters"]),
    );
    eprintln!("refused: world {w}, match_maker {mm}; peer {peer}");
    assert!(w > 1_000 && mm > 1_000, "world {w}, match_maker {mm}");
    assert_eq!(refused(&clean["match_maker"]["counters"]), 0);
    // Peak memory of each node under the flood stays within a bounded margin of the clean run's
    // (the readers' queues are KeepLast; nothing refused is kept).
    for node in ["world", "match_maker", "recorder"] {
        let (c, f) = (
            clean[node]["peak_rss_mb"].as_f64().unwrap(),
            flooded[node]["peak_rss_mb"].as_f64().unwrap(),
        );
        eprintln!("{node}: peak RSS {c:.0} MB clean, {f:.0} MB flooded");
        assert!(
            f < c + 150.0,
            "{node}: {f:.0} MB flooded vs {c:.0} MB clean"
        );
    }
}

#[test]
fn random_field_values_from_the_episodes_own_world_are_refused_or_handled_without_a_panic() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "fuzz-world",
        "$B node matcher --once --json --service-mapping cyclone > $O/matcher.json &\n\
         $B node match-maker --policy first-dispatch --json --service-mapping cyclone > $O/match_maker.json &",
    );
    let n = peer["sent_per_topic"].as_u64().unwrap();
    let c = &files["match_maker"]["counters"];
    let handled = |k: &str| c["handled"][k].as_u64().unwrap_or(0);
    let rejected: u64 = c["rejected"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    // Every sample was taken and accounted for: handled, or refused with a reason (every tick
    // came from the future); the node then ended the episode at the real `done`.
    assert_eq!(
        handled("requests") + handled("driver_states") + handled("events") + rejected,
        4 * n,
        "{c}"
    );
    assert_eq!(c["rejected"]["future_tick"].as_u64(), Some(n), "{c}");
    assert!(rejected > n, "{c}");
}

#[test]
fn random_decisions_and_batches_from_the_joined_match_maker_never_break_the_world() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "fuzz-match-maker",
        "$B node demand-generator --duration 120 --json --decision-timeout 20 > $O/world.json &",
    );
    let out = &files["world"]["outcome"];
    assert_eq!(out["metrics"]["ticks"].as_u64(), Some(120), "{out}");
    let r = &out["counters"]["rejected"];
    let stray = peer["stray_decisions"].as_u64().unwrap();
    // Stray decisions for other ticks are refused (future or past), never stored or obeyed.
    let tick_refusals = ["future_tick", "time_backwards", "duplicate_id"]
        .iter()
        .map(|k| r[k].as_u64().unwrap_or(0))
        .sum::<u64>();
    assert!(
        tick_refusals >= stray,
        "{stray} stray decisions, refusals {r}"
    );
}

#[test]
fn matcher_refuses_malformed_pools_without_panicking() {
    use ridematch::protocol::msgs::ridematch_msgs as rm;
    use ridematch::protocol::wire::{driver_msg, request_msg, Reject};
    use ridematch::ros::matcher::{solve, MAX_POOL};
    let (_, net) = common::manhattan();
    let spec = ridematch::sim::demand::RequestSpec {
        id: 1,
        t: 0,
        origin: 10,
        destination: 20,
    };
    let base = rm::MatchBatchRequest {
        mode: "hailing".into(),
        speed_mps: 11.1,
        min_ddr: 0.5,
        pickup_cost: String::new(),
        requests: vec![request_msg(net, &spec)],
        drivers: vec![driver_msg(net, 0, 7, rm::DriverState::IDLE, 30)],
        ..Default::default()
    };
    let ok = solve(net, &base).unwrap();
    assert_eq!(
        (
            ok.assignments.len(),
            ok.assignments[0].driver,
            ok.assignments[0].requests.clone()
        ),
        (1, 7, vec![1])
    );
    let mut busy = base.clone();
    busy.drivers[0].status = rm::DriverState::ON_TRIP;
    assert_eq!(solve(net, &busy).unwrap_err(), Reject::DriverNotIdle(7));
    let mut twice = base.clone();
    twice.drivers.push(twice.drivers[0].clone());
    assert!(matches!(
        solve(net, &twice).unwrap_err(),
        Reject::DuplicateId {
            what: "driver",
            id: 7
        }
    ));
    let mut bad_cost = base.clone();
    bad_cost.pickup_cost = "per-mile".into();
    assert!(
        matches!(solve(net, &bad_cost).unwrap_err(), Reject::BadField(m) if m.contains("pickup_cost"))
    );
    let mut nan_speed = base.clone();
    nan_speed.speed_mps = f64::NAN;
    assert!(matches!(
        solve(net, &nan_speed).unwrap_err(),
        Reject::BadField(_)
    ));
    let mut huge = base.clone();
    huge.drivers = (0..MAX_POOL as u64 + 1)
        .map(|i| driver_msg(net, 0, i + 1, rm::DriverState::IDLE, 30))
        .collect();
    // The pool limit is the .msg bound (`DriverState[<=5000] drivers`).
    assert!(
        matches!(solve(net, &huge).unwrap_err(), Reject::OverBound(m) if m.contains(&format!("drivers has {} elements (at most {MAX_POOL})", MAX_POOL + 1)))
    );
}
