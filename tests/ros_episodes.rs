//! Topic-level integration tests (nodes as processes in private network namespaces; root and
//! the `ros` feature). Whole episodes over DDS equal their in-process twins: the shipped policies, batches in parts, drained pooling, the extended observation, namespaces, long-running nodes, wall-clock pacing, split bags.
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ridematch::bag::read_bag;
use ridematch::eval::replay::Recording;
use ridematch::matching::Mode;
use ros_support::*;

#[test]
fn hailing_with_the_shipped_learned_policy_over_dds_equals_in_process() {
    check_distributed_equals_in_process(Mode::Hailing, 600, 0, false, "ppo");
}

/// Every batch in parts below 1,200 bytes on a 1,500-byte MTU (as across Ethernet): pools of
/// hundreds of requests go to the matcher in dozens of calls, answers and `Assignments` come back
/// in dozens of samples, and the episode and its bag are still exactly the in-process run.
#[test]
fn batches_in_parts_over_a_1500_byte_mtu_equal_in_process() {
    let live = check_distributed_equals_in_process_over(
        Mode::Hailing,
        600,
        0,
        false,
        "fixed:300",
        Link {
            node_flags: "--max-sample-bytes 1200".into(),
            mtu: Some(1500),
            ..Link::default()
        },
    );
    let parts = live["outcome"]["counters"]["handled"]["assignment_parts"].as_u64();
    assert!(parts.unwrap_or(0) > 20, "the world joined {parts:?} parts");
}

#[test]
fn drained_pooling_after_a_warm_up_over_dds_equals_in_process() {
    check_distributed_equals_in_process(Mode::Pooling, 310, 120, true, "fixed:20");
}

/// A policy on the extended observation (time of day, recent arrivals, idle trend, time since
/// dispatch, and the batch a match would make, which match_maker asks the matcher for before
/// deciding): the nodes rebuild every feature from the topics, so they decide as in-process.
#[test]
fn an_extended_observation_policy_over_dds_equals_in_process() {
    let tmp = tempfile::tempdir().unwrap();
    let actor = common::write_extended_actor(tmp.path(), Mode::Pooling);
    let policy = format!("ppo:{}", actor.display());
    check_distributed_equals_in_process(Mode::Pooling, 240, 90, true, &policy);
    let (m, _) = in_process(Mode::Pooling, 240, 90, true, &policy);
    assert!(
        m.decisions > 10 && m.decisions < m.ticks as u64 - 10,
        "the crafted policy should both match and wait: {} of {} ticks",
        m.decisions,
        m.ticks
    );
}

/// Two episodes side by side on one domain, told apart only by their namespace (one by
/// `--namespace`, one by `--ros-args -r __ns:=…` with a parameter from `-p`): neither sees the
/// other, and each bag evaluates to its own in-process metrics.
#[test]
fn two_namespaced_episodes_share_a_domain_without_seeing_each_other() {
    let tmp = tempfile::tempdir().unwrap();
    let (bag_a, bag_b) = (tmp.path().join("a"), tmp.path().join("b"));
    let world = "--mode hailing --duration 120 --seed 1 --episode 0 --with-recorder --json";
    let script = format!(
        "A='--namespace /fleet_a'; R='--ros-args -r __ns:=/fleet_b'\n\
         $B node matcher --once $A & p1=$!\n$B node match-maker --policy fixed:10 $A & p2=$!\n\
         $B node recorder --out {a} $A & p3=$!\n\
         $B node matcher --once $R & p4=$!\n$B node match-maker $R -p policy:=fixed:30 & p5=$!\n\
         $B node recorder --out {b} $R & p6=$!\n\
         $B node demand-generator {world} --run-id ep_a $A > {a}.json & w1=$!\n\
         $B node demand-generator {world} --run-id ep_b $R > {b}.json & w2=$!\n\
         wait $w1 $w2 $p1 $p2 $p3 $p4 $p5 $p6",
        a = bag_a.display(),
        b = bag_b.display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "namespaced episodes failed:\n{err}");
    for (bag, policy) in [(&bag_a, "fixed:10"), (&bag_b, "fixed:30")] {
        let rec = Recording::from_bag(bag).unwrap();
        assert!(rec.complete() && rec.undecodable == 0);
        let (expected, _) = in_process(Mode::Hailing, 120, 0, false, policy);
        assert_eq!(rec.metrics().unwrap(), expected, "{}", bag.display());
        assert_eq!(rec.decisions[0].policy, policy);
        let live: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(bag.with_extension("json")).unwrap())
                .unwrap();
        assert_eq!(
            live["outcome"]["counters"]["rejected"],
            serde_json::json!({}),
            "nothing of the other episode reached it"
        );
    }
}

