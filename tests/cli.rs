//! The command line: determinism of `simulate --json`, `match` input handling, flag errors.

mod common;

use std::io::Write;
use std::process::{Command, Output, Stdio};

fn ridematch(args: &[&str]) -> Output {
    Command::new(common::ridematch_bin())
        .args(args)
        .output()
        .unwrap()
}

fn match_stdin(input: &str) -> Output {
    let mut child = Command::new(common::ridematch_bin())
        .arg("match")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn simulate_json_is_byte_identical_for_the_same_seed_and_any_thread_count() {
    let args = [
        "simulate",
        "--mode",
        "pooling",
        "--policy",
        "first-dispatch",
        "--policy",
        "fixed:20",
        "--episodes",
        "6",
        "--seed",
        "5",
        "--json",
    ];
    let run = |threads: &str| {
        let o = Command::new(common::ridematch_bin())
            .args(args)
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        o.stdout
    };
    let a = run("2");
    assert_eq!(a, run("2"));
    assert_eq!(a, run("1"));
    let other = Command::new(common::ridematch_bin())
        .args([
            "simulate",
            "--mode",
            "pooling",
            "--policy",
            "first-dispatch",
            "--policy",
            "fixed:20",
            "--episodes",
            "6",
            "--seed",
            "6",
            "--json",
        ])
        .output()
        .unwrap();
    assert_ne!(a, other.stdout, "another seed gives other episodes");
    let validation = Command::new(common::ridematch_bin())
        .args(args)
        .args(["--split", "validation"])
        .output()
        .unwrap();
    let (e, v): (serde_json::Value, serde_json::Value) = (
        serde_json::from_slice(&a).unwrap(),
        serde_json::from_slice(&validation.stdout).unwrap(),
    );
    assert_eq!(
        (e["split"].as_str(), v["split"].as_str()),
        (Some("evaluation"), Some("validation"))
    );
    assert_ne!(
        e["results"], v["results"],
        "validation episodes are not the evaluation episodes"
    );
    let v: serde_json::Value = serde_json::from_slice(&a).unwrap();
    assert_eq!(v["results"].as_array().unwrap().len(), 2);
    assert!(
        v["results"][1]["summary"]["avg_total_waiting_s"]["mean"]
            .as_f64()
            .unwrap()
            > 0.0
    );
}

#[test]
fn simulate_table_has_a_row_per_policy() {
    let o = ridematch(&[
        "simulate",
        "--policy",
        "first-dispatch",
        "--policy",
        "fixed:15",
        "--policy",
        "rule:8,20",
        "--episodes",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout).unwrap();
    for row in [
        "first-dispatch",
        "fixed:15",
        "rule:8,20",
        "Avg Total Waiting (s)",
        "Δ vs * (paired)",
    ] {
        assert!(out.contains(row), "missing {row} in\n{out}");
    }
    // The best row has no difference to itself; every other row has a paired mean ± CI.
    let rows: Vec<&str> = out
        .lines()
        .filter(|l| {
            ["first-dispatch", "fixed:15", "rule:8,20"]
                .iter()
                .any(|p| l.starts_with(p))
        })
        .collect();
    assert_eq!(rows.len(), 3);
    assert_eq!(
        rows.iter().filter(|l| l.trim_end().ends_with(" -")).count(),
        1,
        "{out}"
    );
    assert!(
        rows.iter()
            .filter(|l| l.contains(" *"))
            .all(|l| l.trim_end().ends_with(" -")),
        "{out}"
    );
}

#[test]
fn bad_flags_fail_with_a_clear_message() {
    for (args, message) in [
        (vec!["simulate", "--policy", "fixed:0"], "at least 1 s"),
        (vec!["simulate", "--policy", "sometimes"], "unknown policy"),
        (
            vec!["simulate", "--policy", "rule:8"],
            "rule:<min_pairs>,<max_interval_s>",
        ),
        (
            vec!["simulate", "--policy", "first-dispatch", "--weekday", "sat"],
            "not a weekday",
        ),
        (
            vec!["simulate", "--policy", "first-dispatch", "--start", "25:00"],
            "not a time of day",
        ),
        (
            vec![
                "simulate",
                "--policy",
                "first-dispatch",
                "--demand-scale",
                "-1",
            ],
            "field `demand_scale`",
        ),
        (
            vec![
                "simulate",
                "--policy",
                "first-dispatch",
                "--demand-scale",
                "1e6",
            ],
            "at most 20× the calibrated level",
        ),
        (
            vec![
                "simulate",
                "--policy",
                "first-dispatch",
                "--data",
                "/nonexistent",
            ],
            "does not exist",
        ),
    ] {
        let o = ridematch(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(
            stderr(&o).contains(message),
            "{args:?}: stderr lacks `{message}`:\n{}",
            stderr(&o)
        );
    }
}

#[test]
fn match_solves_a_pooling_batch_from_a_file() {
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/batch_pooling.json"
    );
    let o = ridematch(&["match", fixture]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // Requests 1 and 2 travel together from Midtown; 3 is downtown with driver 8.
    assert_eq!(v["pairs"], serde_json::json!([[1, 2]]));
    let assignments = v["assignments"].as_array().unwrap();
    assert_eq!(assignments.len(), 2);
    let driver_of = |r: u64| {
        assignments
            .iter()
            .find(|a| a["requests"].as_array().unwrap().contains(&r.into()))
            .unwrap()["driver"]
            .as_u64()
    };
    assert_eq!(driver_of(1), Some(7));
    assert_eq!(driver_of(3), Some(8));
    assert!(v["f_pick_s"].as_f64().unwrap() > 0.0);
    assert!(v["total_ddr"].as_f64().unwrap() > 0.5);
    assert_eq!(v["unassigned_requests"], serde_json::json!([]));
}

#[test]
fn match_on_road_distances_snaps_to_the_network() {
    let input = r#"{"mode":"hailing","requests":[{"id":1,"origin":{"lon":-73.9857,"lat":40.7484},"destination":{"lon":-73.968,"lat":40.7851}}],
                   "drivers":[{"id":2,"position":{"lon":-73.99,"lat":40.75}},{"id":3,"position":{"lon":-73.95,"lat":40.80}}]}"#;
    let o = match_stdin(input);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["assignments"][0]["driver"], 2);
    assert_eq!(v["unassigned_drivers"], serde_json::json!([3]));
    let pickup = v["f_pick_s"].as_f64().unwrap();
    assert!(
        (20.0..300.0).contains(&pickup),
        "≈ 500 m of Midtown streets at 40 km/h, got {pickup} s"
    );
}

#[test]
fn match_rejects_bad_input_with_a_clear_error() {
    let ok_req =
        r#"{"id":1,"origin":{"lon":-73.98,"lat":40.75},"destination":{"lon":-73.97,"lat":40.78}}"#;
    let ok_drv = r#"{"id":7,"position":{"lon":-73.99,"lat":40.74}}"#;
    let batch = |reqs: &str, drvs: &str| {
        format!(
            r#"{{"mode":"hailing","distance":"haversine","requests":[{reqs}],"drivers":[{drvs}]}}"#
        )
    };
    for (input, message) in [
        ("{not json".to_string(), "invalid batch JSON"),
        (
            r#"{"mode":"hailing","requests":[],"drivers":[],"colour":"red"}"#.to_string(),
            "unknown field",
        ),
        (
            r#"{"mode":"teleport","requests":[],"drivers":[]}"#.to_string(),
            "unknown variant",
        ),
        (
            r#"{"mode":"hailing","requests":[{"id":"one"}],"drivers":[]}"#.to_string(),
            "invalid type",
        ),
        (
            batch(&format!("{ok_req},{ok_req}"), ok_drv),
            "duplicate request id 1",
        ),
        (
            batch(ok_req, &format!("{ok_drv},{ok_drv}")),
            "duplicate driver id 7",
        ),
        (
            batch(ok_req, r#"{"id":7,"position":{"lon":NaN,"lat":40.74}}"#),
            "invalid batch JSON",
        ),
        (
            batch(ok_req, r#"{"id":7,"position":{"lon":-73.99,"lat":95.0}}"#),
            "invalid coordinates",
        ),
        (
            batch(
                r#"{"id":1,"origin":{"lon":1e999,"lat":40.75},"destination":{"lon":-73.97,"lat":40.78}}"#,
                ok_drv,
            ),
            "invalid batch JSON",
        ),
        (
            r#"{"mode":"hailing","speed_kmh":0,"requests":[],"drivers":[]}"#.to_string(),
            "speed_kmh",
        ),
        (
            r#"{"mode":"pooling","min_ddr":1.5,"requests":[],"drivers":[]}"#.to_string(),
            "min_ddr",
        ),
        (
            r#"{"mode":"hailing","speed_kmh":1e308,"requests":[],"drivers":[]}"#.to_string(),
            "speed_kmh must be within",
        ),
        (
            r#"{"mode":"hailing","speed_kmh":1e-300,"requests":[],"drivers":[]}"#.to_string(),
            "speed_kmh must be within",
        ),
        // A point off the map is refused in every distance mode, not snapped across the world
        // or driven to Sydney.
        (
            r#"{"mode":"hailing","distance":"road","requests":[{"id":1,"origin":{"lon":0.0,"lat":0.0},"destination":{"lon":151.21,"lat":-33.87}}],"drivers":[{"id":7,"position":{"lon":-73.99,"lat":40.74}}]}"#.to_string(),
            "request 1 origin: (0, 0) lies outside the city",
        ),
        (
            batch(
                r#"{"id":1,"origin":{"lon":0.0,"lat":0.0},"destination":{"lon":151.21,"lat":-33.87}}"#,
                ok_drv,
            ),
            "request 1 origin: (0, 0) lies outside the city",
        ),
        (
            batch(ok_req, r#"{"id":7,"position":{"lon":-73.99,"lat":41.2}}"#),
            "driver 7: (-73.99, 41.2) lies outside the city",
        ),
        (
            format!(
                r#"{{"mode":"hailing","distance":"haversine","requests":[],"drivers":[{}]}}"#,
                (0..10_001)
                    .map(|i| format!(r#"{{"id":{i},"position":{{"lon":-73.99,"lat":40.74}}}}"#))
                    .collect::<Vec<_>>()
                    .join(",")
            ),
            "at most 10000 requests and 10000 drivers",
        ),
        (
            format!(
                r#"{{"mode":"pooling","distance":"haversine","drivers":[],"requests":[{}]}}"#,
                (0..1_001)
                    .map(|i| format!(r#"{{"id":{i},"origin":{{"lon":-73.99,"lat":40.74}},"destination":{{"lon":-73.98,"lat":40.75}}}}"#))
                    .collect::<Vec<_>>()
                    .join(",")
            ),
            "a pooling batch holds at most 1000 requests",
        ),
    ] {
        let o = match_stdin(&input);
        assert!(!o.status.success(), "accepted: {input}");
        assert!(
            stderr(&o).contains(message),
            "{input}\nstderr lacks `{message}`: {}",
            stderr(&o)
        );
        assert!(o.stdout.is_empty(), "no partial output on error");
    }
}

#[test]
fn evaluate_refuses_what_is_not_a_bag_with_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let o = ridematch(&["evaluate", "--bag", missing.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("neither a bag directory nor an .mcap or .db3 file"),
        "{}",
        stderr(&o)
    );
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = ridematch(&["evaluate", "--bag", empty.to_str().unwrap()]);
    assert!(
        stderr(&o).contains("holds no .mcap or .db3 file"),
        "{}",
        stderr(&o)
    );
    let garbage_db3 = tmp.path().join("x.db3");
    std::fs::write(&garbage_db3, b"this is not an sqlite3 database either").unwrap();
    let o = ridematch(&["evaluate", "--bag", garbage_db3.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("not a rosbag2 sqlite3 bag"),
        "{}",
        stderr(&o)
    );
    let garbage = tmp.path().join("x.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
    let o = ridematch(&["evaluate", "--bag", garbage.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("is not an MCAP file"), "{}", stderr(&o));
    // A valid MCAP file that is not a ridematch recording.
    let other = tmp.path().join("other");
    let w = ridematch::bag::BagWriter::create(&other).unwrap();
    w.finish().unwrap();
    let o = ridematch(&["evaluate", "--bag", other.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("not a ridematch recording"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn topics_prints_the_table() {
    let o = ridematch(&["topics"]);
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("| `/ride/requests` | `ridematch_msgs/msg/RideRequest` | reliable, volatile, KeepLast(16384)"), "{s}");
}

#[test]
fn reproduce_writes_both_paper_tables_with_the_learned_policy() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tables.md");
    let o = ridematch(&[
        "reproduce",
        "--scenario",
        "paper",
        "--scenario",
        "day",
        "--episodes",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(&out).unwrap();
    let stdout = String::from_utf8(o.stdout).unwrap();
    for needle in [
        "Table II on `paper`: scenario paper · ride-hailing",
        "Table III on `paper`: scenario paper · ride-pooling",
        "Table II on `day`: scenario day · ride-hailing",
        "Table III on `day`: scenario day · ride-pooling",
        "best average total waiting over all scored requests (drained)",
        "fixed:60",
        "fixed:80",
        "rule:",
        "ppo:ppo-hailing",
        "ppo:ppo-pooling",
    ] {
        assert!(
            md.contains(needle) && stdout.contains(needle),
            "missing {needle} in\n{md}"
        );
    }
}

#[test]
fn results_refuses_to_evaluate_runs_of_different_scenarios_together() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("runs");
    let dir = tempfile::tempdir().unwrap();
    for (src, name) in [
        ("reward-scale-1e-4/hailing-pbrs-s10", "a"),
        (
            "supply-1.25-reward-scale-1e-4/hailing-pbrs-supply125-s10",
            "b",
        ),
    ] {
        let to = dir.path().join(name);
        std::fs::create_dir(&to).unwrap();
        for f in ["config.json", "episodes.csv", "updates.csv"] {
            std::fs::copy(root.join(src).join(f), to.join(f)).unwrap();
        }
    }
    let o = ridematch(&[
        "results",
        "--runs",
        dir.path().to_str().unwrap(),
        "--out",
        dir.path().join("docs").to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("runs `a` and `b` were trained on different scenarios"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn headroom_figures_and_tune_pairing_run_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let md = dir.path().join("h.md");
    let o = ridematch(&[
        "headroom",
        "--scenario",
        "day",
        "--duration",
        "60",
        "--warmup",
        "60",
        "--episodes",
        "3",
        "--lookahead-episodes",
        "2",
        "--grid",
        "1,10,30",
        "--policy",
        "fixed:20",
        "--out",
        md.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8(o.stdout).unwrap();
    for needle in [
        "hindsight fixed (per episode)",
        "lookahead (H = 60 s",
        "fixed:20",
        "Captured",
    ] {
        assert!(stdout.contains(needle), "missing {needle} in\n{stdout}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(md.with_extension("json")).unwrap()).unwrap();
    assert_eq!(json["report"]["rows"].as_array().unwrap().len(), 4);
    assert!(std::fs::read_to_string(&md)
        .unwrap()
        .contains("Generated by `ridematch headroom"));

    let figs = dir.path().join("figs");
    let o = ridematch(&[
        "figures",
        "--scenario",
        "paper",
        "--episodes",
        "1",
        "--lookahead-episodes",
        "0",
        "--policy",
        "fixed:30",
        "--out",
        figs.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "tradeoff-paper.svg",
        "intervals-paper-hailing.svg",
        "intervals-paper-pooling.svg",
    ] {
        let svg = std::fs::read_to_string(figs.join(f)).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("paper: ride-"),
            "{f}"
        );
    }

    let o = ridematch(&[
        "tune-pairing",
        "--scenario",
        "paper",
        "--duration",
        "60",
        "--episodes",
        "2",
        "--grid",
        "0.5,0.9",
        "--policy",
        "fixed:20",
        "--dry-run",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8(o.stdout).unwrap();
    assert!(
        stdout.contains("min_ddr") && stdout.contains("0.9") && stdout.contains(" *"),
        "{stdout}"
    );
}

#[test]
fn zero_episodes_and_unsafe_run_ids_are_refused_up_front() {
    for cmd in [
        vec!["simulate", "--policy", "fixed:10", "--episodes", "0"],
        vec!["headroom", "--episodes", "0"],
        vec!["results", "--episodes", "0"],
    ] {
        let o = ridematch(&cmd);
        assert!(!o.status.success(), "{cmd:?} succeeded");
        assert!(
            stderr(&o).contains("0 is not in 1.."),
            "{cmd:?}: {}",
            stderr(&o)
        );
    }
    // Every id the recorder would not accept as a bag directory name, nor the CLI.
    for bad in ["../../x", "/tmp/x", ".hidden", "", &"a".repeat(65), "a b"] {
        assert!(
            ridematch::protocol::wire::check_run_id(bad).is_err(),
            "{bad:?}"
        );
    }
    for good in ["test", "hailing-s1-e0-1765780000", "run_1.v2"] {
        assert!(
            ridematch::protocol::wire::check_run_id(good).is_ok(),
            "{good:?}"
        );
    }
    if cfg!(feature = "ros") {
        let o = ridematch(&["node", "demand-generator", "--run-id", "../escape"]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("is not a safe file name"),
            "{}",
            stderr(&o)
        );
    }
}

/// The launch file passes `--all-interfaces=<true|false>` as one token; a bare flag means true.
#[test]
fn all_interfaces_takes_an_optional_value() {
    if !cfg!(feature = "ros") {
        return;
    }
    for form in [
        "--all-interfaces",
        "--all-interfaces=false",
        "--all-interfaces=true",
    ] {
        let o = ridematch(&["node", "matcher", form, "--help"]);
        assert!(o.status.success(), "{form}: {}", stderr(&o));
    }
    let o = ridematch(&["node", "matcher", "--all-interfaces=maybe", "--help"]);
    assert!(!o.status.success());
}

/// The launch file, evaluated with `launch`'s semantics (tests/python/check_launch.py: defaults,
/// `name:=value` overrides, substitutions, nested lists joined into one argument), yields command
/// lines the binary accepts, with and without overrides, and ends the launch with the world.
#[test]
fn the_launch_file_yields_command_lines_the_nodes_accept() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for overrides in [
        vec![],
        vec![
            "mode:=pooling",
            "policy:=fixed:30",
            "all_interfaces:=true",
            "namespace:=/fleet_a",
            "domain_id:=7",
        ],
    ] {
        let out = std::process::Command::new("python3")
            .arg(root.join("tests/python/check_launch.py"))
            .arg(root.join("launch_scripts/ridematch_episode.launch.py"))
            .args(&overrides)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let cmds = v["commands"].as_array().unwrap();
        assert_eq!(cmds.len(), 4);
        let nodes: Vec<&str> = cmds.iter().map(|c| c[2].as_str().unwrap()).collect();
        assert_eq!(
            nodes,
            ["matcher", "match-maker", "recorder", "demand-generator"]
        );
        assert_eq!(
            v["shutdown_on_exit_of"],
            serde_json::json!([3]),
            "the world's exit ends the launch"
        );
        for c in cmds {
            let args: Vec<&str> = c.as_array().unwrap()[1..]
                .iter()
                .map(|a| a.as_str().unwrap())
                .collect();
            assert!(
                args.iter().all(|a| !a.is_empty()),
                "an empty argument: {args:?}"
            );
            for o in &overrides {
                let value = o.split_once(":=").unwrap().1;
                if o.starts_with("mode") && args[1] == "demand-generator"
                    || o.starts_with("policy") && args[1] == "match-maker"
                    || o.starts_with("namespace")
                    || o.starts_with("domain_id")
                {
                    assert!(args.contains(&value), "{o} missing from {args:?}");
                }
            }
            // `--help` last: clap rejects any bad token before it and exits 0 only if all parse.
            let o = ridematch(&[args.as_slice(), &["--help"]].concat());
            assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        }
    }
}

/// A sample must fit one UDP datagram: `--max-sample-bytes` outside 512..=60000 is refused.
#[test]
fn max_sample_bytes_is_bounded_by_one_datagram() {
    if !cfg!(feature = "ros") {
        return;
    }
    for bad in ["0", "511", "60001", "1e9", "lots"] {
        let o = ridematch(&["node", "matcher", "--max-sample-bytes", bad, "--help"]);
        assert!(!o.status.success(), "{bad} accepted");
        assert!(stderr(&o).contains("bytes"), "{bad}: {}", stderr(&o));
    }
    let o = ridematch(&["node", "matcher", "--max-sample-bytes", "1200", "--help"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// As with SROS2, `ROS_SECURITY_ENABLE=true` turns security on: without a keystore that is a
/// clear error before any DDS traffic, never a silent plain run.
#[test]
fn ros_security_enable_without_a_keystore_is_a_clear_error() {
    if !cfg!(feature = "ros") {
        return;
    }
    let o = Command::new(common::ridematch_bin())
        .args(["node", "matcher", "--once"])
        .env("ROS_SECURITY_ENABLE", "true")
        .env_remove("ROS_SECURITY_KEYSTORE")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("ROS_SECURITY_KEYSTORE is not set"),
        "{}",
        stderr(&o)
    );
}

/// `--help` of every command (and of every node under `node`) says what each option does: an
/// option that shows only its name is one a newcomer has to read the source for.
#[test]
fn every_option_of_every_command_says_what_it_does() {
    fn help(path: &[String]) -> String {
        let mut args: Vec<&str> = path.iter().map(String::as_str).collect();
        args.push("--help");
        let out = ridematch(&args);
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
        String::from_utf8(out.stdout).unwrap()
    }
    // The names listed under `Commands:` (clap's own `help` aside).
    fn commands(text: &str) -> Vec<String> {
        text.lines()
            .skip_while(|l| !l.starts_with("Commands:"))
            .skip(1)
            .take_while(|l| !l.trim().is_empty())
            .filter_map(|l| l.split_whitespace().next())
            .filter(|c| *c != "help")
            .map(str::to_owned)
            .collect()
    }
    let is_option = |l: &str| {
        let t = l.trim_start();
        l.starts_with("  ")
            && (t.starts_with("--") || (t.starts_with('-') && t.get(2..4) == Some(", ")))
    };
    let mut todo: Vec<Vec<String>> = commands(&help(&[])).into_iter().map(|c| vec![c]).collect();
    assert!(todo.len() > 10, "{todo:?}");
    let (mut silent, mut seen) = (Vec::new(), 0);
    while let Some(path) = todo.pop() {
        let text = help(&path);
        for sub in commands(&text) {
            let mut p = path.clone();
            p.push(sub);
            todo.push(p);
        }
        let lines: Vec<&str> = text.lines().collect();
        for (i, l) in lines.iter().enumerate() {
            if !is_option(l) {
                continue;
            }
            seen += 1;
            // Short help stands on the option's line after two spaces; long help on the next.
            let (name, rest) = l.trim_start().split_once("  ").unwrap_or((l.trim(), ""));
            let next = lines.get(i + 1).copied().unwrap_or("");
            let described = !rest.trim().is_empty()
                || (!next.trim().is_empty() && !is_option(next) && next.starts_with("          "));
            if !described && !name.starts_with("-h, --help") && !name.starts_with("-V") {
                silent.push(format!("{} {name}", path.join(" ")));
            }
        }
    }
    assert!(
        seen > 100,
        "only {seen} options found: is the help format still clap's?"
    );
    assert!(silent.is_empty(), "options without help: {silent:#?}");
}

/// The names an enum's `CHOICES` give the command line are serde's spelling of its values (the
/// scenario files' and the JSON's), and every value is listed once.
#[test]
fn every_enum_a_flag_offers_spells_its_values_as_serde_does() {
    fn check<T: serde::Serialize + PartialEq + std::fmt::Debug>(
        choices: &[(T, &str, &str)],
        of: &str,
    ) {
        for (i, (value, name, _)) in choices.iter().enumerate() {
            assert_eq!(serde_json::to_value(value).unwrap(), *name, "{of}");
            assert!(
                choices[..i].iter().all(|(v, n, _)| v != value && n != name),
                "{of}: {name} twice"
            );
        }
    }
    check(ridematch::matching::Mode::CHOICES, "Mode");
    check(ridematch::matching::PickupCost::CHOICES, "PickupCost");
    check(ridematch::policy::features::Features::CHOICES, "Features");
    check(ridematch::sim::demand::RateShape::CHOICES, "RateShape");
    check(ridematch::sim::world::Fleet::CHOICES, "Fleet");
    check(
        ridematch::sim::scenario::SeedPurpose::CHOICES,
        "SeedPurpose",
    );
    check(ridematch::rl::env::RewardTarget::CHOICES, "RewardTarget");
}
