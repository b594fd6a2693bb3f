//! The recorder's live view (feature `live`), tested with a viewer of the Foxglove WebSocket
//! protocol (`tests/python/test_live.py`, pytest + `websockets`) in private network namespaces:
//! a viewer that watches a whole episode gets exactly the bag's messages on simulated time, and
//! a viewer that stops reading changes nothing in the episode and has its drops counted.
#![cfg(all(feature = "ros", feature = "live"))]

mod common;
mod ros_support;

use ridematch::matching::Mode;
use ridematch::protocol::msgs::{cdr_decode, ridematch_msgs::RideStats};
use ros_support::*;

#[test]
fn a_viewer_connected_for_the_whole_episode_gets_every_bag_message_on_simulated_time() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().display();
    let py = venv_python();
    let script = format!(
        "T={t}\n\
         $B node matcher --once & M=$!\n\
         $B node match-maker --policy fixed:20 & P=$!\n\
         $B node recorder --out $T/bag --live 127.0.0.1:8765 --live-queue 1000000 --json >$T/recorder.json & R=$!\n\
         LIVE_URL=ws://127.0.0.1:8765 LIVE_BAG=$T/bag LIVE_READY=$T/ready {py} -m pytest -q -p no:cacheprovider tests/python/test_live.py >$T/pytest.log 2>&1 & V=$!\n\
         for i in $(seq 300); do [ -f $T/ready ] && break; kill -0 $V 2>/dev/null || break; sleep 0.1; done\n\
         [ -f $T/ready ] || {{ echo 'the viewer never subscribed'; cat $T/pytest.log; exit 1; }} >&2\n\
         $B node demand-generator --mode hailing --duration 300 --warmup 0 --drain off --seed 1 --episode 0 --run-id live --with-recorder --clock wall:100 --json >$T/world.json\n\
         wait $M $P $R\n\
         wait $V || {{ echo 'the viewer failed:'; cat $T/pytest.log; exit 1; }} >&2\n\
         cat $T/pytest.log\n\
         cat $T/recorder.json",
        py = py.display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "live episode failed:\n{out}\n{err}");
    assert!(
        out.contains("1 passed"),
        "the viewer's test did not run:\n{out}"
    );
    assert!(
        err.contains("live view closed: 1 viewers") && err.contains(", 0 dropped"),
        "the recorder's totals:\n{err}"
    );
    // The bag's outcome (`--json`) carries the live view's totals while the viewer watches.
    let outcome: serde_json::Value = out
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .find(|v: &serde_json::Value| v.get("bag").is_some())
        .unwrap_or_else(|| panic!("no outcome line:\n{out}"));
    assert_eq!(outcome["live"]["viewers"], 1, "{outcome}");
    assert_eq!(outcome["live"]["dropped"], 0, "{outcome}");
    assert!(
        outcome["live"]["sent"].as_u64().unwrap() > 1000,
        "{outcome}"
    );
}

#[test]
fn a_viewer_that_stops_reading_changes_nothing_in_the_episode_and_its_drops_are_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("recorder.log");
    let viewer = tmp.path().join("viewer.json");
    check_distributed_equals_in_process_over(
        Mode::Hailing,
        600,
        0,
        false,
        "fixed:30",
        Link {
            beside: format!(
                "LIVE_URL=ws://127.0.0.1:8765 {} tests/python/test_live.py --stall >{} &",
                venv_python().display(),
                viewer.display()
            ),
            recorder_flags: format!(
                "--live 8765 --live-queue 64 2> >(tee {} >&2)",
                log.display()
            ),
            // The episode starts once the viewer has subscribed (and stopped reading).
            before_world: format!(
                "for i in $(seq 300); do grep -q subscribed {0} 2>/dev/null && break; sleep 0.1; done; grep -q subscribed {0}; sleep 0.5",
                viewer.display()
            ),
            ..Link::default()
        },
    );
    let log = std::fs::read_to_string(&log).unwrap();
    let viewer = std::fs::read_to_string(&viewer).unwrap();
    assert!(
        viewer.contains("\"subscribed\": true"),
        "the viewer: {viewer}\n{log}"
    );
    let totals = log
        .lines()
        .find_map(|l| {
            l.split_once("live view closed: ")
                .map(|(_, t)| t.to_string())
        })
        .unwrap_or_else(|| panic!("no totals in the recorder's log:\n{log}"));
    let dropped: u64 = totals
        .trim_end_matches(" dropped")
        .rsplit(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("totals: {totals}"));
    assert!(totals.starts_with("1 viewers"), "{totals}");
    assert!(
        dropped > 1000,
        "a viewer that reads nothing must lose most: {totals}"
    );
    // The recorder did not wait for it: its bag was finished before the viewer was let go.
    let wrote = log.find("] wrote ").expect("the bag was written");
    let left = log.find(" left (").expect("the viewer was let go");
    assert!(wrote < left, "{log}");
}

