//! Topic-level integration tests: the nodes run as separate processes in a private network
//! namespace (`unshare -n`, loopback only), so tests never see each other's traffic and nothing
//! leaves the machine. Needs root (CI runs as root) and the `ros` feature.
#![cfg(feature = "ros")]

mod common;

use ridematch::bag::read_bag;
use ridematch::eval::experiment::run_episode;
use ridematch::eval::replay::{replay, Recording};
use ridematch::matching::Mode;
use ridematch::policy::PolicySpec;
use ridematch::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn venv_python() -> PathBuf {
    root().join(".venv/bin/python")
}

/// Runs `script` with bash in a new network namespace with loopback up; returns (status ok, stdout, stderr).
fn in_netns(script: &str) -> (bool, String, String) {
    // One episode at a time: the nodes of two tests at once on 2 cores starve each other's
    // timeouts (a secure handshake, a paced world, a rejoin), which is not what any test tests.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // RustDDS's event loops stop on an error they only log (`log` crate, shown by RUST_LOG): a
    // test whose participant's loop stopped then shows why in its stderr.
    let full = format!(
        "set -e\nip link set lo up\nexport RUST_LOG=${{RUST_LOG:-{DDS_LOOP_ERRORS}}}\nB={}\ncd {}\n{script}",
        common::ridematch_bin().display(),
        root().display()
    );
    // A hard bound: a node waiting forever (e.g. a `matcher --once` whose episode never started
    // because discovery failed) fails its test instead of hanging the suite. The script writes
    // to files, not pipes: a process that left timeout's process group (another `timeout`
    // inside the script makes its own group) would otherwise hold the pipe open and block the
    // test long after timeout gave up.
    let logs = tempfile::tempdir().unwrap();
    let (out_path, err_path) = (logs.path().join("stdout"), logs.path().join("stderr"));
    let started = std::time::Instant::now();
    let status = Command::new("timeout")
        .args([
            "--kill-after=10",
            &NETNS_SCRIPT_LIMIT_S.to_string(),
            "unshare",
            "--net",
            // Its own PID namespace too, so that nothing the script started outlives it: when
            // unshare dies (timeout's signal), the kernel kills every process in it.
            "--pid",
            "--kill-child",
            "bash",
            "-c",
            &full,
        ])
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .status()
        .expect("unshare runs (util-linux; needs root)");
    let read =
        |p: &Path| String::from_utf8_lossy(&std::fs::read(p).unwrap_or_default()).into_owned();
    let mut err = read(&err_path);
    if status.code() == Some(124) || status.code() == Some(137) {
        err.push_str(&format!(
            "\n[in_netns] the script was killed after {:.0} s (limit {NETNS_SCRIPT_LIMIT_S} s)\n",
            started.elapsed().as_secs_f64()
        ));
    }
    (status.success(), read(&out_path), err)
}

/// Longest one netns script may run before `timeout` kills it (the longest test takes ≈ 60 s).
const NETNS_SCRIPT_LIMIT_S: u32 = 600;

/// The RUST_LOG filter of the nodes in [`in_netns`]: errors of RustDDS's event loop and discovery.
const DDS_LOOP_ERRORS: &str =
    "rustdds::rtps::dp_event_loop=error,rustdds::discovery::discovery=error";

/// How the nodes of a distributed episode talk: flags every node gets, and the netns set-up.
#[derive(Default, Clone)]
struct Link {
    /// e.g. `--max-sample-bytes 1200`
    node_flags: String,
    /// Loopback MTU (Ethernet: 1,500); the kernel's 65,536 when `None`.
    mtu: Option<u32>,
    /// Commands started in the background before the nodes (peers next to the episode); the
    /// script waits for them too.
    beside: String,
}

/// One distributed episode: matcher, match_maker, recorder, demand_generator.
fn distributed_episode(
    bag: &Path,
    world_flags: &str,
    policy: &str,
    link: Link,
) -> serde_json::Value {
    let script = format!(
        "{mtu}F='{flags}'\n{beside}\n\
         $B node matcher --once $F & M=$!\n$B node match-maker --policy {policy} $F & P=$!\n$B node recorder --out {bag} $F & R=$!\n\
         $B node demand-generator {world_flags} $F --seed 1 --episode 0 --run-id test --with-recorder --json\nwait $M $P $R\nwait",
        bag = bag.display(),
        flags = link.node_flags,
        beside = link.beside,
        mtu = link.mtu.map_or(String::new(), |m| format!("ip link set lo mtu {m}\n"))
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "distributed episode failed:\n{err}");
    serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("demand_generator JSON: {e}\n{out}\n{err}"))
}

/// The in-process episode: its metrics and every (tick, request, driver) match, in order.
fn in_process(
    mode: Mode,
    duration_s: u32,
    warmup_s: u32,
    drain: bool,
    policy: &str,
) -> (
    ridematch::sim::metrics::EpisodeMetrics,
    Vec<(u32, u64, u64)>,
) {
    in_process_episode(mode, duration_s, warmup_s, drain, policy, 0)
}

/// Episode `k` of base seed 1 in-process (what `demand-generator --seed 1 --episode k` runs).
fn in_process_episode(
    mode: Mode,
    duration_s: u32,
    warmup_s: u32,
    drain: bool,
    policy: &str,
    k: u64,
) -> (
    ridematch::sim::metrics::EpisodeMetrics,
    Vec<(u32, u64, u64)>,
) {
    let (data, _) = common::manhattan();
    // What the nodes run by default: the `paper` scenario, here shortened as on their command line.
    let mut scenario = ScenarioSpec::load("paper", &common::data_dir()).unwrap();
    scenario.duration_s = duration_s;
    scenario.drain = drain;
    scenario.warmup_s = warmup_s;
    let setup = Setup::from_spec(data, scenario.clone(), scenario.world(Some(mode))).unwrap();
    let seed = episode_seed(SeedPurpose::Evaluation, 1, k);
    let spec = PolicySpec::parse(policy, mode, &common::data_dir()).unwrap();
    let metrics = run_episode(&setup, setup.scenario(seed), seed, spec.build().as_mut()).unwrap();
    // The evaluated policy's matches: from the end of the warm-up (the world's own) on.
    let mut world = setup.warmed_up_world(setup.scenario(seed)).unwrap();
    world.record_events(true);
    let mut p = spec.build();
    p.reset(seed);
    let mut matches = Vec::new();
    while !world.is_done() {
        let preview = p.wants_preview();
        world.step_previewed(preview, |o| p.decide(o)).unwrap();
        for e in world.drain_events() {
            if let ridematch::sim::world::Event::Matched {
                t, request, driver, ..
            } = e
            {
                matches.push((t, request, driver));
            }
        }
    }
    assert_eq!(world.metrics(), metrics);
    (metrics, matches)
}

/// `ridematch evaluate --bag <bag> <extra>`, run to its end.
fn evaluate_bag(bag: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(common::ridematch_bin())
        .args(["evaluate", "--bag"])
        .arg(bag)
        .args(extra)
        .output()
        .unwrap()
}