/// The four nodes as long-running processes: one matcher, match-maker and recorder serve three
/// episodes the world runs back to back; each episode and each bag equal the in-process episode
/// of the same seed, and a SIGTERM stops the match-maker between episodes cleanly.
#[test]
fn long_running_nodes_serve_episode_after_episode_and_every_bag_equals_in_process() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().display();
    let script = format!(
        "$B node matcher & M=$!\n\
         $B node match-maker --policy fixed:30 --episodes forever & P=$!\n\
         $B node recorder --bags-dir {t}/bags --episodes 3 --json > {t}/recorder.json & R=$!\n\
         $B node demand-generator --mode pooling --duration 300 --warmup 60 --drain on --seed 1 --episode 0 --episodes 3 --run-id multi --with-recorder --json > {t}/world.json\n\
         wait $R\nkill -TERM $P\nwait $P\nkill $M\nwait $M || true"
    );
    let (ok, _, err) = in_netns(&script);
    assert!(ok, "long-running episodes failed:\n{err}");
    let lines = |f: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(tmp.path().join(f))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let (world, bags) = (lines("world.json"), lines("recorder.json"));
    assert_eq!((world.len(), bags.len()), (3, 3), "{err}");
    for k in 0..3u64 {
        let (expected, _) = in_process_episode(Mode::Pooling, 300, 60, true, "fixed:30", k);
        let expected_json: serde_json::Value =
            serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
        let w = &world[k as usize];
        assert_eq!(w["run_id"], format!("multi-e{k}"));
        assert_eq!(w["outcome"]["metrics"], expected_json, "episode {k}");
        assert_eq!(w["outcome"]["counters"]["rejected"], serde_json::json!({}));
        assert_eq!(bags[k as usize]["complete"], true);
        let rec = Recording::from_bag(&tmp.path().join(format!("bags/multi-e{k}"))).unwrap();
        assert!(rec.complete() && rec.truncated.is_none());
        assert_eq!(rec.metrics().unwrap(), expected, "bag of episode {k}");
    }
    assert!(
        err.contains("[match_maker] 3 episodes"),
        "the match-maker served all three and stopped on SIGTERM:\n{err}"
    );
}

/// `--clock wall:F`. At 20,000 ticks per second no match-maker keeps up: the world still keeps
/// its pace (it never waits) and counts every tick that ended without its decision (that late
/// batches are applied at the next tick is tested in memory, tests/machines.rs), and the
/// recorder's bag is complete and holds the same served/cancelled requests as the live run. At 10
/// ticks per second the match-maker decides every tick in time and the episode equals the
/// in-process one.
#[test]
fn a_paced_world_never_waits_counts_what_came_late_and_at_an_easy_pace_equals_in_process() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().display();
    let script = format!(
        "for run in fast easy; do\n\
         if [ $run = fast ]; then W='--duration 600 --warmup 0 --drain off --clock wall:20000'; else W='--duration 40 --warmup 10 --drain off --clock wall:10'; fi\n\
         $B node matcher --once & M=$!\n\
         $B node match-maker --policy fixed:5 & P=$!\n\
         $B node recorder --out {t}/bag-$run --json > {t}/recorder-$run.json & R=$!\n\
         $B node demand-generator --seed 1 --episode 0 $W --with-recorder --json > {t}/world-$run.json\n\
         wait $M $P $R\ndone"
    );
    let (ok, _, err) = in_netns(&script);
    assert!(ok, "paced episodes failed:\n{err}");
    let world = |run: &str| -> serde_json::Value {
        let f = tmp.path().join(format!("world-{run}.json"));
        serde_json::from_str(&std::fs::read_to_string(f).unwrap()).unwrap()
    };
    let fast = world("fast");
    let out = &fast["outcome"];
    let handled = |k: &str| out["counters"]["handled"][k].as_u64().unwrap_or(0);
    let ticks = out["metrics"]["ticks"].as_u64().unwrap();
    assert_eq!(ticks, 600);
    // Every tick ended decided in time or missed, and most were missed.
    assert_eq!(
        handled("decisions") + handled("decisions_missed"),
        ticks,
        "{out}"
    );
    assert!(
        handled("decisions_missed") > ticks / 2,
        "{}",
        out["counters"]
    );
    // The world never waited: 600 ticks at 20,000 per second, plus the wait for the consumers'
    // confirmations at the end.
    let wall = out["wall_s"].as_f64().unwrap();
    assert!(wall < 5.0, "{wall} s");
    let rec = Recording::from_bag(&tmp.path().join("bag-fast")).unwrap();
    assert!(
        rec.complete(),
        "the recorder does not wait for decisions of a paced world"
    );
    let live: ridematch::sim::metrics::EpisodeMetrics =
        serde_json::from_value(out["metrics"].clone()).unwrap();
    let from_bag = rec.metrics().unwrap();
    assert_eq!(
        (from_bag.served, from_bag.cancelled, from_bag.requests),
        (live.served, live.cancelled, live.requests)
    );

    let easy = world("easy");
    let (expected, _) = in_process(Mode::Hailing, 40, 10, false, "fixed:5");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(
        easy["outcome"]["metrics"], expected_json,
        "{}",
        easy["outcome"]["counters"]
    );
    assert!(easy["outcome"]["counters"]["handled"]["decisions_missed"].is_null());
    // 50 ticks at 10 per second.
    assert!(easy["outcome"]["wall_s"].as_f64().unwrap() >= 4.9);
}

