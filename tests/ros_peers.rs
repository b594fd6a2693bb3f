//! Topic-level integration tests (nodes as processes in private network namespaces; root and
//! the `ros` feature). Independent peers: Cyclone DDS readers and writers, a genuine rclpy node, rosidl's type hashes, lifecycle clients.
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ridematch::eval::replay::Recording;
use ridematch::matching::Mode;
use ros_support::*;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A 10,000-assignment batch over DDS on a link with a 1,500-byte MTU (loopback set to it, as on
/// Ethernet): the match_maker's `MatchBatch` to the matcher (rustdds to rustdds) and its
/// `Assignments` to a Cyclone DDS world travel in parts below 1,200 bytes and arrive whole and
/// optimal (every request waits where one driver is); a Cyclone client calling `MatchBatch` in
/// parts gets the same 10,000. A single ≈ 1 MB sample, which Cyclone fragments, is also sent.
#[test]
fn a_10000_assignment_batch_travels_in_parts_over_a_1500_byte_mtu_and_arrives_whole() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "big-batch",
        "ip link set lo mtu 1500
\
         F='--json --service-mapping cyclone --max-sample-bytes 1200'
\
         $B node matcher --once $F > $O/matcher.json &
\
         $B node match-maker --policy first-dispatch --match-timeout 60 $F > $O/match_maker.json &",
    );
    eprintln!("{peer:#}");
    let whole_batch = |v: &serde_json::Value, what: &str| {
        for k in ["assignments", "drivers", "requests", "at_the_driver"] {
            assert_eq!(v[k].as_u64(), Some(10_000), "{what}: {k} in {v}");
        }
        assert_eq!(v["f_pick_s"].as_f64(), Some(0.0), "{what}: {v}");
    };
    let topic = &peer["topic"];
    assert_eq!(
        topic["first_batch"],
        serde_json::json!([[50_000, [50_001]]])
    );
    whole_batch(topic, "Assignments");
    let parts: Vec<u64> = serde_json::from_value(topic["parts"].clone()).unwrap();
    assert!(parts.len() > 100, "{topic}");
    assert_eq!(
        parts,
        (0..parts.len() as u64).collect::<Vec<_>>(),
        "parts in order, each once"
    );
    assert_eq!(topic["parts_said"], serde_json::json!([parts.len()]));
    assert_eq!(topic["decision_match"].as_bool(), Some(true));
    let in_parts = &peer["service_in_parts"];
    whole_batch(in_parts, "MatchBatch in parts");
    assert_eq!(in_parts["answer_ok"].as_bool(), Some(true));
    assert_eq!(
        in_parts["acks_ok"].as_u64(),
        Some(in_parts["calls"].as_u64().unwrap() - 1)
    );
    // rustdds readers do reassemble a sample that Cyclone DDS sent in fragments (only rustdds's
    // own fragments are broken), so even a single ≈ 1 MB call is answered.
    let whole = &peer["service_whole_sample"];
    assert_eq!(whole["answered"].as_bool(), Some(true), "{whole}");
    for k in ["assignments", "at_the_driver"] {
        assert_eq!(whole[k].as_u64(), Some(10_000), "{k} in {whole}");
    }
    let matcher = &files["matcher"]["handled"];
    // Tick 0's batch of one, tick 1's of 10,000, the peer's in parts and (when it arrives) whole.
    let whole_answered = peer["service_whole_sample"]["answered"] == true;
    assert_eq!(
        matcher["batches"].as_u64(),
        Some(3 + u64::from(whole_answered)),
        "{matcher}"
    );
    assert!(
        matcher["batch_parts"].as_u64().unwrap() > 1_000,
        "{matcher}"
    );
    let mm = &files["match_maker"]["counters"]["handled"];
    assert_eq!(mm["batches_in_parts"].as_u64(), Some(1), "{mm}");
}

