//! Topic-level integration tests (nodes as processes in private network namespaces; root and
//! the `ros` feature). DDS Security: a secured episode equals in-process; unauthenticated peers and missing permissions get nothing.
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ridematch::matching::Mode;
use ros_support::*;
use std::path::Path;
use std::process::Command;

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