/// The live page (`--live-page`) in headless Chromium, driven over the DevTools protocol, while
/// a paced episode runs: it draws the map of a later tick with its points and legend and shows
/// the numbers of `/ride/stats`; the screenshot is a PNG.
#[test]
fn the_live_page_draws_the_running_episode_in_headless_chromium() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().display();
    let script = format!(
        "T={t}\n\
         $B node matcher --once & M=$!\n\
         $B node match-maker --policy fixed:20 & P=$!\n\
         $B node recorder --out $T/bag --live 8765 --live-page & R=$!\n\
         $B node demand-generator --mode hailing --duration 300 --seed 1 --episode 0 --run-id page --with-recorder --clock wall:20 --json >$T/world.json & W=$!\n\
         {py} tests/python/screenshot_live.py http://127.0.0.1:8765/ $T/live.png --until-tick 120 >$T/page.json\n\
         wait $W $M $P $R\n\
         cat $T/page.json",
        py = venv_python().display()
    );
    let (ok, out, err) = in_netns(&script);
    assert!(ok, "live page episode failed:\n{out}\n{err}");
    let page: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    let seen = &page["ridematch"];
    assert!(seen["mapTick"].as_i64().unwrap() >= 120, "{page}");
    assert!(
        seen["points"].as_u64().unwrap() > 100,
        "the map drew {page}"
    );
    let stats = page["stats"].as_str().unwrap();
    for row in [
        "waiting passengers",
        "served (picked up)",
        "mean wait to pickup",
    ] {
        assert!(stats.contains(row), "{row} missing: {stats}");
    }
    assert!(
        page["legend"].as_str().unwrap().contains("idle driver"),
        "{page}"
    );
    // What the page decoded is the bag's /ride/stats of that tick, field by field.
    let shown = &seen["stats"];
    let tick = shown["tick"].as_u64().unwrap() as u32;
    let bag = ridematch::bag::read_bag(&tmp.path().join("bag")).unwrap();
    let stats = bag
        .messages
        .iter()
        .filter(|m| m.topic == "/ride/stats")
        .map(|m| cdr_decode::<RideStats>(&m.data).unwrap())
        .find(|s| s.tick == tick)
        .unwrap_or_else(|| panic!("the bag has no stats of tick {tick}"));
    let expected = serde_json::to_value(&stats).unwrap();
    for field in [
        "tick",
        "waiting_riders",
        "idle_drivers",
        "en_route_drivers",
        "on_trip_drivers",
        "requests",
        "matched",
        "served",
        "cancelled",
    ] {
        assert_eq!(
            shown[field], expected[field],
            "{field}: page {shown}, bag {expected}"
        );
    }
    let (a, b) = (shown["mean_wait_s"].as_f64().unwrap(), stats.mean_wait_s);
    assert!(
        (a - b).abs() < 1e-9 && b > 0.0,
        "mean wait: page {a}, bag {b}"
    );
    let png = std::fs::read(tmp.path().join("live.png")).unwrap();
    assert!(
        png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 20_000,
        "{} bytes",
        png.len()
    );
    if let Ok(dir) = std::env::var("RIDEMATCH_FIGURES_OUT") {
        std::fs::copy(
            tmp.path().join("live.png"),
            std::path::Path::new(&dir).join("live-page.png"),
        )
        .unwrap();
    }
}

/// Bad live-view flags fail before the recorder joins anything, with a clear message.
#[test]
fn bad_live_flags_fail_with_a_clear_message() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken = taken.local_addr().unwrap().to_string();
    let keystore = tempfile::tempdir().unwrap();
    let keystore = keystore.path().to_str().unwrap();
    for (args, message) in [
        (vec!["--live", "nonsense"], "is not PORT or ADDR:PORT"),
        (vec!["--live-page"], "--live <ADDR:PORT>"),
        (vec!["--live-allow-remote"], "--live <ADDR:PORT>"),
        (vec!["--live", "8765", "--live-queue", "0"], "--live-queue"),
        (vec!["--live", &taken], "the live view cannot listen on"),
        (
            vec!["--keystore", keystore, "--live", "0.0.0.0:8765"],
            "pass --live-allow-remote",
        ),
    ] {
        let o = std::process::Command::new(common::ridematch_bin())
            .args(["node", "recorder"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(
            err.contains(message),
            "{args:?}: stderr lacks `{message}`:\n{err}"
        );
    }
}
