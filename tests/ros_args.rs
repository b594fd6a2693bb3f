//! ROS 2 command-line conventions without DDS: `--ros-args` parsing, name resolution, remaps,
//! parameters from `-p` and params files, and how the CLI turns them into node options.
#![cfg(feature = "ros")]

mod common;

use ridematch::ros::names::{normalise_namespace, parse, resolve, split_ros_args, Remap};
use std::ffi::OsString;
use std::process::Command;

fn args(s: &str) -> Vec<String> {
    s.split_whitespace().map(str::to_string).collect()
}

#[test]
fn ros_args_sections_are_split_off_like_rcl_does() {
    let argv: Vec<OsString> =
        "ridematch node matcher --once --ros-args -r __ns:=/a -- --json --ros-args -p x:=1"
            .split_whitespace()
            .map(OsString::from)
            .collect();
    let (app, ros) = split_ros_args(argv);
    assert_eq!(app, ["ridematch", "node", "matcher", "--once", "--json"]);
    assert_eq!(ros, args("-r __ns:=/a -p x:=1"));
}

#[test]
fn remaps_parameters_and_files_parse_and_bad_ones_are_clear_errors() {
    let p = parse(&args("-r __ns:=/fleet -r match_maker:ride/tick:=/other --remap a:=b -p policy:=fixed:30 --param sample:=true --params-file f.yaml --log-level debug")).unwrap();
    assert_eq!(
        p.remaps,
        [
            Remap {
                node: None,
                from: "__ns".into(),
                to: "/fleet".into()
            },
            Remap {
                node: Some("match_maker".into()),
                from: "ride/tick".into(),
                to: "/other".into()
            },
            Remap {
                node: None,
                from: "a".into(),
                to: "b".into()
            },
        ]
    );
    // `fixed:30` keeps its colon: only `:=` separates.
    assert_eq!(
        p.params,
        [
            ("policy".into(), "fixed:30".into()),
            ("sample".into(), "true".into())
        ]
    );
    assert_eq!(p.params_files, [std::path::PathBuf::from("f.yaml")]);
    for (bad, says) in [
        ("-r nothing", "name:=value"),
        ("-r", "needs"),
        ("-p :=1", "empty name"),
        ("--wat", "unknown ROS argument"),
    ] {
        let e = parse(&args(bad)).unwrap_err();
        assert!(format!("{e:#}").contains(says), "{bad}: {e:#}");
    }
}

#[test]
fn names_resolve_against_namespace_and_node_and_remap_after_resolution() {
    assert_eq!(resolve("ride/tick", "/", "world").unwrap(), "/ride/tick");
    assert_eq!(
        resolve("ride/tick", "/fleet_a", "world").unwrap(),
        "/fleet_a/ride/tick"
    );
    assert_eq!(resolve("/clock", "/fleet_a", "world").unwrap(), "/clock");
    assert_eq!(
        resolve("~/debug", "/fleet_a", "world").unwrap(),
        "/fleet_a/world/debug"
    );
    assert_eq!(normalise_namespace("fleet_a/").unwrap(), "/fleet_a");
    assert!(resolve("bad name", "/", "n").is_err());
    assert!(normalise_namespace("/9lives").is_err());

    let p = parse(&args(
        "-r __node:=world -r __ns:=/b -r ride/tick:=/shared/tick -r matcher:clock:=/clock",
    ))
    .unwrap();
    assert_eq!(p.node_name("demand_generator"), "world");
    assert_eq!(p.namespace("world", "/").unwrap(), "/b");
    // Relative rule, resolved in the node's namespace, matches the resolved topic.
    assert_eq!(
        p.topic_name("ride/tick", "/b", "world").unwrap(),
        "/shared/tick"
    );
    assert_eq!(
        p.topic_name("ride/requests", "/b", "world").unwrap(),
        "/b/ride/requests"
    );
    // A node-specific rule applies to that node only.
    assert_eq!(p.topic_name("clock", "/b", "matcher").unwrap(), "/clock");
    assert_eq!(p.topic_name("clock", "/b", "world").unwrap(), "/b/clock");
}

#[test]
fn params_files_apply_their_matching_sections_and_p_wins() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("params.yaml");
    std::fs::write(
        &file,
        "/**:\n  ros__parameters:\n    domain_id: 3\nmatch_maker:\n  ros__parameters:\n    policy: fixed:20\n    sample: true\n/fleet/match_maker:\n  ros__parameters:\n    startup_timeout: 12.5\n/other/match_maker:\n  ros__parameters:\n    policy: never\nmatcher:\n  ros__parameters:\n    once: true\n",
    )
    .unwrap();
    let p = parse(&args(&format!(
        "--params-file {} -p policy:=fixed:40",
        file.display()
    )))
    .unwrap();
    let got = p.parameters("/fleet", "match_maker").unwrap();
    let get = |k: &str| got.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone());
    assert_eq!(get("domain_id"), Some(vec!["3".into()]));
    assert_eq!(
        get("policy"),
        Some(vec!["fixed:40".into()]),
        "-p beats the file"
    );
    assert_eq!(get("sample"), Some(vec!["true".into()]));
    assert_eq!(get("startup_timeout"), Some(vec!["12.5".into()]));
    assert_eq!(get("once"), None, "another node's section");
    std::fs::write(&file, "match_maker:\n  policy: x\n").unwrap();
    let e = parse(&args(&format!("--params-file {}", file.display())))
        .unwrap()
        .parameters("/", "match_maker")
        .unwrap_err();
    assert!(format!("{e:#}").contains("ros__parameters"), "{e:#}");
}

/// The CLI makes parameters node options: an unknown one, or a value for a switch, is refused
/// before anything starts, naming the node's real parameters.
#[test]
fn the_cli_turns_parameters_into_node_options_and_refuses_unknown_ones() {
    let run = |extra: &[&str]| {
        let out = Command::new(common::ridematch_bin())
            .args(["node", "matcher"])
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = run(&["--ros-args", "-p", "colour:=red"]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("node matcher has no parameter `colour`") && err.contains("once"),
        "{err}"
    );
    let (code, err) = run(&["--ros-args", "-p", "once:=maybe"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("is a switch"), "{err}");
    // A parameter given twice, as flag and as -p, is a clap error too, never a silent choice.
    let (code, err) = run(&["--domain-id", "1", "--ros-args", "-p", "domain_id:=2"]);
    assert_eq!(code, Some(2), "{err}");
    let (code, err) = run(&["--ros-args", "-r", "__ns:=/9"]);
    assert_ne!(code, Some(0));
    assert!(err.contains("not a valid ROS name"), "{err}");
}