#[test]
fn match_maker_and_matcher_take_crafted_input_from_cyclone_dds_and_refuse_bad_samples() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "crafted-world",
        "$B node matcher --once --json --service-mapping cyclone > $O/matcher.json &\n\
         $B node match-maker --policy first-dispatch --json --service-mapping cyclone > $O/match_maker.json &",
    );
    // Drivers 11 and 12 wait at the origins of requests 1 and 2: the optimum sends each to its own.
    let pairs: Vec<(u64, Vec<u64>)> = peer["assignments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            (
                a["driver"].as_u64().unwrap(),
                serde_json::from_value(a["requests"].clone()).unwrap(),
            )
        })
        .collect();
    assert_eq!(pairs, vec![(11, vec![1]), (12, vec![2])]);
    let d = &peer["decisions"];
    assert_eq!(
        (
            d[0]["tick"].as_u64(),
            d[0]["match"].as_bool(),
            d[0]["unmatched"].as_u64(),
            d[0]["idle_drivers"].as_u64()
        ),
        (Some(0), Some(true), Some(2), Some(2))
    );
    // Tick 1: only the valid new request 8 waits (7 came stamped in the past).
    assert_eq!(
        (
            d[1]["tick"].as_u64(),
            d[1]["unmatched"].as_u64(),
            d[1]["idle_drivers"].as_u64()
        ),
        (Some(1), Some(1), Some(0))
    );
    let rejected = &files["match_maker"]["counters"]["rejected"];
    for reason in [
        "unknown_node",
        "bad_coordinates",
        "zone_mismatch",
        "duplicate_id",
        "bad_field",
        "bad_stamp",
        "undecodable",
        "time_backwards",
    ] {
        assert_eq!(rejected[reason].as_u64(), Some(1), "{reason}: {rejected}");
    }
    // The service called directly over the rmw_cyclonedds request/reply mapping.
    let good = &peer["service_good"];
    assert_eq!(good["ok"].as_bool(), Some(true));
    let served: Vec<(u64, u64)> = good["assignments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            (
                a["driver"].as_u64().unwrap(),
                a["requests"][0].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(served, vec![(32, 21), (31, 22)]);
    assert_eq!(peer["service_bad"]["ok"].as_bool(), Some(false));
    assert!(peer["service_bad"]["error"]
        .as_str()
        .unwrap()
        .contains("not finite"));
    assert!(peer["service_bad_mode"]["error"]
        .as_str()
        .unwrap()
        .contains("teleport"));
    assert_eq!(
        files["matcher"]["rejected"]["bad_coordinates"].as_u64(),
        Some(1)
    );
    // Rejections are also logged to /rosout (KeepLast(1) there: at least the last one arrives).
    let logs = peer["rosout_warnings"].as_array().unwrap();
    assert!(
        logs.iter()
            .any(|l| l.as_str().unwrap().contains("rejected")),
        "{logs:?}"
    );
}

#[test]
fn a_cyclone_dds_reader_sees_every_message_and_can_call_match_batch() {
    let (peer, files, _tmp) = with_cyclone_peer(
        "observer",
        "$B node matcher --service-mapping cyclone & MP=$!\n\
         $B node match-maker --policy fixed:30 --service-mapping cyclone &\n\
         ($B node demand-generator --duration 120 --json --extra-readers 1 > $O/world.json; sleep 2; kill $MP) &",
    );
    let world = &files["world"]["outcome"]["metrics"];
    assert_eq!(peer["requests"].as_u64(), world["requests"].as_u64());
    let totals: Vec<u64> = serde_json::from_value(peer["totals"].clone()).unwrap();
    assert_eq!(
        vec![
            peer["requests"].as_u64().unwrap(),
            peer["driver_states"].as_u64().unwrap(),
            peer["events"].as_u64().unwrap()
        ],
        totals,
        "the peer missed messages"
    );
    assert_eq!(
        (
            peer["ticks"].as_u64(),
            peer["clock"].as_u64(),
            peer["done"].as_bool()
        ),
        (Some(121), Some(121), Some(true))
    );
    assert_eq!(peer["episode"]["duration_s"].as_u64(), Some(120));
    assert!(peer["request_ids_increase"].as_bool().unwrap());
    assert_eq!(peer["service"]["ok"].as_bool(), Some(true));
    assert_eq!(peer["service"]["assignments"].as_u64(), Some(20));
}

/// A script line that waits until three nodes logging to `<dir>/*.err` have said `ready as` (at
/// most 30 s), then 2 s more: an rclpy peer started then finds their endpoints made (a Fast DDS
/// peer that joins while several nodes are still making them may never learn some: docs/ROS.md,
/// the one-peer stalls, cause 5).
fn three_nodes_up(dir: &std::path::Path) -> String {
    format!(
        "for i in $(seq 1 300); do [ $(cat {}/*.err | grep -c 'ready as') -ge 3 ] && break; sleep 0.1; done\nsleep 2\n",
        dir.display()
    )
}