fn python_readers(bag: &Path, truncated: bool) -> serde_json::Value {
    let mut cmd = Command::new(venv_python());
    cmd.arg(root().join("tests/python/check_bag.py")).arg(bag);
    if truncated {
        cmd.arg("--truncated");
    }
    let out = cmd
        .output()
        .expect("venv python (launch_scripts/test.sh installs it)");
    assert!(
        out.status.success(),
        "check_bag.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn check_distributed_equals_in_process(
    mode: Mode,
    duration_s: u32,
    warmup_s: u32,
    drain: bool,
    policy: &str,
) {
    check_distributed_equals_in_process_over(
        mode,
        duration_s,
        warmup_s,
        drain,
        policy,
        Link::default(),
    );
}

fn check_distributed_equals_in_process_over(
    mode: Mode,
    duration_s: u32,
    warmup_s: u32,
    drain: bool,
    policy: &str,
    link: Link,
) -> serde_json::Value {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    let live = distributed_episode(
        &bag,
        &format!(
            "--mode {} --duration {duration_s} --warmup {warmup_s} --drain {}",
            mode.as_str(),
            if drain { "on" } else { "off" }
        ),
        policy,
        link,
    );
    let (expected, expected_matches) = in_process(mode, duration_s, warmup_s, drain, policy);
    // The same assignments, tick by tick, in the same order.
    let mut live_matches = Vec::new();
    for batch in live["outcome"]["applied"].as_array().unwrap() {
        let t = batch[0].as_u64().unwrap() as u32;
        for a in batch[1].as_array().unwrap() {
            for r in a["requests"].as_array().unwrap() {
                live_matches.push((t, r.as_u64().unwrap(), a["driver"].as_u64().unwrap()));
            }
        }
    }
    assert_eq!(
        live_matches, expected_matches,
        "the distributed run dispatched differently"
    );
    // Through the same text form as the live JSON (serde_json's default float parsing can be
    // 1 ulp off, so a value parsed from text and one converted directly may differ).
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(
        live["outcome"]["metrics"], expected_json,
        "live distributed metrics ≠ in-process"
    );
    assert!(expected.served > 100 && expected.decisions > 0);
    let counters = &live["outcome"]["counters"]["rejected"];
    assert_eq!(
        counters,
        &serde_json::json!({}),
        "a clean run rejects nothing"
    );

    // The evaluator, from the bag alone, gets the same metrics; replaying the recorded demand
    // through the recorded policy reproduces them too.
    let rec = Recording::from_bag(&bag).unwrap();
    assert!(rec.truncated.is_none() && rec.complete() && rec.undecodable == 0);
    assert_eq!(rec.metrics().unwrap(), expected);
    let spec = PolicySpec::parse(policy, mode, &common::data_dir()).unwrap();
    let replayed = replay(&rec, &common::data_dir(), &[spec]).unwrap();
    assert_eq!(replayed[0].episodes[0], expected);
    assert_eq!(rec.decisions.len(), expected.ticks as usize);
    if drain {
        // The drain ran past the window; its arrivals are recorded (and served) but not scored.
        assert!(expected.ticks > duration_s && rec.requests.len() as u64 > expected.requests);
        assert_eq!(expected.still_waiting, 0);
    } else {
        assert_eq!(expected.ticks, duration_s);
        assert_eq!(rec.requests.len() as u64, expected.requests);
    }

    // Every message decodes with the PyPI readers, and they see what we wrote.
    let ours = read_bag(&bag).unwrap();
    let mut per_topic = std::collections::BTreeMap::new();
    for m in &ours.messages {
        *per_topic.entry(m.topic.clone()).or_insert(0u64) += 1;
    }
    let py = python_readers(&bag, false);
    for reader in ["mcap", "rosbags"] {
        let theirs: std::collections::BTreeMap<String, u64> =
            serde_json::from_value(py[reader].clone()).unwrap();
        assert_eq!(
            theirs, per_topic,
            "{reader} decoded a different set of messages"
        );
    }
    let meta = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    assert!(meta.contains(&format!("message_count: {}", ours.messages.len())));

    // As a Jazzy tool sees it: version 8 metadata, the distro, and per topic the same RIHS01 hash
    // in metadata.yaml, in the channel and from rosbags' hashing of the bag's own schema (and of
    // its Jazzy type store for the standard types).
    let jazzy = &py["jazzy"];
    assert_eq!(jazzy["version"], 8);
    assert_eq!(jazzy["ros_distro"], "jazzy");
    assert_eq!(
        jazzy["metadata_records"]["rosbag2"],
        serde_json::json!(["ROS_DISTRO", "serialized_metadata"])
    );
    let topics = jazzy["topics"].as_object().unwrap();
    assert_eq!(
        topics.len(),
        ridematch::protocol::topics::RECORDED.len() + 1
    );
    for t in ridematch::protocol::topics::RECORDED
        .iter()
        .chain([&&ridematch::protocol::topics::MAP])
    {
        let seen = &topics[t.name];
        for key in ["metadata_hash", "channel_hash", "rosbags_hash"] {
            assert_eq!(seen[key], t.type_hash, "{}: {key}", t.name);
        }
        if let Some(h) = seen.get("jazzy_store_hash") {
            assert_eq!(
                h, t.type_hash,
                "{}: Jazzy's own definition hashes differently",
                t.name
            );
        }
    }
    assert!(topics["/clock"].get("jazzy_store_hash").is_some());
    // One row per request: the scored ones add up to the metrics.
    let rows = ridematch::eval::replay::request_rows(&rec).unwrap();
    assert_eq!(rows.len(), rec.requests.len());
    let scored: Vec<_> = rows.iter().filter(|r| r.scored).collect();
    assert_eq!(scored.len() as u64, expected.requests);
    let served: Vec<_> = scored.iter().filter(|r| r.matched_s.is_some()).collect();
    assert_eq!(served.len() as u64, expected.served);
    assert_eq!(
        scored.iter().filter(|r| r.outcome == "cancelled").count() as u64,
        expected.cancelled
    );
    let matching: u32 = served
        .iter()
        .map(|r| r.matched_s.unwrap() - r.requested_s)
        .sum();
    assert_eq!(matching as f64, expected.total_matching_s);
    let pickup: f64 = served.iter().map(|r| r.planned_pickup_s.unwrap()).sum();
    assert!((pickup - expected.total_pickup_s).abs() < 1e-6 * expected.total_pickup_s.max(1.0));
    for r in &rows {
        if let Some(p) = r.pooled_with {
            let partner = rows.iter().find(|q| q.request == p).unwrap();
            assert_eq!(partner.pooled_with, Some(r.request));
            assert_eq!((partner.matched_s, partner.driver), (r.matched_s, r.driver));
        }
    }
    assert_eq!(
        served.iter().filter(|r| r.pooled_with.is_some()).count() as u64,
        expected.pooled,
        "pooled riders"
    );

    // The bag's map of every tick equals the map rebuilt from the recorded world messages.
    let maps: Vec<String> = ours
        .messages
        .iter()
        .filter(|m| m.topic == ridematch::protocol::topics::MAP.name)
        .map(|m| {
            ridematch::protocol::msgs::cdr_decode::<
                    ridematch::protocol::msgs::foxglove_msgs::GeoJSON,
                >(&m.data)
                .unwrap()
                .geojson
        })
        .collect();
    let last_tick = rec.ticks.iter().map(|t| t.tick).max().unwrap();
    assert_eq!(maps.len() as u32, last_tick + 1, "one map per tick");
    let mut view = ridematch::protocol::mapview::MapView::new();
    rec.requests.iter().for_each(|r| view.request(r));
    rec.driver_states.iter().for_each(|d| view.driver(d));
    rec.events.iter().for_each(|e| view.event(e));
    let mut drawn_matches = 0;
    for (t, live) in maps.iter().enumerate() {
        let snap = view.render(t as u32).unwrap();
        drawn_matches += snap.matches.len();
        assert_eq!(live, &snap.geojson(), "map of tick {t}");
    }
    assert_eq!(
        drawn_matches,
        rows.iter().filter(|r| r.matched_s.is_some()).count()
    );

    // rosbag2's other storage: rosbags-convert writes the bag as sqlite3 (.db3); the evaluator
    // reads that too and gets the same metrics.
    let db3 = tmp.path().join("db3");
    let out = Command::new(root().join(".venv/bin/rosbags-convert"))
        .arg("--src")
        .arg(&bag)
        .arg("--dst")
        .arg(&db3)
        .args(["--dst-storage", "sqlite3"])
        .output()
        .expect("rosbags-convert (launch_scripts/test.sh installs it)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let from_db3 = Recording::from_bag(&db3).unwrap();
    assert!(from_db3.complete() && from_db3.undecodable == 0);
    assert_eq!(from_db3.metrics().unwrap(), expected);

    // The timeline is simulated time: tick 0 at 0 s, the last tick after warm-up and episode.
    assert_eq!(
        jazzy["log_time_ns"],
        serde_json::json!([0, (warmup_s + expected.ticks) as u64 * 1_000_000_000])
    );
    live
}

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

/// A keystore made by `launch_scripts/keystore.sh`, as a user makes one.
#[cfg(feature = "security")]
fn keystore(dir: &Path, deny: &[&str]) {
    let mut cmd = Command::new(root().join("launch_scripts/keystore.sh"));
    cmd.arg(dir).env("RIDEMATCH_BIN", common::ridematch_bin());
    for d in deny {
        cmd.args(["--deny", d]);
    }
    let out = cmd.output().expect("bash runs keystore.sh");
    assert!(
        out.status.success(),
        "keystore.sh failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// DDS Security: every node authenticated with its own identity and permissions, traffic
/// encrypted. The secured episode equals the in-process run and its bag; next to it, an
/// unauthenticated Cyclone DDS participant reads nothing of any world topic and none of its
/// decisions, assignments (real driver and request ids) or JOINED is taken, and a recorder
/// without the keystore never sees the episode.
#[cfg(feature = "security")]
#[test]
fn a_secured_episode_equals_in_process_and_an_unauthenticated_peer_gets_nothing_in_or_out() {
    let tmp = tempfile::tempdir().unwrap();
    let ks = tmp.path().join("keystore");
    keystore(&ks, &[]);
    let t = tmp.path().display();
    check_distributed_equals_in_process_over(
        Mode::Hailing,
        600,
        0,
        false,
        "fixed:30",
        Link {
            node_flags: format!("--keystore {}", ks.display()),
            beside: format!(
                "timeout 60 {py} tests/python/dds_peer.py outsider > {t}/outsider.json &\n\
                 (timeout 15 $B node recorder --out {t}/plain 2> {t}/plain.err || true) &\nsleep 1",
                py = venv_python().display()
            ),
            ..Link::default()
        },
    );
    let text = std::fs::read_to_string(tmp.path().join("outsider.json")).unwrap();
    let outsider: serde_json::Value = serde_json::from_str(&text).unwrap();
    eprintln!("outsider: {outsider}");
    for (topic, n) in outsider["received"].as_object().unwrap() {
        assert_eq!(
            n.as_u64(),
            Some(0),
            "the outsider read {n} samples of {topic}"
        );
    }
    for (topic, n) in outsider["matched_writers"].as_object().unwrap() {
        assert_eq!(
            n.as_u64(),
            Some(0),
            "the outsider matched {n} writers of {topic}"
        );
    }
    assert!(outsider["sent"].as_u64().unwrap() > 1_000);
    let plain = std::fs::read_to_string(tmp.path().join("plain.err")).unwrap();
    assert!(!plain.contains("recording episode"), "{plain}");
    assert!(!tmp.path().join("plain").exists());
}

/// Access control: with a keystore whose match_maker permissions lack `/match/assignments`, the
/// match_maker cannot create that writer and exits naming the topic; the world, with nobody to
/// decide, gives up after its start-up timeout, and nothing is matched.
#[cfg(feature = "security")]
#[test]
fn a_node_whose_permissions_lack_a_topic_cannot_publish_there() {
    let tmp = tempfile::tempdir().unwrap();
    let ks = tmp.path().join("keystore");
    keystore(&ks, &["match_maker:rt/match/assignments"]);
    let script = format!(
        // The keystore as SROS2 users give it: through the environment.
        "export ROS_SECURITY_ENABLE=true ROS_SECURITY_KEYSTORE={ks}\nF=''\nO={t}\n\
         (timeout 30 $B node matcher --once --idle-timeout 5 $F 2> $O/matcher.err || true) &\n\
         (set +e; timeout 30 $B node match-maker --policy fixed:10 $F 2> $O/mm.err; echo $? > $O/mm.rc) &\n\
         (set +e; timeout 30 $B node demand-generator --mode hailing --duration 60 --startup-timeout 8 $F > $O/world.json 2> $O/world.err; echo $? > $O/world.rc)\nwait",
        ks = ks.display(),
        t = tmp.path().display()
    );
    let (ok, _, err) = in_netns(&script);
    assert!(ok, "{err}");
    let read = |f: &str| std::fs::read_to_string(tmp.path().join(f)).unwrap();
    let mm = read("mm.err");
    assert_ne!(read("mm.rc").trim(), "0", "{mm}");
    assert!(
        mm.contains("rt/match/assignments") && mm.contains("not allowed by security"),
        "{mm}"
    );
    assert_ne!(read("world.rc").trim(), "0", "{}", read("world.err"));
    assert!(
        read("world.err").contains("no match_maker"),
        "{}",
        read("world.err")
    );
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

#[test]
fn a_recorder_killed_with_sigkill_leaves_a_readable_bag() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    let world_log = tmp.path().join("world.log");
    // A long, busy episode; kill the recorder once it has flushed some chunks (waiting up to
    // 180 s: on a loaded machine start-up alone can take a while). The world then reports that
    // the recorder stopped (expected) and the others are stopped.
    let script = format!(
        "$B node matcher --once & M=$!\n$B node match-maker --policy fixed:10 & P=$!\n$B node recorder --out {bag} & R=$!\n\
         ($B node demand-generator --duration 3600 --demand-scale 2 --decision-timeout 3 --with-recorder > {log} 2>&1 || true) & W=$!\n\
         s=0; while [ $SECONDS -lt 180 ]; do s=$(stat -c %s {bag}/bag_0.mcap 2>/dev/null || echo 0); [ \"$s\" -gt 200000 ] && break; sleep 0.01; done\n\
         kill -9 $R\nwait $W || true\nkill $M $P 2>/dev/null || true\necho killed-at $s after $SECONDS s",
        bag = bag.display(),
        log = world_log.display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "{err}");
    let world = std::fs::read_to_string(&world_log).unwrap_or_default();
    let killed_at: u64 = out
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no killed-at line: {out}"));
    assert!(
        killed_at > 200_000,
        "the recorder had not written 200 kB when it was killed ({out}); the world said:\n{world}\n{err}"
    );
    let contents = read_bag(&bag).unwrap();
    assert!(
        contents.truncated.is_some(),
        "a killed recorder leaves no footer"
    );
    assert!(
        contents.messages.len() > 1000,
        "only {} messages survived",
        contents.messages.len()
    );
    let rec = Recording::from_contents(contents);
    assert_eq!(rec.undecodable, 0, "every surviving message decodes");
    assert!(rec.episode.is_some() && !rec.complete());
    let py = python_readers(&bag, true);
    let decoded: u64 = py["mcap"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| !k.starts_with('_'))
        .map(|(_, v)| v.as_u64().unwrap())
        .sum();
    assert!(
        decoded as usize >= rec.requests.len() + rec.ticks.len(),
        "python decoded {decoded}"
    );
    // `evaluate` refuses the cut bag unless told to evaluate what it holds.
    let evaluate = |extra: &[&str]| evaluate_bag(&bag, extra);
    let refused = evaluate(&[]);
    assert!(!refused.status.success());
    let why = String::from_utf8_lossy(&refused.stderr);
    assert!(
        why.contains("cut short") && why.contains("--allow-partial"),
        "{why}"
    );
    let partial = evaluate(&["--allow-partial"]);
    assert!(
        partial.status.success(),
        "{}",
        String::from_utf8_lossy(&partial.stderr)
    );
    assert!(String::from_utf8_lossy(&partial.stderr).contains("warning: the bag is cut short"));
}

/// SIGTERM (and SIGINT) make the recorder finish its bag, footer, summary and metadata, and exit
/// 0; `evaluate` still says the episode is incomplete. A bag without metadata.yaml, or a FIFO
/// where a bag file should be, is refused with a clear error instead of trusted or hung on.
#[test]
fn a_recorder_stopped_with_sigterm_finishes_its_bag_and_evaluate_refuses_partial_bags() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    let script = format!(
        "$B node matcher --once & M=$!\n$B node match-maker --policy fixed:10 & P=$!\n$B node recorder --out {bag} & R=$!\n\
         ($B node demand-generator --duration 3600 --decision-timeout 3 --with-recorder > /dev/null 2>&1 || true) & W=$!\n\
         for i in $(seq 1 3000); do s=$(stat -c %s {bag}/bag_0.mcap 2>/dev/null || echo 0); [ \"$s\" -gt 100000 ] && break; sleep 0.01; done\n\
         kill -TERM $R; wait $R; echo recorder-exit $?\nwait $W || true\nkill $M $P 2>/dev/null || true",
        bag = bag.display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "{err}");
    assert!(out.contains("recorder-exit 0"), "{out}\n{err}");
    let contents = read_bag(&bag).unwrap();
    assert!(
        contents.truncated.is_none(),
        "a finished bag has its footer: {:?}",
        contents.truncated
    );
    assert!(ridematch::bag::metadata_problems(&bag, &contents).is_empty());
    let rec = Recording::from_contents(contents);
    assert!(rec.episode.is_some() && !rec.complete() && rec.undecodable == 0);
    // The indexed readers (summary, chunk indexes) open it, not only a linear scan.
    let py = python_readers(&bag, false);
    assert!(py["rosbags"]["/ride/tick"].as_u64().unwrap() > 0);
    let evaluate = evaluate_bag;
    let refused = evaluate(&bag, &[]);
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("ends before the episode's last tick")
    );
    assert!(evaluate(&bag, &["--allow-partial"]).status.success());
    // No metadata.yaml: refused, and evaluated only when allowed.
    std::fs::remove_file(bag.join("metadata.yaml")).unwrap();
    let o = evaluate(&bag, &[]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("metadata.yaml is missing"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A FIFO: never opened (it would block), refused at once.
    let fifo_dir = tmp.path().join("fifo");
    std::fs::create_dir(&fifo_dir).unwrap();
    let fifo = fifo_dir.join("x_0.mcap");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let o = evaluate(&fifo_dir, &[]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds no .mcap or .db3 file"));
    let o = evaluate(&fifo, &[]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a regular file"));
}

/// Runs the Cyclone DDS peer scenario next to `nodes` (shell lines) in one namespace; returns the
/// peer's JSON and the files the nodes wrote their JSON to.
fn with_cyclone_peer(
    scenario: &str,
    nodes: &str,
) -> (
    serde_json::Value,
    std::collections::HashMap<String, serde_json::Value>,
    tempfile::TempDir,
) {
    let tmp = tempfile::tempdir().unwrap();
    let script = format!(
        "O={out}\n{nodes}\ntimeout 90 {py} tests/python/dds_peer.py {scenario} > $O/peer.json\nwait",
        out = tmp.path().display(),
        py = venv_python().display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{scenario} failed:\n{err}");
    let mut files = std::collections::HashMap::new();
    for e in std::fs::read_dir(tmp.path()).unwrap() {
        let p = e.unwrap().path();
        let text = std::fs::read_to_string(&p).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("{}: {e}\n{text}\n{err}", p.display()));
        files.insert(p.file_stem().unwrap().to_string_lossy().to_string(), v);
    }
    (files["peer"].clone(), files, tmp)
}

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

/// Reads `<dir>/<name>.json` written by a node (`--json`) or a peer.
fn json_file(dir: &Path, name: &str, log: &str) -> serde_json::Value {
    let p = dir.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&p).unwrap_or_default();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}\n{text}\n{log}", p.display()))
}

fn rejected(v: &serde_json::Value, reason: &str) -> u64 {
    v["rejected"][reason].as_u64().unwrap_or(0)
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

/// Runs an episode's nodes, `kill -9`s `victim` after a few seconds, and returns for each
/// survivor (name → (exit code, seconds from the kill to its exit, stderr)).
/// Per survivor: exit code, seconds from the kill to its exit, its stderr, and its stderr as it
/// was 2 s after the kill.
type Survivors = std::collections::HashMap<String, (String, f64, String, String)>;

fn kill_one(victim: &str) -> Survivors {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let nodes = [
        ("matcher", "matcher --once --idle-timeout 3"),
        (
            "match_maker",
            "match-maker --policy fixed:10 --match-timeout 2 --idle-timeout 3",
        ),
        (
            "world",
            "demand-generator --duration 30000 --decision-timeout 6",
        ),
    ];
    let mut script = format!("O={}\n", o.display());
    for (name, cmd) in nodes {
        if name == victim {
            script += &format!("$B node {cmd} > /dev/null 2> $O/{name}.err & V=$!\n");
        } else {
            script += &format!(
                "(set +e; $B node {cmd} > /dev/null 2> $O/{name}.err; echo $? > $O/{name}.rc; date +%s.%N > $O/{name}.end) &\n"
            );
        }
    }
    // Kill it a second into the episode (a whole hour runs in a few seconds without a recorder).
    script += "for i in $(seq 1 300); do grep -q 'joined by its match_maker' $O/world.err 2>/dev/null && break; sleep 0.1; done\n\
               sleep 1\ndate +%s.%N > $O/kill\nkill -9 $V\n\
               sleep 2\nfor f in $O/*.err; do cp $f $f.at2s; done\nwait\n";
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    let read = |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    let killed: f64 = read("kill").trim().parse().unwrap();
    nodes
        .iter()
        .filter(|(n, _)| *n != victim)
        .map(|(n, _)| {
            let end: f64 = read(&format!("{n}.end"))
                .trim()
                .parse()
                .unwrap_or_else(|_| {
                    panic!(
                        "{n} did not exit after kill -9 of {victim}:\n{}\n{err}",
                        read(&format!("{n}.err"))
                    )
                });
            (
                n.to_string(),
                (
                    read(&format!("{n}.rc")).trim().to_string(),
                    end - killed,
                    read(&format!("{n}.err")),
                    read(&format!("{n}.err.at2s")),
                ),
            )
        })
        .collect()
}

#[test]
fn kill_9_of_any_node_ends_the_others_within_a_bound_and_names_the_cause() {
    // (victim, survivor, bound in seconds, what the survivor's last words must say). Bounds: the
    // survivor's timeout plus scheduling slack; the world outlives the match_maker by its
    // decision timeout when the matcher dies (it reports what it saw: no decision).
    let cases = [
        (
            "matcher",
            "match_maker",
            2.0 * 2.0 + 4.0,
            "the matcher did not answer",
        ),
        ("matcher", "world", 4.0 + 6.0 + 4.0, "no decision for tick"),
        ("world", "match_maker", 3.0 + 4.0, "nothing arrived for"),
        (
            "world",
            "matcher",
            3.0 + 4.0,
            "the episode's world sent nothing",
        ),
        ("match_maker", "world", 6.0 + 4.0, "no decision for tick"),
        (
            "match_maker",
            "matcher",
            6.0 + 3.0 + 4.0,
            "the episode's world sent nothing",
        ),
    ];
    for victim in ["matcher", "world", "match_maker"] {
        let survivors = kill_one(victim);
        for (v, survivor, bound, words) in cases {
            if v != victim {
                continue;
            }
            let (rc, after_s, err, at_2s) = &survivors[survivor];
            // Heartbeats: the survivor noticed the dead peer within 2 s, by name.
            let gone = format!("no heartbeat from the {victim}");
            assert!(
                at_2s.contains(&gone),
                "{survivor} had not noticed within 2 s that the {victim} is gone:\n{at_2s}"
            );
            assert_ne!(
                rc, "0",
                "{survivor} exited 0 after kill -9 of {victim}:\n{err}"
            );
            assert!(
                *after_s < bound,
                "{survivor} took {after_s:.1} s (bound {bound} s) after kill -9 of {victim}:\n{err}"
            );
            assert!(
                err.contains(words),
                "{survivor} after kill -9 of {victim} did not say {words:?}:\n{err}"
            );
        }
    }
}

#[test]
fn a_restarted_matcher_is_picked_up_and_the_episode_equals_the_uninterrupted_one() {
    // kill -9 of the matcher a second into the episode, the same command again half a second
    // later: the match_maker's next try reaches the new matcher and the lockstep episode ends
    // exactly as without the restart.
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let script = format!(
        "O={o}\n\
         $B node matcher > /dev/null 2> $O/m1.err & M=$!\n\
         $B node match-maker --policy fixed:10 --match-timeout 3 2> $O/mm.err &\n\
         $B node demand-generator --duration 3600 --decision-timeout 20 --json > $O/world.json 2> $O/w.err & W=$!\n\
         for i in $(seq 1 300); do grep -q 'joined by its match_maker' $O/w.err 2>/dev/null && break; sleep 0.1; done\n\
         sleep 1\nkill -9 $M\nsleep 0.5\n\
         $B node matcher --once > /dev/null 2> $O/m2.err &\n\
         wait $W\nwait",
        o = o.display()
    );
    let (ok, _out, err) = in_netns(&script);
    let read = |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    assert!(ok, "{err}\n{}\n{}", read("w.err"), read("mm.err"));
    let world = json_file(o, "world", &err);
    let (expected, _) = in_process(Mode::Hailing, 3600, 0, false, "fixed:10");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(world["outcome"]["metrics"], expected_json);
    // The restart happened mid-episode: one call went unanswered and was sent again.
    let mm = read("mm.err");
    assert!(mm.contains("no MatchBatch answer for tick"), "{mm}");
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

/// `matcher --once` bounds its wait for an episode (a script that never starts its world fails
/// instead of hanging); a serving matcher waits as long as it takes.
#[test]
fn a_matcher_once_without_an_episode_gives_up_after_its_startup_timeout_and_says_why() {
    // Timed inside the script: the test may first wait its turn for the namespace lock.
    let script = "set +e\n\
         $B node matcher --once --startup-timeout 2 2> once.err; echo once-rc $? after $SECONDS s\n\
         timeout 4 $B node matcher --startup-timeout 1 2> serving.err; echo serving-rc $?\n\
         cat once.err";
    let tmp = tempfile::tempdir().unwrap();
    let script = format!("cd {}\n{script}", tmp.path().display());
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "{err}");
    assert!(out.contains("once-rc 1 after"), "--once must fail: {out}");
    let after: u64 = out
        .split("once-rc 1 after ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next()?.parse().ok())
        .unwrap();
    assert!(after < 30, "gave up {after} s after start-up: {out}");
    assert!(
        out.contains("no episode started within 2s"),
        "the reason: {out}"
    );
    assert!(
        out.contains("serving-rc 124"),
        "a serving matcher outlives --startup-timeout (killed by timeout): {out}"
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
    // the default 30 s.
    let script = format!(
        "$B node matcher & M=$!\n$B node match-maker --policy fixed:30 & P=$!\n$B node recorder --out {t}/bag & R=$!\n\
         env -u LD_LIBRARY_PATH {env} {v}/bin/python tests/python/rclpy_peer.py > {t}/peer.json & PEER=$!\n\
         $B node demand-generator --duration 120 --json --with-recorder --extra-readers 1 --startup-timeout 240 > {t}/world.json\n\
         wait $PEER; kill $M; wait $P $R",
        t = tmp.path().display(),
        v = venv.display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "rclpy episode failed:\n{err}");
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
            "{n} not seen: {}",
            peer["nodes"]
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

/// A recorded 7,200-s lockstep hailing episode (`fixed:10`, seed 1) in `o` whose `victim`
/// (`match_maker` or `recorder`) gets kill -9 a second after the episode started and the same
/// command again 0.5 s later. Fails with the nodes' logs unless every node ends well and the
/// world's metrics equal the in-process episode's after one `<victim>_rejoined`; returns those
/// metrics and a reader of the files in `o` (`world.json`, `<node>.err`, `<victim>_restarted.err`).
fn restarted_episode<'a>(
    o: &'a Path,
    victim: &str,
) -> (
    ridematch::sim::metrics::EpisodeMetrics,
    impl Fn(&str) -> String + 'a,
) {
    let command = |node: &str| match node {
        "match_maker" => "match-maker --policy fixed:10 --idle-timeout 90".to_string(),
        "recorder" => format!("recorder --out {}/bag --idle-timeout 90", o.display()),
        other => panic!("no restart test for {other}"),
    };
    let (victim_var, other_var) = if victim == "match_maker" {
        ("P", "R")
    } else {
        ("R", "P")
    };
    let script = format!(
        "O={o}\n\
         $B node matcher > /dev/null 2> $O/matcher.err & M=$!\n\
         $B node {mm} 2> $O/match_maker.err & P=$!\n\
         $B node {rec} 2> $O/recorder.err & R=$!\n\
         $B node demand-generator --duration 7200 --with-recorder --decision-timeout 90 --json > $O/world.json 2> $O/world.err & W=$!\n\
         for i in $(seq 1 300); do grep -q 'joined by its match_maker' $O/world.err 2>/dev/null && break; sleep 0.1; done\n\
         sleep 1\nkill -9 ${victim_var}\nsleep 0.5\n\
         $B node {again} 2> $O/{victim}_restarted.err & V=$!\n\
         wait $W\nwait $V\nwait ${other_var}\nkill $M\nwait $M || true",
        o = o.display(),
        mm = command("match_maker"),
        rec = command("recorder"),
        again = command(victim),
    );
    let (ok, _out, err) = in_netns(&script);
    let read = move |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    assert!(
        ok,
        "{err}\n{}\n{}\n{}",
        read("world.err"),
        read(&format!("{victim}.err")),
        read(&format!("{victim}_restarted.err"))
    );
    // In lockstep the world's result is the uninterrupted run's, after exactly one takeover.
    let world = json_file(o, "world", &err);
    let (expected, _) = in_process(Mode::Hailing, 7200, 0, false, "fixed:10");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(world["outcome"]["metrics"], expected_json);
    assert_eq!(
        world["outcome"]["counters"]["handled"][format!("{victim}_rejoined")],
        1,
        "{}",
        read("world.err")
    );
    (expected, read)
}

/// kill -9 of the match-maker a second into a recorded lockstep episode, the same command again
/// half a second later: the world holds the tick, takes the new match-maker once the old one has
/// been silent for 1.5 s, sends it the snapshot of that tick, and the episode and its bag equal
/// the uninterrupted in-process run. (rustdds keeps the dead match-maker's readers matched until
/// their participant's 50-s lease ends, and a reliable writer holds at most 8,192 unacknowledged
/// samples: the world can pause until then, so the timeouts here outlast the lease.)
#[test]
fn a_restarted_match_maker_rejoins_and_the_episode_and_bag_equal_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let (expected, read) = restarted_episode(o, "match_maker");
    let mm2 = read("match_maker_restarted.err");
    assert!(mm2.contains("took over episode"), "{mm2}");
    let rec = Recording::from_bag(&o.join("bag")).unwrap();
    assert!(rec.complete() && rec.truncated.is_none());
    assert_eq!(
        rec.metrics().unwrap(),
        expected,
        "the bag of the restarted episode"
    );
    assert_eq!(rec.decisions.len(), expected.ticks as usize);
}

/// kill -9 of the recorder mid-episode, then the same command again: the world holds (lockstep)
/// until the new recorder has joined, the episode equals the uninterrupted one, and the bag
/// directory holds the repaired first file and the next one, read as one bag (ours and rosbags),
/// with the ticks the recorder missed recorded as a gap that `evaluate` reports.
#[test]
fn a_restarted_recorder_continues_the_bag_in_the_next_file_and_evaluate_reports_the_gap() {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let (expected, read) = restarted_episode(o, "recorder");
    let rec2 = read("recorder_restarted.err");
    assert!(rec2.contains("took this recorder"), "{rec2}");

    // Two files, the first repaired (finished), listed in metadata.yaml; one bag to every reader.
    let bag = o.join("bag");
    for f in ["bag_0.mcap", "bag_1.mcap"] {
        let bytes = std::fs::read(bag.join(f)).unwrap();
        assert!(bytes.ends_with(b"\x89MCAP0\r\n"), "{f} is finished");
    }
    let contents = read_bag(&bag).unwrap();
    assert_eq!(contents.files.len(), 2);
    assert!(contents.truncated.is_none(), "{:?}", contents.truncated);
    assert!(ridematch::bag::metadata_problems(&bag, &contents).is_empty());
    let mut per_topic = std::collections::BTreeMap::new();
    for m in &contents.messages {
        *per_topic.entry(m.topic.clone()).or_insert(0u64) += 1;
    }
    let py = python_readers(&bag, false);
    for reader in ["mcap", "rosbags"] {
        let theirs: std::collections::BTreeMap<String, u64> =
            serde_json::from_value(py[reader].clone()).unwrap();
        assert_eq!(theirs, per_topic, "{reader} reads the two files as one bag");
    }

    // The gap: the ticks the bag lacks, from its WorldTicks, as the recorder noted them.
    let rec = Recording::from_contents(contents);
    assert!(rec.complete());
    let gaps = rec.gaps();
    assert_eq!(gaps.len(), 1, "{gaps:?}");
    let (first, last) = gaps[0];
    assert!(
        first > 0 && last >= first && last < expected.ticks,
        "{gaps:?}"
    );
    let meta = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    assert!(
        meta.contains(&format!("ridematch_gaps: \"{first}-{last}\"")),
        "{meta}"
    );
    // Every tick outside the gap is whole: its requests are the world's.
    let in_gap = |t: u32| (first..=last).contains(&t);
    assert!(rec.ticks.iter().all(|t| !in_gap(t.tick)));
    assert!(rec.requests.iter().all(|r| !in_gap(r.stamp.sec as u32)));

    // evaluate names the gap and refuses; with --allow-partial it evaluates what is there.
    let evaluate = |extra: &[&str]| evaluate_bag(&bag, extra);
    let refused = evaluate(&[]);
    let why = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        why.contains(&format!("ticks {first}–{last} are missing")),
        "{why}"
    );
    let partial = evaluate(&["--allow-partial", "--json"]);
    assert!(
        partial.status.success(),
        "{}",
        String::from_utf8_lossy(&partial.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&partial.stdout).unwrap();
    assert_eq!(v["gaps"], serde_json::json!([[first, last]]));
}

/// ROS 2's own lifecycle clients (rclpy, lifecycle_msgs) drive the nodes: a managed match-maker
/// and world wait unconfigured, refuse an unavailable transition, run the episode once configured
/// and activated (equal to in-process), and a shutdown stops the match-maker and the (unmanaged,
/// active) matcher cleanly, with the transition events published.
#[test]
fn rclpy_lifecycle_clients_configure_activate_and_shut_down_the_nodes() {
    let (venv, env) = rclpy_env();
    let tmp = tempfile::tempdir().unwrap();
    let script = format!(
        "$B node matcher 2> {t}/m.err & M=$!\n\
         $B node match-maker --policy fixed:30 --episodes forever --lifecycle 2> {t}/mm.err & P=$!\n\
         $B node demand-generator --mode hailing --duration 120 --warmup 0 --drain off --seed 1 --episode 0 --json --lifecycle > {t}/world.json 2> {t}/w.err & W=$!\n\
         env -u LD_LIBRARY_PATH {env} {v}/bin/python tests/python/lifecycle_peer.py > {t}/peer.json\n\
         wait $W\nwait $P\nwait $M",
        t = tmp.path().display(),
        v = venv.display()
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

/// What one node of a [`paused_episode`] left: its exit status, stdout (its `--json`) and
/// stderr.
struct NodeEnd {
    rc: String,
    json: String,
    err: String,
}

impl NodeEnd {
    fn json(&self) -> serde_json::Value {
        serde_json::from_str(self.json.lines().last().unwrap_or_default())
            .unwrap_or_else(|e| panic!("not JSON ({e}):\n{}\n{}", self.json, self.err))
    }
}

/// The four nodes in lockstep on a 2-hour hailing episode (fixed:10); a second after the world
/// is joined, `victim` is stopped with SIGSTOP for `pause_s` seconds and continued with
/// SIGCONT. `victim_env` goes before the victim's command (e.g. `RIDEMATCH_POLL_GUARD=off`),
/// `extra` after every command of the node it names. Returns every node's end, by name.
fn paused_episode(
    o: &Path,
    victim: &str,
    pause_s: u32,
    victim_env: &str,
    extra: &[(&str, &str)],
) -> std::collections::HashMap<String, NodeEnd> {
    let nodes = [
        ("matcher", "matcher --once --json"),
        ("match_maker", "match-maker --policy fixed:10 --json"),
        ("recorder", "recorder --out $O/bag --json"),
        (
            "world",
            "demand-generator --duration 7200 --with-recorder --json",
        ),
    ];
    let mut script = format!("O={}\n", o.display());
    for (i, (name, cmd)) in nodes.iter().enumerate() {
        let env = if *name == victim { victim_env } else { "" };
        let more = extra
            .iter()
            .filter(|(n, _)| n == name)
            .map(|(_, f)| *f)
            .collect::<Vec<_>>()
            .join(" ");
        script +=
            &format!("env {env} $B node {cmd} {more} > $O/{name}.out 2> $O/{name}.err & P{i}=$!\n");
        if *name == victim {
            script += &format!("V=$P{i}\n");
        }
    }
    script += &format!(
        "for i in $(seq 1 600); do grep -q 'joined by its match_maker' $O/world.err 2>/dev/null && break; sleep 0.1; done\n\
         sleep 1\nkill -STOP $V\nsleep {pause_s}\nkill -CONT $V\nset +e\n"
    );
    for (i, (name, _)) in nodes.iter().enumerate() {
        script += &format!("wait $P{i}; echo $? > $O/{name}.rc\n");
    }
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    node_ends(o, nodes.iter().map(|n| n.0))
}

/// What the script left of each node `<name>`: `<name>.rc`, `.out`, `.err` in `o`.
fn node_ends<'a>(
    o: &Path,
    names: impl Iterator<Item = &'a str>,
) -> std::collections::HashMap<String, NodeEnd> {
    let read = |f: &str| std::fs::read_to_string(o.join(f)).unwrap_or_default();
    names
        .map(|n| {
            (
                n.to_string(),
                NodeEnd {
                    rc: read(&format!("{n}.rc")).trim().to_string(),
                    json: read(&format!("{n}.out")),
                    err: read(&format!("{n}.err")),
                },
            )
        })
        .collect()
}

/// Every node ended with status 0, and the world's result and the bag equal the uninterrupted
/// in-process run of `duration_s` (hailing, fixed:10).
fn check_episode_is_exact(
    o: &Path,
    ends: &std::collections::HashMap<String, NodeEnd>,
    duration_s: u32,
    what: &str,
) {
    for (name, end) in ends {
        assert_eq!(end.rc, "0", "{what}: {name} failed:\n{}", end.err);
    }
    let (expected, _) = in_process(Mode::Hailing, duration_s, 0, false, "fixed:10");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    assert_eq!(
        ends["world"].json()["outcome"]["metrics"],
        expected_json,
        "{what}: the world's result"
    );
    let rec = Recording::from_bag(&o.join("bag")).unwrap();
    assert!(rec.complete() && rec.truncated.is_none() && rec.gaps().is_empty());
    assert_eq!(rec.metrics().unwrap(), expected, "{what}: the bag");
}

/// SIGSTOP for 3 s, then SIGCONT, of each of the four nodes mid-episode: Linux hands every
/// waiting epoll of the stopped process an EINTR, which used to end RustDDS's event loops for
/// good (the node never heard or sent anything again). Now the interrupted waits are counted and
/// go on, and the episode and its bag equal the uninterrupted run.
#[test]
fn a_3_s_pause_of_any_node_leaves_the_episode_and_its_bag_exact() {
    for victim in ["matcher", "match_maker", "recorder", "world"] {
        let tmp = tempfile::tempdir().unwrap();
        let ends = paused_episode(tmp.path(), victim, 3, "", &[]);
        check_episode_is_exact(tmp.path(), &ends, 7200, &format!("{victim} paused 3 s"));
        let end = &ends[victim];
        let json = end.json();
        assert!(
            json["poll_interrupts"].as_u64().unwrap_or(0) >= 1,
            "the paused {victim} saw no interrupted wait: {json}\n{}",
            end.err
        );
    }
}

/// A 2-hour episode whose `victim` is stopped for 60 s mid-episode, with the world's decision
/// timeout (90 s) and the others' idle timeouts (120 s) outlasting the pause and RustDDS's 50-s
/// lease; checked equal to the in-process run.
fn exact_episode_after_a_60_s_pause(
    o: &Path,
    victim: &str,
) -> std::collections::HashMap<String, NodeEnd> {
    let long = "--idle-timeout 120";
    let ends = paused_episode(
        o,
        victim,
        60,
        "",
        &[
            ("world", "--decision-timeout 90"),
            ("matcher", long),
            ("recorder", long),
            ("match_maker", long),
        ],
    );
    check_episode_is_exact(o, &ends, 7200, &format!("{victim} paused 60 s"));
    ends
}

/// The match_maker stopped for 60 s, longer than RustDDS keeps a silent participant (50 s): its
/// peers drop it, and heard again under the same GUID it would never be matched on a topic
/// again. In lockstep the world holds the tick (its decision timeout raised to 90 s; with the
/// default 30 s it gives up and every node exits non-zero, naming the missing decision); the
/// continued match_maker sees that it did not run for 60 s, replaces its participant, rejoins
/// from the world's snapshot, and the episode goes on exactly.
#[test]
fn a_60_s_pause_of_the_match_maker_holds_the_world_and_the_episode_goes_on_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let ends = exact_episode_after_a_60_s_pause(tmp.path(), "match_maker");
    assert!(
        ends["world"]
            .err
            .contains("no heartbeat from the match_maker"),
        "the world did not notice the silent match_maker:\n{}",
        ends["world"].err
    );
}

/// The world stopped for 60 s: its peers drop its participant (50 s) and wait (their idle
/// timeouts raised to 120 s); the continued world sees that it did not run for 60 s, hands its
/// episode over to a new participant (its peers check the key, answer RESUMED and skip what it
/// sends again), and the episode and its bag go on exactly.
#[test]
fn a_60_s_pause_of_the_world_hands_its_episode_over_and_it_goes_on_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let ends = exact_episode_after_a_60_s_pause(tmp.path(), "world");
    let world = &ends["world"];
    assert_eq!(
        world.json()["outcome"]["counters"]["handled"]["participant_restarts"],
        1,
        "{}",
        world.err
    );
    assert!(world.err.contains("handing it over"), "{}", world.err);
    for peer in ["match_maker", "recorder"] {
        let handled = &ends[peer].json()["counters"]["handled"];
        assert_eq!(handled["world_handovers"], 1, "{peer}: {handled}");
    }
}

/// With the guard off (`RIDEMATCH_POLL_GUARD=off`), a 3-s pause ends the paused node's DDS loops
/// as RustDDS alone would: the node notices within 2 s, replaces its participant
/// (`participant_restarts`) and rejoins — the matcher serves on, the match_maker takes the
/// world's snapshot, the recorder continues its bag in the next file, the ticks it could not
/// hear a gap, the world hands its episode over to the new participant (its peers check the
/// handover's key, answer RESUMED and skip what it sends again that they hold) — and the episode
/// equals the uninterrupted run.
#[test]
fn a_node_whose_dds_loops_die_replaces_its_participant_and_the_episode_stays_exact() {
    let (expected, _) = in_process(Mode::Hailing, 7200, 0, false, "fixed:10");
    let expected_json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&expected).unwrap()).unwrap();
    for victim in ["world", "matcher", "match_maker", "recorder"] {
        let tmp = tempfile::tempdir().unwrap();
        // The match_maker sends a call the dead matcher never answered again after 10 s (by
        // then the new matcher is there). The timeouts outlast RustDDS's 50-s lease: until it
        // ends, the peers keep the dead participant's readers matched, and a reliable writer
        // blocks once 8,192 samples wait for their acknowledgement (the world holds meanwhile).
        let long = "--idle-timeout 90";
        let ends = paused_episode(
            tmp.path(),
            victim,
            3,
            "RIDEMATCH_POLL_GUARD=off",
            &[
                ("match_maker", "--match-timeout 10 --idle-timeout 90"),
                ("world", "--decision-timeout 90"),
                ("matcher", long),
                ("recorder", long),
            ],
        );
        for (name, end) in &ends {
            assert_eq!(end.rc, "0", "{victim} healed: {name} failed:\n{}", end.err);
        }
        let v = &ends[victim];
        assert!(
            v.err.contains("DDS participant stopped working") && v.err.contains("replacing it"),
            "{victim} did not say it replaced its participant:\n{}",
            v.err
        );
        let json = v.json();
        let restarts = if victim == "recorder" {
            &json["counters"]["handled"]["participant_restarts"]
        } else if victim == "world" {
            &json["outcome"]["counters"]["handled"]["participant_restarts"]
        } else if victim == "matcher" {
            &json["handled"]["participant_restarts"]
        } else {
            &json["counters"]["handled"]["participant_restarts"]
        };
        assert_eq!(restarts, 1, "{victim}: {json}");
        assert_eq!(
            ends["world"].json()["outcome"]["metrics"],
            expected_json,
            "{victim} healed: the world's result\n{}",
            ends["world"].err
        );
        let rec = Recording::from_bag(&tmp.path().join("bag")).unwrap();
        if victim == "recorder" {
            // Continued in the next file; what it could not hear (if anything) is a gap, noted
            // in metadata.yaml.
            assert!(rec.complete(), "the healed recorder's bag is not whole");
            assert_eq!(read_bag(&tmp.path().join("bag")).unwrap().files.len(), 2);
            let meta = std::fs::read_to_string(tmp.path().join("bag/metadata.yaml")).unwrap();
            match rec.gaps().as_slice() {
                [] => assert_eq!(
                    rec.metrics().unwrap(),
                    expected,
                    "the healed recorder's bag"
                ),
                [(first, last)] => assert!(
                    meta.contains(&format!("ridematch_gaps: \"{first}-{last}\"")),
                    "{meta}"
                ),
                more => panic!("more than one gap: {more:?}"),
            }
        } else {
            assert!(rec.complete() && rec.gaps().is_empty());
            assert_eq!(rec.metrics().unwrap(), expected, "{victim} healed: the bag");
        }
        if victim == "world" {
            // Its peers took the handover and skipped what they held.
            for peer in ["match_maker", "recorder"] {
                let handled = &ends[peer].json()["counters"]["handled"];
                assert_eq!(handled["world_handovers"], 1, "{peer}: {handled}");
            }
        }
    }
}

/// The stop signals go to one thread: SIGUSR1 is logged and ignored (the matcher serves on),
/// SIGHUP stops a serving matcher cleanly (exit 0, as SIGTERM and SIGINT do), and a node still
/// starting up (a match-maker waiting for its matcher) ends at once on SIGTERM with 128 + 15.
#[test]
fn stop_signals_stop_a_node_cleanly_and_sigusr1_is_ignored() {
    let tmp = tempfile::tempdir().unwrap();
    let script = format!(
        "O={}\n$B node matcher 2> $O/matcher.err & M=$!\n\
         for i in $(seq 1 300); do grep -q 'ready as' $O/matcher.err && break; sleep 0.1; done\n\
         kill -USR1 $M\nsleep 1\nkill -0 $M\necho alive > $O/alive\nkill -HUP $M\nset +e\nwait $M; echo $? > $O/matcher.rc\n\
         $B node match-maker --policy fixed:10 --startup-timeout 60 2> $O/match_maker.err & P=$!\n\
         sleep 2\nkill -TERM $P\nwait $P; echo $? > $O/match_maker.rc\n",
        tmp.path().display()
    );
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    let read = |f: &str| std::fs::read_to_string(tmp.path().join(f)).unwrap_or_default();
    let matcher = read("matcher.err");
    assert_eq!(
        read("alive").trim(),
        "alive",
        "SIGUSR1 ended the matcher:\n{matcher}"
    );
    assert!(matcher.contains("ignoring SIGUSR1"), "{matcher}");
    assert!(matcher.contains("stopping on SIGHUP"), "{matcher}");
    assert_eq!(read("matcher.rc").trim(), "0", "{matcher}");
    let mm = read("match_maker.err");
    assert_eq!(read("match_maker.rc").trim(), "143", "{mm}");
    assert!(mm.contains("stopping on SIGTERM"), "{mm}");
}

/// Two hosts: network namespaces joined by a veth pair with an Ethernet MTU (1,500), the world
/// and the recorder on one, the match-maker and matcher on the other, every node on
/// `--all-interfaces` (discovery by multicast over the link, samples below one datagram).
/// `shape` runs on both ends of the link first (e.g. a `tc qdisc`); with `cut_s`, the link goes
/// down for that long a second into the episode and comes back. Returns the nodes' ends.
fn two_hosts(
    o: &Path,
    shape: &str,
    cut_s: Option<u32>,
    duration_s: u32,
) -> std::collections::HashMap<String, NodeEnd> {
    // Link-local addresses, inside namespaces this test makes and removes.
    let mut script = format!(
        "O={o}\nS=$RANDOM$RANDOM\nA=rmA$S\nZ=rmZ$S\n\
         trap 'ip netns del $A 2>/dev/null; ip netns del $Z 2>/dev/null' EXIT\n\
         ip netns add $A\nip netns add $Z\n\
         ip link add va type veth peer name vb\nip link set va netns $A\nip link set vb netns $Z\n\
         for end in \"$A va 169.254.77.1\" \"$Z vb 169.254.77.2\"; do set -- $end\n\
           ip -n $1 link set lo up\n ip -n $1 addr add $3/24 dev $2\n ip -n $1 link set $2 mtu 1500 up\n\
           ip -n $1 route add 224.0.0.0/4 dev $2\n\
           SHAPE_DEV=$2 ip netns exec $1 bash -c '{shape}'\n\
         done\n",
        o = o.display(),
    );
    let nodes = [
        ("matcher", "Z", "matcher --once --json"),
        ("match_maker", "Z", "match-maker --policy fixed:10 --json"),
        ("recorder", "A", "recorder --out $O/bag --json"),
        (
            "world",
            "A",
            &*format!("demand-generator --duration {duration_s} --with-recorder --json"),
        ),
    ];
    for (i, (name, host, cmd)) in nodes.iter().enumerate() {
        script += &format!(
            "ip netns exec ${host} $B node {cmd} --all-interfaces > $O/{name}.out 2> $O/{name}.err & P{i}=$!\n"
        );
    }
    if let Some(cut) = cut_s {
        script += &format!(
            "for i in $(seq 1 600); do grep -q 'joined by its match_maker' $O/world.err 2>/dev/null && break; sleep 0.1; done\n\
             sleep 1\nip -n $A link set va down\ndate +%s.%N > $O/cut\nsleep {cut}\nip -n $A link set va up\n\
             ip -n $A route add 224.0.0.0/4 dev va\n"
        );
    }
    script += "set +e\n";
    for (i, (name, _, _)) in nodes.iter().enumerate() {
        script += &format!("wait $P{i}; echo $? > $O/{name}.rc\n");
    }
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    node_ends(o, nodes.iter().map(|n| n.0))
}

/// Two hosts over a veth pair (MTU 1,500), the link shaped by a token bucket (8 mbit/s, 32 kB
/// burst, 30 ms queue: it delays and drops datagrams): the episode and its bag equal
/// in-process.
#[test]
fn two_hosts_over_a_shaped_1500_byte_link_give_the_in_process_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let ends = two_hosts(
        tmp.path(),
        "tc qdisc add dev $SHAPE_DEV root tbf rate 8mbit burst 32kb latency 30ms",
        None,
        1800,
    );
    check_episode_is_exact(tmp.path(), &ends, 1800, "a shaped link");
}

/// The same two hosts with the link cut for 5 s mid-episode and restored: the protocol repairs
/// what was lost, the episode and its bag equal in-process.
#[test]
fn two_hosts_whose_link_is_cut_for_5_s_finish_the_episode_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let ends = two_hosts(tmp.path(), "true", Some(5), 3600);
    check_episode_is_exact(tmp.path(), &ends, 3600, "a 5-s cut");
}
