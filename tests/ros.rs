//! Topic-level integration tests: the nodes run as separate processes in a private network
//! namespace (`unshare -n`, loopback only), so tests never see each other's traffic and nothing
//! leaves the machine. Needs root (CI runs as root) and the `ros` feature.
#![cfg(feature = "ros")]

mod common;

use ridematch::bag::read_bag;
use ridematch::demand::ScenarioConfig;
use ridematch::experiment::{episode_seed, run_episode, SeedPurpose, Setup};
use ridematch::matching::{MatchParams, Mode};
use ridematch::policy::PolicySpec;
use ridematch::replay::{replay, Recording};
use ridematch::world::WorldConfig;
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
    let full = format!("set -e\nip link set lo up\nB={}\ncd {}\n{script}", common::ridematch_bin().display(), root().display());
    let out = Command::new("unshare").args(["-n", "bash", "-c", &full]).output().expect("unshare runs (util-linux; needs root)");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// One distributed episode: matcher, match_maker, recorder, demand_generator.
fn distributed_episode(bag: &Path, world_flags: &str, policy: &str) -> serde_json::Value {
    let script = format!(
        "$B node matcher --once & M=$!\n$B node match-maker --policy {policy} & P=$!\n$B node recorder --out {bag} & R=$!\n\
         $B node demand-generator {world_flags} --seed 1 --episode 0 --run-id test --with-recorder --json\nwait $M $P $R",
        bag = bag.display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "distributed episode failed:\n{err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("demand_generator JSON: {e}\n{out}\n{err}"))
}

fn in_process(mode: Mode, duration_s: u32, policy: &str) -> ridematch::metrics::EpisodeMetrics {
    let (data, _) = common::manhattan();
    let scenario = ScenarioConfig { duration_s, ..Default::default() };
    let setup = Setup::new(data, scenario, WorldConfig::new(MatchParams::new(mode))).unwrap();
    let seed = episode_seed(SeedPurpose::Evaluation, 1, 0);
    let spec = PolicySpec::parse(policy, mode, &ridematch::data::default_data_dir()).unwrap();
    run_episode(&setup, setup.scenario(seed), seed, spec.build().as_mut()).unwrap()
}

fn python_readers(bag: &Path, truncated: bool) -> serde_json::Value {
    let mut cmd = Command::new(venv_python());
    cmd.arg(root().join("tests/python/check_bag.py")).arg(bag);
    if truncated {
        cmd.arg("--truncated");
    }
    let out = cmd.output().expect("venv python (launch_scripts/test.sh installs it)");
    assert!(out.status.success(), "check_bag.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn check_distributed_equals_in_process(mode: Mode, duration_s: u32, policy: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    let live = distributed_episode(&bag, &format!("--mode {} --duration {duration_s}", mode.as_str()), policy);
    let expected = in_process(mode, duration_s, policy);
    let expected_json = serde_json::to_value(&expected).unwrap();
    assert_eq!(live["outcome"]["metrics"], expected_json, "live distributed metrics ≠ in-process");
    assert!(expected.served > 100 && expected.decisions > 0);
    let counters = &live["outcome"]["counters"]["rejected"];
    assert_eq!(counters, &serde_json::json!({}), "a clean run rejects nothing");

    // The evaluator, from the bag alone, gets the same metrics; replaying the recorded demand
    // through the recorded policy reproduces them too.
    let rec = Recording::from_bag(&bag).unwrap();
    assert!(rec.truncated.is_none() && rec.complete() && rec.undecodable == 0);
    assert_eq!(rec.metrics().unwrap(), expected);
    let spec = PolicySpec::parse(policy, mode, &ridematch::data::default_data_dir()).unwrap();
    let replayed = replay(&rec, &ridematch::data::default_data_dir(), &[spec]).unwrap();
    assert_eq!(replayed[0].episodes[0], expected);
    assert_eq!(rec.decisions.len(), duration_s as usize);
    assert_eq!(rec.requests.len() as u64, expected.requests);

    // Every message decodes with the PyPI readers, and they see what we wrote.
    let ours = read_bag(&bag).unwrap();
    let mut per_topic = std::collections::BTreeMap::new();
    for m in &ours.messages {
        *per_topic.entry(m.topic.clone()).or_insert(0u64) += 1;
    }
    let py = python_readers(&bag, false);
    for reader in ["mcap", "rosbags"] {
        let theirs: std::collections::BTreeMap<String, u64> = serde_json::from_value(py[reader].clone()).unwrap();
        assert_eq!(theirs, per_topic, "{reader} decoded a different set of messages");
    }
    let meta = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    assert!(meta.contains(&format!("message_count: {}", ours.messages.len())));
}

#[test]
fn hailing_with_the_shipped_learned_policy_over_dds_equals_in_process() {
    check_distributed_equals_in_process(Mode::Hailing, 600, "ppo");
}

#[test]
fn pooling_over_dds_equals_in_process() {
    check_distributed_equals_in_process(Mode::Pooling, 300, "fixed:20");
}

#[test]
fn a_recorder_killed_with_sigkill_leaves_a_readable_bag() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    // A long, busy episode; kill the recorder once it has flushed some chunks. The world then
    // reports that the recorder stopped (expected) and the others are stopped.
    let script = format!(
        "$B node matcher --once & M=$!\n$B node match-maker --policy fixed:10 & P=$!\n$B node recorder --out {bag} & R=$!\n\
         ($B node demand-generator --duration 3600 --demand-scale 2 --decision-timeout 3 --with-recorder > /dev/null 2>&1 || true) & W=$!\n\
         for i in $(seq 1 3000); do s=$(stat -c %s {bag}/bag_0.mcap 2>/dev/null || echo 0); [ \"$s\" -gt 200000 ] && break; sleep 0.01; done\n\
         kill -9 $R\nwait $W || true\nkill $M $P 2>/dev/null || true\necho killed-at $s",
        bag = bag.display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "{err}");
    assert!(out.contains("killed-at"), "{out}");
    let contents = read_bag(&bag).unwrap();
    assert!(contents.truncated.is_some(), "a killed recorder leaves no footer");
    assert!(contents.messages.len() > 1000, "only {} messages survived", contents.messages.len());
    let rec = Recording::from_contents(contents);
    assert_eq!(rec.undecodable, 0, "every surviving message decodes");
    assert!(rec.episode.is_some() && !rec.complete());
    let py = python_readers(&bag, true);
    let decoded: u64 = py["mcap"].as_object().unwrap().iter().filter(|(k, _)| !k.starts_with('_')).map(|(_, v)| v.as_u64().unwrap()).sum();
    assert!(decoded as usize >= rec.requests.len() + rec.ticks.len(), "python decoded {decoded}");
}