/// The rclpy venv and the environment its peers run in (docs/ROS.md's "rclpy" recipe):
/// `ridematch_msgs` from build/msg-install, Fast DDS as the RMW. Run it under
/// `env -u LD_LIBRARY_PATH` so the torch libraries stay out of the peer.
fn rclpy_env() -> (PathBuf, String) {
    let venv = root().join(".venv-ros");
    let install = root().join("build/msg-install");
    assert!(
        venv.join("bin/python").exists() && install.join(".msg-sha256").exists(),
        "launch_scripts/test.sh installs rclpy and builds msg/ (ensure_ros_peer)"
    );
    let env = format!(
        "PYTHONPATH={i}/lib/python3.11/site-packages LD_LIBRARY_PATH={i}/lib AMENT_PREFIX_PATH={i}:{v} RMW_IMPLEMENTATION=rmw_fastrtps_cpp",
        i = install.display(),
        v = venv.display()
    );
    (venv, env)
}

/// A genuine rclpy node (PyPI `ros-rclpy` on rmw_fastrtps_cpp, Fast DDS) with the `ridematch_msgs`
/// types the real rosidl generators built from msg/ (launch_scripts/setup.sh: ensure_ros_peer),
/// next to a live episode: it sees the four nodes by name and every writer attributed to its node,
/// receives every sample of every topic, follows /clock with use_sim_time, reads the nodes'
/// parameters and gets from MatchBatch the assignments `ridematch match` computes.
#[test]
fn a_genuine_rclpy_node_sees_everything_and_matches_like_the_cli() {
    let (venv, env) = rclpy_env();
    let tmp = tempfile::tempdir().unwrap();
    // The peer reads the graph and every node's parameters before it subscribes (each service
    // call bounded at 2 × 10 s, asked up to 3 times): the world waits for its readers longer than
    // the default 30 s. It joins once the three nodes are up ([`three_nodes_up`]).
    let script = format!(
        "$B node matcher 2> {t}/matcher.err & M=$!\n$B node match-maker --policy fixed:30 2> {t}/match_maker.err & P=$!\n\
         $B node recorder --out {t}/bag 2> {t}/recorder.err & R=$!\n\
         {up}\
         env -u LD_LIBRARY_PATH {env} {v}/bin/python tests/python/rclpy_peer.py > {t}/peer.json & PEER=$!\n\
         $B node demand-generator --duration 120 --json --with-recorder --extra-readers 1 --startup-timeout 240 > {t}/world.json 2> {t}/world.err\n\
         wait $PEER; kill $M; wait $P $R",
        t = tmp.path().display(),
        v = venv.display(),
        up = three_nodes_up(tmp.path())
    );
    let (ok, _out, err) = in_netns(&script);
    let logs: String = ["matcher", "match_maker", "recorder", "world"]
        .iter()
        .map(|n| {
            let log = std::fs::read_to_string(tmp.path().join(format!("{n}.err")));
            format!("== {n}\n{}\n", log.unwrap_or_default())
        })
        .collect();
    assert!(ok, "rclpy episode failed:\n{err}\n{logs}");
    let peer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("peer.json")).unwrap())
            .unwrap();
    assert!(peer.get("failed").is_none(), "the rclpy peer: {peer}");
    eprintln!(
        "the rclpy peer read the graph and parameters in {} s (service calls per node: {})",
        peer["before_subscribing_s"], peer["parameter_attempts"]
    );
    let world: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("world.json")).unwrap())
            .unwrap();

    for n in ["demand_generator", "match_maker", "matcher", "recorder"] {
        assert!(
            peer["nodes"].as_array().unwrap().iter().any(|x| x == n),
            "{n} not seen: {} (first seen at, s: {})\n{logs}",
            peer["nodes"],
            peer["nodes_seen_at_s"]
        );
    }
    for t in ridematch::protocol::topics::RECORDED {
        let writers = peer["writers"][t.name].as_array().unwrap();
        let expected = t.publisher.split(' ').next().unwrap();
        assert_eq!(writers.len(), 1, "{}: {writers:?}", t.name);
        assert_eq!(
            writers[0]["node"], expected,
            "{} attributed to {}",
            t.name, writers[0]["node"]
        );
        assert_eq!(writers[0]["type"], (t.ros_type)());
    }
    // Every sample of every stream, as many as the world's totals (and as it reports).
    let (counts, totals) = (&peer["counts"], &peer["totals"]);
    for k in ["requests", "driver_states", "events", "ticks"] {
        assert_eq!(
            counts[k], totals[k],
            "{k}: rclpy got {} of {}",
            counts[k], totals[k]
        );
    }
    assert_eq!(totals["done"], true);
    assert_eq!(counts["clock"], totals["ticks"]);
    assert_eq!(counts["requests"], world["outcome"]["metrics"]["requests"]);
    assert_eq!(counts["episode"], 1);
    // use_sim_time: the rclpy clock stands at the last /clock (tick 120).
    assert_eq!(peer["sim_now_ns"], 120_000_000_000u64);
    assert_eq!(peer["last_clock_ns"], 120_000_000_000u64);
    // Parameters through rcl_interfaces' services.
    let params = &peer["parameters"];
    assert_eq!(params["match_maker"]["policy"], "fixed:30", "{params}");
    assert_eq!(params["demand_generator"]["duration_s"], 120, "{params}");
    assert_eq!(params["demand_generator"]["mode"], "hailing", "{params}");
    let episode_seed = Recording::from_bag(&tmp.path().join("bag"))
        .unwrap()
        .episode()
        .unwrap()
        .seed;
    assert_eq!(
        params["demand_generator"]["seed"],
        episode_seed.to_string(),
        "the u64 seed, exact: {params}"
    );
    assert_eq!(params["matcher"]["exit_after_episode"], false, "{params}");
    assert!(params["recorder"].is_object(), "{params}");
    // MatchBatch from rclpy = `ridematch match` on the same pool.
    let service = &peer["service"];
    assert_eq!(service["ok"], true, "{service}");
    let batch = tmp.path().join("batch.json");
    std::fs::write(&batch, peer["batch"].to_string()).unwrap();
    let cli = Command::new(common::ridematch_bin())
        .arg("match")
        .arg(&batch)
        .output()
        .unwrap();
    assert!(
        cli.status.success(),
        "{}",
        String::from_utf8_lossy(&cli.stderr)
    );
    let cli: serde_json::Value = serde_json::from_slice(&cli.stdout).unwrap();
    let mut from_cli: Vec<(u64, Vec<u64>)> = cli["assignments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            (
                d["driver"].as_u64().unwrap(),
                serde_json::from_value(d["requests"].clone()).unwrap(),
            )
        })
        .collect();
    from_cli.sort();
    let from_rclpy: Vec<(u64, Vec<u64>)> =
        serde_json::from_value(service["assignments"].clone()).unwrap();
    assert!(from_rclpy.len() >= 10, "{service}");
    assert_eq!(from_rclpy, from_cli);
    let f_pick = cli["f_pick_s"].as_f64().unwrap();
    assert!((service["f_pick_s"].as_f64().unwrap() - f_pick).abs() < 1e-6 * f_pick.max(1.0));
}

