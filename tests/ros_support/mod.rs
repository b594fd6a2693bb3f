//! What the topic-level tests share: private network namespaces, distributed episodes against
//! their in-process twins, bag checks. Each `tests/ros_*.rs` file is one concern.
#![allow(dead_code)]

use crate::common;
use ridematch::bag::read_bag;
use ridematch::eval::experiment::run_episode;
use ridematch::eval::replay::{replay, Recording};
use ridematch::matching::Mode;
use ridematch::policy::PolicySpec;
use ridematch::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn venv_python() -> PathBuf {
    root().join(".venv/bin/python")
}

/// Runs `script` with bash in a new network namespace with loopback up; returns (status ok, stdout, stderr).
pub fn in_netns(script: &str) -> (bool, String, String) {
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
pub const NETNS_SCRIPT_LIMIT_S: u32 = 600;

/// The RUST_LOG filter of the nodes in [`in_netns`]: errors of RustDDS's event loop and discovery.
pub const DDS_LOOP_ERRORS: &str =
    "rustdds::rtps::dp_event_loop=error,rustdds::discovery::discovery=error";

/// How the nodes of a distributed episode talk: flags every node gets, and the netns set-up.
#[derive(Default, Clone)]
pub struct Link {
    /// e.g. `--max-sample-bytes 1200`
    pub node_flags: String,
    /// Loopback MTU (Ethernet: 1,500); the kernel's 65,536 when `None`.
    pub mtu: Option<u32>,
    /// Commands started in the background before the nodes (peers next to the episode); the
    /// script waits for them too.
    pub beside: String,
    /// Flags of the recorder alone (e.g. `--live 8765`).
    pub recorder_flags: String,
    /// Commands run after the other nodes started and before the world starts the episode
    /// (e.g. waiting for a peer to be ready).
    pub before_world: String,
}

/// One distributed episode: matcher, match_maker, recorder, demand_generator.
pub fn distributed_episode(
    bag: &Path,
    world_flags: &str,
    policy: &str,
    link: Link,
) -> serde_json::Value {
    let script = format!(
        "{mtu}F='{flags}'\n{beside}\n\
         $B node matcher --once $F & M=$!\n$B node match-maker --policy {policy} $F & P=$!\n$B node recorder --out {bag} $F {recorder} & R=$!\n{before_world}\n\
         $B node demand-generator {world_flags} $F --seed 1 --episode 0 --run-id test --with-recorder --json\nwait $M $P $R\nwait",
        bag = bag.display(),
        flags = link.node_flags,
        beside = link.beside,
        recorder = link.recorder_flags,
        before_world = link.before_world,
        mtu = link.mtu.map_or(String::new(), |m| format!("ip link set lo mtu {m}\n"))
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "distributed episode failed:\n{err}");
    serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("demand_generator JSON: {e}\n{out}\n{err}"))
}

/// The in-process episode: its metrics and every (tick, request, driver) match, in order.
pub fn in_process(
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
pub fn in_process_episode(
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
pub fn evaluate_bag(bag: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(common::ridematch_bin())
        .args(["evaluate", "--bag"])
        .arg(bag)
        .args(extra)
        .output()
        .unwrap()
}

pub fn python_readers(bag: &Path, truncated: bool) -> serde_json::Value {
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

pub fn check_distributed_equals_in_process(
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

pub fn check_distributed_equals_in_process_over(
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
        ridematch::protocol::topics::RECORDED.len() + 2
    );
    for t in ridematch::protocol::topics::RECORDED.iter().chain([
        &&ridematch::protocol::topics::MAP,
        &&ridematch::protocol::topics::STATS,
    ]) {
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

/// Reads `<dir>/<name>.json` written by a node (`--json`) or a peer.
pub fn json_file(dir: &Path, name: &str, log: &str) -> serde_json::Value {
    let p = dir.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&p).unwrap_or_default();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}\n{text}\n{log}", p.display()))
}

pub fn rejected(v: &serde_json::Value, reason: &str) -> u64 {
    v["rejected"][reason].as_u64().unwrap_or(0)
}

/// Runs the Cyclone DDS peer scenario next to `nodes` (shell lines) in one namespace; returns the
/// peer's JSON and the files the nodes wrote their JSON to.
pub fn with_cyclone_peer(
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
