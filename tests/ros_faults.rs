//! Topic-level integration tests (nodes as processes in private network namespaces; root and
//! the `ros` feature). Faults: nodes killed, restarted, stopped and continued, signalled, their DDS loops ended; two hosts over a shaped or cut link. The episode stays exact or every node exits naming the cause.
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ridematch::bag::read_bag;
use ridematch::eval::replay::Recording;
use ridematch::matching::Mode;
use ros_support::*;
use std::path::Path;
use std::process::Command;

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

/// Per survivor: exit code, seconds from the kill to its exit, its stderr, and its stderr as it
/// was 2 s after the kill.
type Survivors = std::collections::HashMap<String, (String, f64, String, String)>;

/// Runs an episode's nodes, `kill -9`s `victim` after a few seconds, and returns for each
/// survivor (name → (exit code, seconds from the kill to its exit, stderr)).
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
    // Every node's log: a stall shows in the node that stopped confirming, not in the victim.
    assert!(
        ok,
        "{err}\n{}\n{}\n{}\n--- the other nodes ---\n{}\n{}",
        read("world.err"),
        read(&format!("{victim}.err")),
        read(&format!("{victim}_restarted.err")),
        read(if victim == "match_maker" {
            "recorder.err"
        } else {
            "match_maker.err"
        }),
        read("matcher.err")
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
        // On a failure every node's log: the cause may lie with another node than the one
        // that gave up.
        let logs: String = ends
            .iter()
            .map(|(name, end)| format!("== {name} (rc {})\n{}\n", end.rc, end.err))
            .collect();
        for (name, end) in &ends {
            assert_eq!(end.rc, "0", "{victim} healed: {name} failed:\n{logs}");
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

/// A ROS 2 peer that discovered the nodes but never sends them its `ros_discovery_info`, as a
/// Fast DDS peer behaves that lost a node's first endpoints (docs/ROS.md, the one-peer stalls,
/// cause 5): each node that sees it replaces its participant after 15 s, at most twice for that
/// peer, then only says so; the episode run afterwards is exact. (The peer is Cyclone DDS with a
/// silent `ros_discovery_info` writer; it leaves before the world starts.)
#[test]
fn a_peer_that_never_hears_a_node_makes_it_replace_its_participant_twice_then_only_warn() {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path();
    let waits = "--startup-timeout 200 --idle-timeout 200";
    let nodes = [
        ("matcher", format!("matcher --once --json {waits}")),
        (
            "match_maker",
            format!("match-maker --policy fixed:10 --json {waits}"),
        ),
        ("recorder", "recorder --out $O/bag --json".to_string()),
    ];
    let mut script = format!(
        "O={}
timeout 120 {} tests/python/dds_peer.py unhearing --seconds 62 > $O/peer.json & PEER=$!
",
        o.display(),
        venv_python().display()
    );
    for (i, (name, cmd)) in nodes.iter().enumerate() {
        script += &format!(
            "$B node {cmd} > $O/{name}.out 2> $O/{name}.err & P{i}=$!
"
        );
    }
    // Two heals at ~16 s and ~33 s, the warning at ~50 s; the world once the peer has gone.
    script += "wait $PEER
sleep 3
set +e
        $B node demand-generator --duration 120 --with-recorder --json > $O/world.out 2> $O/world.err; echo $? > $O/world.rc
";
    for (i, (name, _)) in nodes.iter().enumerate() {
        script += &format!(
            "wait $P{i}; echo $? > $O/{name}.rc
"
        );
    }
    let (ok, _out, err) = in_netns(&script);
    assert!(ok, "{err}");
    let ends = node_ends(
        o,
        ["matcher", "match_maker", "recorder", "world"].into_iter(),
    );
    let logs: String = ends
        .iter()
        .map(|(name, end)| format!("== {name} (rc {})\n{}\n", end.rc, end.err))
        .collect();
    let peer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(o.join("peer.json")).unwrap()).unwrap();
    assert!(peer["stayed_s"].as_f64().unwrap() >= 62.0, "{peer}");
    for (name, _) in &nodes {
        let log = &ends[*name].err;
        let heals = log.matches("never sent it its ros_discovery_info (that peer lost this participant's first endpoints): replacing it").count();
        assert_eq!(
            heals, 2,
            "{name} replaced its participant {heals} times:\n{logs}"
        );
        assert!(
            log.contains("has not sent its ros_discovery_info")
                && log.contains("2 new participants did not change that"),
            "{name} did not say it keeps its participant:\n{logs}"
        );
    }
    assert!(
        !ends["world"].err.contains("never sent it its"),
        "the world never met the peer:\n{logs}"
    );
    check_episode_is_exact(o, &ends, 120, "after the heals");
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