/// A long episode recorded with `--max-bag-duration`: one finished file per 600 simulated
/// seconds, each holding its span's ticks, read as one bag (ours and rosbags) whose metrics are
/// the in-process episode's.
#[test]
fn a_bag_split_by_duration_holds_each_span_in_its_own_file_and_evaluates_whole() {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let script = format!(
        "O={o}\n\
         $B node matcher --once 2> $O/m.err & M=$!\n\
         $B node match-maker --policy fixed:30 2> $O/mm.err & P=$!\n\
         $B node recorder --out $O/bag --max-bag-duration 600 2> $O/rec.err & R=$!\n\
         $B node demand-generator --mode hailing --duration 1800 --warmup 0 --drain off --seed 1 --episode 0 --with-recorder --json > $O/world.json 2> $O/w.err\n\
         wait $M $P $R",
        o = o.display()
    );
    let (ok, _out, err) = in_netns(&script);
    let read = |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    assert!(ok, "{err}\n{}\n{}", read("w.err"), read("rec.err"));
    let bag = o.join("bag");
    let contents = read_bag(&bag).unwrap();
    assert!(contents.files.len() >= 3, "{:?}", contents.files);
    assert!(contents.truncated.is_none());
    assert!(ridematch::bag::metadata_problems(&bag, &contents).is_empty());
    for (k, f) in contents.files.iter().enumerate() {
        let rec = Recording::from_contents(read_bag(f).unwrap());
        // A file begins with the first sample of its span; a sample of the span before that
        // the recorder takes later (its streams are read in no fixed order, the world at most
        // 8 ticks ahead) still goes in.
        let span = 600 * k as u32..600 * (k as u32 + 1);
        assert!(
            rec.ticks
                .iter()
                .all(|t| span.contains(&t.tick) || t.tick + 16 >= span.start && t.tick < span.start),
            "{} holds ticks of another span",
            f.display()
        );
        assert!(rec.ticks.iter().any(|t| span.contains(&t.tick)));
    }
    let mut per_topic = std::collections::BTreeMap::new();
    for m in &contents.messages {
        *per_topic.entry(m.topic.clone()).or_insert(0u64) += 1;
    }
    let py = python_readers(&bag, false);
    let theirs: std::collections::BTreeMap<String, u64> =
        serde_json::from_value(py["rosbags"].clone()).unwrap();
    assert_eq!(theirs, per_topic, "rosbags reads the files as one bag");
    let rec = Recording::from_contents(contents);
    assert!(rec.complete() && rec.gaps().is_empty());
    let (expected, _) = in_process(Mode::Hailing, 1800, 0, false, "fixed:30");
    assert_eq!(rec.metrics().unwrap(), expected);
}