/// The RIHS01 hash of every interface type equals the one the real rosidl generators wrote for
/// msg/ (build/msg-install/share/ridematch_msgs/{msg,srv}/*.json), and for lifecycle_msgs the
/// one of ROS 2's own package.
#[test]
fn type_hashes_equal_the_rosidl_generators() {
    use ridematch::protocol::msgs::{ridematch_msgs as rm, RosMessage};
    let share = root().join("build/msg-install/share/ridematch_msgs");
    assert!(
        share.exists(),
        "launch_scripts/test.sh builds msg/ (ensure_ros_peer)"
    );
    fn check<T: RosMessage>(share: &Path) {
        let file = share
            .join(T::KIND)
            .join(format!("{}.json", T::NAME.split('_').next().unwrap()));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let name = T::ros_type();
        let hash = v["type_hashes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|h| h["type_name"] == name.as_str())
            .unwrap_or_else(|| panic!("{name} not in {}", file.display()))["hash_string"]
            .clone();
        assert_eq!(hash, T::TYPE_HASH, "{name}");
    }
    check::<rm::Assignment>(&share);
    check::<rm::Assignments>(&share);
    check::<rm::DemandShock>(&share);
    check::<rm::DriverState>(&share);
    check::<rm::Episode>(&share);
    check::<rm::MatchDecision>(&share);
    check::<rm::NodeCounters>(&share);
    check::<rm::Progress>(&share);
    check::<rm::RideEvent>(&share);
    check::<rm::RideRequest>(&share);
    check::<rm::WorldTick>(&share);
    check::<rm::WorldSnapshot>(&share);
    check::<rm::MatchBatchRequest>(&share);
    check::<rm::MatchBatchResponse>(&share);
    // lifecycle_msgs as ROS 2 ships it (rclpy's venv has the generators' output).
    use ridematch::protocol::msgs::lifecycle_msgs as lc;
    let share = root().join(".venv-ros/share/lifecycle_msgs");
    check::<lc::State>(&share);
    check::<lc::Transition>(&share);
    check::<lc::TransitionDescription>(&share);
    check::<lc::TransitionEvent>(&share);
    check::<lc::ChangeStateRequest>(&share);
    check::<lc::ChangeStateResponse>(&share);
    check::<lc::GetStateRequest>(&share);
    check::<lc::GetStateResponse>(&share);
    check::<lc::GetAvailableStatesResponse>(&share);
    check::<lc::GetAvailableTransitionsResponse>(&share);
}

/// ROS 2's own lifecycle clients (rclpy, lifecycle_msgs) drive the nodes: a managed match-maker
/// and world wait unconfigured, refuse an unavailable transition, run the episode once configured
/// and activated (equal to in-process), and a shutdown stops the match-maker and the (unmanaged,
/// active) matcher cleanly, with the transition events published.
#[test]
fn rclpy_lifecycle_clients_configure_activate_and_shut_down_the_nodes() {
    let (venv, env) = rclpy_env();
    let tmp = tempfile::tempdir().unwrap();
    // The peer joins once the three nodes are up ([`three_nodes_up`]). A matcher the peer could
    // not shut down is stopped 30 s after it, and the test says so.
    let script = format!(
        "$B node matcher 2> {t}/m.err & M=$!\n\
         $B node match-maker --policy fixed:30 --episodes forever --lifecycle 2> {t}/mm.err & P=$!\n\
         $B node demand-generator --mode hailing --duration 120 --warmup 0 --drain off --seed 1 --episode 0 --json --lifecycle > {t}/world.json 2> {t}/w.err & W=$!\n\
         {up}\
         env -u LD_LIBRARY_PATH {env} {v}/bin/python tests/python/lifecycle_peer.py > {t}/peer.json\n\
         wait $W\nwait $P\n(sleep 30; kill $M 2>/dev/null) &\nset +e\nwait $M",
        t = tmp.path().display(),
        v = venv.display(),
        up = three_nodes_up(tmp.path())
    );
    let (ok, _out, err) = in_netns(&script);
    let read = |f: &str| std::fs::read_to_string(tmp.path().join(f)).unwrap_or_default();
    assert!(
        ok,
        "{err}\n{}\n{}\n{}",
        read("w.err"),
        read("mm.err"),
        read("m.err")
    );
    let peer: serde_json::Value = serde_json::from_str(&read("peer.json")).unwrap();
    let s = |id: u8, label: &str| serde_json::json!([id, label]);
    assert_eq!(
        peer["initial"]["match_maker"],
        s(1, "unconfigured"),
        "{peer}"
    );
    assert_eq!(peer["initial"]["demand_generator"], s(1, "unconfigured"));
    assert_eq!(peer["initial"]["matcher"], s(3, "active"));
    assert_eq!(
        peer["match_maker_transitions"],
        serde_json::json!([
            [1, "configure", "unconfigured", "inactive"],
            [5, "shutdown", "unconfigured", "finalized"]
        ])
    );
    assert_eq!(
        peer["states"],
        serde_json::json!(["unconfigured", "inactive", "active", "finalized"])
    );
    assert_eq!(peer["graph"].as_array().unwrap().len(), 7);
    assert_eq!(peer["activate_unconfigured"], false);
    assert_eq!(peer["configure"], true);
    assert_eq!(peer["activate"], true);
    assert_eq!(peer["match_maker_active"], s(3, "active"));
    assert_eq!(peer["world"], serde_json::json!([true, true]));
    assert_eq!(peer["world_left"], true);
    assert_eq!(peer["shutdown"], true);
    assert_eq!(peer["matcher_shutdown"], true);
    assert_eq!(
        peer["events"],
        serde_json::json!([
            ["configure", "unconfigured", "inactive"],
            ["activate", "inactive", "active"],
            ["shutdown", "active", "finalized"]
        ])
    );
    let world: serde_json::Value = serde_json::from_str(&read("world.json")).unwrap();
    let (expected, _) = in_process(Mode::Hailing, 120, 0, false, "fixed:30");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(world["outcome"]["metrics"], expected_json);
    assert!(read("mm.err").contains("waiting to be activated"));
}
