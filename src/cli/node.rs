//! `ridematch node …`: one ROS 2 node (feature `ros`) and its flags.

use super::common::WorldArgs;
use anyhow::Result;
use clap::{Args, Subcommand};
use ridematch::data::{self, CityData};
use ridematch::matching::Mode;
use ridematch::ros;
use ridematch::ros::{Mapping, RosOptions};
use ridematch::sim::scenario::{self, SeedPurpose, Setup};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Subcommand)]
pub enum NodeCommand {
    /// The world: publishes requests, driver states, events and /clock; applies assignments.
    DemandGenerator(DemandGeneratorArgs),
    /// Runs the timing policy every simulated second and calls the matcher.
    MatchMaker(MatchMakerArgs),
    /// Serves the MatchBatch service.
    Matcher(MatcherArgs),
    /// Benchmark: MatchBatch round trips against a running matcher, on real episode pools.
    BenchMatcher(BenchMatcherArgs),
    /// Records each episode's topics to bags/<run-id>/ (rosbag2 MCAP), --episodes of them.
    Recorder(RecorderArgs),
}

#[derive(Args)]
pub struct MatcherArgs {
    #[command(flatten)]
    pub ros: RosFlags,
    /// Exit after the episode's last tick instead of serving forever (and fail when its
    /// world goes silent for --idle-timeout).
    #[arg(long)]
    pub once: bool,
    /// With --once: give up when the episode's world sends nothing for this many seconds.
    #[arg(long, default_value_t = 60.0, value_parser = parse_timeout)]
    pub idle_timeout: f64,
    /// With --once: give up when no episode has started this many seconds after start-up
    /// (without --once the matcher is a service and waits as long as it takes).
    #[arg(long, default_value_t = 60.0, value_parser = parse_timeout)]
    pub startup_timeout: f64,
    /// Print the counters as JSON at exit.
    #[arg(long)]
    pub json: bool,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

#[derive(Args)]
pub struct BenchMatcherArgs {
    #[command(flatten)]
    pub ros: RosFlags,
    /// Calls per pool family.
    #[arg(long, default_value_t = 200)]
    pub calls: usize,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

#[derive(Args)]
pub struct RecorderArgs {
    #[command(flatten)]
    pub ros: RosFlags,
    /// Directory that receives one bag directory per run id.
    #[arg(long, default_value = "bags")]
    pub bags_dir: PathBuf,
    /// Exact bag directory (overrides --bags-dir/<run-id>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Give up when nothing arrives for this many seconds during an episode (before one
    /// starts, wait as long as it takes).
    #[arg(long, default_value_t = 60.0, value_parser = parse_timeout)]
    pub idle_timeout: f64,
    /// Episodes to record before exiting, one bag each: a number, or `forever` (until
    /// SIGINT/SIGTERM, which finishes the bag being written).
    #[arg(long, default_value = "1", value_parser = parse_episode_count)]
    pub episodes: EpisodeCount,
    /// Split each bag into files of this many simulated seconds (`<run>_0.mcap` holds
    /// [0, s), `<run>_1.mcap` [s, 2s), …; 0 = one file), as `ros2 bag record
    /// --max-bag-duration` does: a day-long episode with 3600 gives hourly files.
    #[arg(long, default_value_t = 0)]
    pub max_bag_duration: u32,
    /// Print each bag's outcome (bag, messages per topic, counters, complete) as a JSON line.
    #[arg(long)]
    pub json: bool,
    /// Stream everything recorded, live, to Foxglove or Lichtblick over WebSocket (the Foxglove
    /// WebSocket protocol) on simulated time: PORT (on 127.0.0.1) or ADDR:PORT, e.g. 8765.
    /// Needs a build with `--features live`.
    #[arg(long, value_name = "ADDR:PORT", value_parser = ridematch::live::parse_addr)]
    pub live: Option<std::net::SocketAddr>,
    /// Per viewer, hold at most this many frames (messages, clock updates, statuses) for a
    /// viewer that reads slower than the episode runs; beyond it the oldest are dropped (and
    /// counted).
    #[arg(long, requires = "live", default_value_t = ridematch::live::Limits::default().messages as u64, value_parser = clap::value_parser!(u64).range(16..))]
    pub live_queue: u64,
    /// With --keystore, let --live listen beyond loopback (its WebSocket is neither
    /// authenticated nor encrypted).
    #[arg(long, requires = "live")]
    pub live_allow_remote: bool,
    /// With --live, also serve a page at http://ADDR:PORT/ that draws the map and the numbers
    /// of the running episode (for a browser without Foxglove).
    #[arg(long, requires = "live")]
    pub live_page: bool,
}

#[derive(Args)]
pub struct DemandGeneratorArgs {
    #[command(flatten)]
    pub ros: RosFlags,
    #[command(flatten)]
    pub world: WorldArgs,
    /// Base seed: the episode is episode --episode of `simulate --seed` (same scenario, same result).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Episode index under the base seed (of the first episode).
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Episodes to run back to back: --episode, --episode + 1, ... (one bag each).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Run id (names the bag directory: 1–64 of A–Z a–z 0–9 . _ -, not starting with a dot; with
    /// --episodes N > 1, episode k is <run-id>-e<k>); default: <mode>-s<seed>-e<episode>-<unix time>.
    #[arg(long, value_parser = parse_run_id)]
    pub run_id: Option<String>,
    /// Pacing: `lockstep` (each tick waits for its decision: distributed = in-process), or
    /// `wall[:FACTOR]` (FACTOR simulated seconds per wall second, default 1; the world never
    /// waits: a decision that misses its tick is counted and applied at the next).
    #[arg(long, default_value = "lockstep", value_parser = ridematch::machine::demand_generator::Clock::parse)]
    pub clock: ridematch::machine::demand_generator::Clock,
    /// Also wait for a recorder (start, and at most a few ticks ahead of it).
    #[arg(long)]
    pub with_recorder: bool,
    /// Also wait for this many more readers of /ride/{requests,driver_states,events,tick} before
    /// starting (your monitoring tools), so they miss nothing.
    #[arg(long, default_value_t = 0)]
    pub extra_readers: usize,
    /// Seconds to wait for the other nodes at start.
    #[arg(long, default_value_t = 30.0, value_parser = parse_timeout)]
    pub startup_timeout: f64,
    /// Seconds to wait for one tick's decision.
    #[arg(long, default_value_t = 30.0, value_parser = parse_timeout)]
    pub decision_timeout: f64,
    /// Print the outcome (metrics, counters, applied assignments) as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct MatchMakerArgs {
    #[command(flatten)]
    pub ros: RosFlags,
    /// Timing policy: first-dispatch, fixed:<k>, rule, rule:<n>,<k>, ppo, ppo:<checkpoint>.
    #[arg(long, default_value = "ppo")]
    pub policy: String,
    /// Learned policies sample their actions instead of taking the most likely one.
    #[arg(long)]
    pub sample: bool,
    /// Episodes to serve before exiting: a number, or `forever` (until SIGINT/SIGTERM).
    #[arg(long, default_value = "1", value_parser = parse_episode_count)]
    pub episodes: EpisodeCount,
    /// Give up when nothing arrives for this many seconds during an episode (before one starts,
    /// wait as long as it takes).
    #[arg(long, default_value_t = 60.0, value_parser = parse_timeout)]
    pub idle_timeout: f64,
    /// Seconds to wait for the matcher at start.
    #[arg(long, default_value_t = 30.0, value_parser = parse_timeout)]
    pub startup_timeout: f64,
    /// Seconds one MatchBatch call may take before it is sent again; after 2 tries the matcher
    /// counts as gone and the node exits with an error.
    #[arg(long, default_value_t = 30.0, value_parser = parse_timeout)]
    pub match_timeout: f64,
    /// Print decisions, matches and counters as JSON at exit.
    #[arg(long)]
    pub json: bool,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

/// Longest timeout a flag accepts, seconds (a day: longer is a typo, and `Duration` must hold it).
pub const MAX_TIMEOUT_S: f64 = 86_400.0;

/// A timeout in seconds: finite, positive, at most a day.
pub fn parse_timeout(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if !(v.is_finite() && v > 0.0 && v <= MAX_TIMEOUT_S) {
        return Err(format!(
            "a timeout must be more than 0 and at most {MAX_TIMEOUT_S} seconds, not {s}"
        ));
    }
    Ok(v)
}

/// How many episodes a long-running node serves: `Some(n)`, or `None` for `forever`.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeCount(Option<u64>);

pub fn parse_episode_count(s: &str) -> Result<EpisodeCount, String> {
    if s == "forever" {
        return Ok(EpisodeCount(None));
    }
    match s.parse::<u64>() {
        Ok(n) if n >= 1 => Ok(EpisodeCount(Some(n))),
        _ => Err(format!(
            "`{s}` is not a number of episodes (1 or more) nor `forever`"
        )),
    }
}

pub fn parse_run_id(s: &str) -> Result<String, String> {
    ridematch::protocol::wire::check_run_id(s)
        .map(|()| s.to_string())
        .map_err(|e| e.to_string())
}

pub fn node(cmd: NodeCommand) -> Result<()> {
    // Before any thread starts (the data loading's thread pool, the DDS threads): every thread
    // inherits the mask, and only the node's signal thread takes a stop signal.
    ridematch::ros::signals::block_in_this_thread();
    match cmd {
        NodeCommand::DemandGenerator(a) => demand_generator(a),
        NodeCommand::MatchMaker(a) => match_maker(a),
        NodeCommand::Matcher(a) => matcher(a),
        NodeCommand::BenchMatcher(a) => bench_matcher(a),
        NodeCommand::Recorder(a) => recorder(a),
    }
}

/// The process's memory now (`rss`), its heap and peak, and its interrupted DDS waits, added to a
/// node's JSON report per episode (the long-running and pause tests read them).
fn add_process_stats(v: &mut serde_json::Value, rss: Option<f64>) {
    v["rss_mb"] = serde_json::json!(rss);
    v["heap_mb"] = serde_json::json!(ros::heap_in_use_mb());
    v["peak_rss_mb"] = serde_json::json!(ros::peak_rss_mb());
    v["poll_interrupts"] = serde_json::json!(ros::poll_guard::interrupts());
}

/// The world: its episodes, each outcome printed as it ends.
fn demand_generator(a: DemandGeneratorArgs) -> Result<()> {
    let setup = a.world.setup()?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mode = setup.world.params.mode.as_str();
    let episodes: Vec<(String, u64)> = (a.episode..a.episode + a.episodes)
        .map(|k| {
            let run_id = match (&a.run_id, a.episodes) {
                (Some(id), 1) => id.clone(),
                (Some(id), _) => format!("{id}-e{k}"),
                (None, _) => format!("{mode}-s{}-e{k}-{now}", a.seed),
            };
            (
                run_id,
                scenario::episode_seed(SeedPurpose::Evaluation, a.seed, k),
            )
        })
        .collect();
    for (id, _) in &episodes {
        parse_run_id(id).map_err(|e| anyhow::anyhow!("--run-id: {e}"))?;
    }
    let opts = ros::demand_generator::Options {
        episodes,
        with_recorder: a.with_recorder,
        extra_readers: a.extra_readers,
        startup_timeout: Duration::from_secs_f64(a.startup_timeout),
        decision_timeout: Duration::from_secs_f64(a.decision_timeout),
        clock: a.clock,
    };
    ros::demand_generator::run(&a.ros.options(), &setup, &opts, |out| {
        let rss = ros::rss_mb();
        if a.json {
            let mut v = serde_json::json!({
                "run_id": out.run_id,
                "seed": out.seed,
                "outcome": out,
            });
            add_process_stats(&mut v, rss);
            println!("{}", serde_json::to_string(&v)?);
        } else {
            let m = &out.metrics;
            println!(
                "run {}: {} ticks in {:.2} s wall · served {} · avg total waiting {:.3} s · decisions {} · rejected inputs {} · RSS {:.0} MB",
                out.run_id,
                m.ticks,
                out.wall_s,
                m.served,
                m.avg_total_waiting_s(),
                m.decisions,
                out.counters.rejected_total(),
                rss.unwrap_or(f64::NAN)
            );
        }
        Ok(())
    })?;

    Ok(())
}

/// The match-maker: its episodes' summaries, and the totals at exit.
fn match_maker(a: MatchMakerArgs) -> Result<()> {
    let opts = ros::match_maker::Options {
        policy: a.policy.clone(),
        sample: a.sample,
        data_dir: a.data.clone(),
        episodes: a.episodes.0,
        idle_timeout: Duration::from_secs_f64(a.idle_timeout),
        startup_timeout: Duration::from_secs_f64(a.startup_timeout),
        match_timeout: Duration::from_secs_f64(a.match_timeout),
    };
    let out = ros::match_maker::run(&a.ros.options(), &opts, |e| {
        eprintln!(
            "[match_maker] episode {} (seed {}): {} decisions, {} matches, {} ticks skipped, RSS {:.0} MB (heap {:.1} MB)",
            e.run_id,
            e.seed,
            e.decisions,
            e.matches,
            e.ticks_skipped,
            ros::rss_mb().unwrap_or(f64::NAN),
            ros::heap_in_use_mb().unwrap_or(f64::NAN)
        );
    })?;
    let peak = ros::peak_rss_mb();
    if a.json {
        let mut v = serde_json::to_value(&out)?;
        v["peak_rss_mb"] = serde_json::json!(peak);
        v["poll_interrupts"] = serde_json::json!(ros::poll_guard::interrupts());
        println!("{}", serde_json::to_string(&v)?);
    }
    eprintln!(
        "[match_maker] {} episodes, {} decisions, {} matches, counters {}, peak RSS {:.0} MB, interrupted DDS waits {}",
        out.episodes,
        out.decisions,
        out.matches,
        serde_json::to_string(&out.counters)?,
        peak.unwrap_or(f64::NAN),
        ros::poll_guard::interrupts()
    );

    Ok(())
}

/// The matcher: its counters at exit.
fn matcher(a: MatcherArgs) -> Result<()> {
    let MatcherArgs {
        ros: flags,
        once,
        idle_timeout,
        startup_timeout,
        json,
        data,
    } = a;
    let r = flags.options();
    let net = ridematch::sim::city::RoadNetwork::cached(
        &data::RoadData::load(&data)?,
        &data::cache_dir(),
    )?;
    let counters = ros::matcher::run(
        &r,
        &net,
        once.then(|| ros::matcher::Once {
            startup: Duration::from_secs_f64(startup_timeout),
            idle: Duration::from_secs_f64(idle_timeout),
        }),
    )?;
    if json {
        let mut v = serde_json::to_value(&counters)?;
        v["poll_interrupts"] = serde_json::json!(ros::poll_guard::interrupts());
        println!("{}", serde_json::to_string(&v)?);
    }
    eprintln!(
        "[matcher] counters {}, peak RSS {:.0} MB, interrupted DDS waits {}",
        serde_json::to_string(&counters)?,
        ros::peak_rss_mb().unwrap_or(f64::NAN),
        ros::poll_guard::interrupts()
    );

    Ok(())
}

fn bench_matcher(a: BenchMatcherArgs) -> Result<()> {
    let BenchMatcherArgs {
        ros: flags,
        calls,
        data,
    } = a;
    let r = flags.options();
    let city = CityData::load(&data)?;
    let (hailing, pooling) = (
        Setup::default_for(&city, Mode::Hailing)?,
        Setup::default_for(&city, Mode::Pooling)?,
    );
    ros::matcher::bench_latency(&r, &hailing, &pooling, calls)?;

    Ok(())
}

/// The recorder: each bag's outcome as it is finished.
fn recorder(a: RecorderArgs) -> Result<()> {
    let RecorderArgs {
        ros: flags,
        bags_dir,
        out,
        idle_timeout,
        episodes,
        max_bag_duration,
        json,
        live,
        live_queue,
        live_allow_remote,
        live_page,
    } = a;
    let r = flags.options();
    let live = live.map(|addr| ridematch::live::LiveOptions {
        addr,
        limits: ridematch::live::Limits {
            messages: live_queue as usize,
            ..Default::default()
        },
        allow_remote: live_allow_remote,
        page: live_page,
    });
    ros::recorder::run(
        &r,
        &ros::recorder::Options {
            bags_dir,
            out,
            idle_timeout: Duration::from_secs_f64(idle_timeout),
            episodes: episodes.0,
            max_bag_duration_s: max_bag_duration,
            live,
        },
        |o| {
            let rss = ros::rss_mb();
            if json {
                if let Ok(mut v) = serde_json::to_value(o) {
                    add_process_stats(&mut v, rss);
                    println!("{v}");
                }
            }
            eprintln!(
                "[recorder] wrote {} ({} messages{}), counters {}, RSS {:.0} MB",
                o.bag.display(),
                o.messages.iter().map(|m| m.1).sum::<u64>(),
                if o.complete { "" } else { ", incomplete" },
                serde_json::to_string(&o.counters).unwrap_or_default(),
                rss.unwrap_or(f64::NAN)
            );
        },
    )?;
    eprintln!(
        "[recorder] peak RSS {:.0} MB, interrupted DDS waits {}",
        ros::peak_rss_mb().unwrap_or(f64::NAN),
        ros::poll_guard::interrupts()
    );

    Ok(())
}

/// The flags every node takes, as [`RosOptions`].
#[derive(Debug, Clone, Args)]
pub struct RosFlags {
    /// DDS domain id (default: ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    pub domain_id: Option<u16>,
    /// Node namespace (ROS style, e.g. /fleet_a); every topic and the service resolve against it
    /// (`--ros-args -r __ns:=/fleet_a` does the same).
    #[arg(long, default_value = "/")]
    pub namespace: String,
    /// Service mapping of MatchBatch: `enhanced` talks to rmw_fastrtps peers, `cyclone` to
    /// rmw_cyclonedds peers (both sides must agree).
    #[arg(long, value_parser = ["enhanced", "cyclone"], default_value = "enhanced")]
    pub service_mapping: String,
    /// Discover and talk on every network interface instead of loopback only (`--all-interfaces`
    /// alone = true; `--all-interfaces=false` as launch files pass it).
    #[arg(long, num_args = 0..=1, default_missing_value = "true", default_value_t = false, action = clap::ArgAction::Set)]
    pub all_interfaces: bool,
    /// Largest sample this node sends, bytes: larger pools, answers and assignments travel in
    /// parts, because rustdds cannot deliver a sample that needs fragmentation [default: 60000 on
    /// loopback, 1200 with --all-interfaces]
    #[arg(long, value_parser = parse_sample_bytes)]
    pub max_sample_bytes: Option<usize>,
    /// DDS Security: an SROS2-style keystore (made by launch_scripts/keystore.sh); the node
    /// authenticates with its enclave's identity, and talks only to participants of the same
    /// CA, on the topics its permissions allow, encrypted. Needs the `security` build feature.
    /// As with SROS2, ROS_SECURITY_ENABLE=true with ROS_SECURITY_KEYSTORE does the same
    #[arg(long, value_name = "DIR")]
    pub keystore: Option<std::path::PathBuf>,
    /// The enclave within the keystore (else ROS_SECURITY_ENCLAVE) [default: /ridematch/<node>]
    #[arg(long)]
    pub enclave: Option<String>,
    /// A managed node (ROS 2 lifecycle): start unconfigured and take part in episodes only once
    /// a client has configured and activated it (`ros2 lifecycle set /<node> configure`, then
    /// `activate`). Without it the node starts active. Either way its lifecycle services answer:
    /// `deactivate` lets it finish its episode and take no new one, `shutdown` stops it
    #[arg(long, num_args = 0..=1, default_missing_value = "true", default_value_t = false, action = clap::ArgAction::Set)]
    pub lifecycle: bool,
}

impl RosFlags {
    pub fn options(&self) -> RosOptions {
        RosOptions {
            domain_id: self.domain_id,
            namespace: self.namespace.clone(),
            service_mapping: if self.service_mapping == "cyclone" {
                Mapping::Cyclone
            } else {
                Mapping::Enhanced
            },
            all_interfaces: self.all_interfaces,
            max_sample_bytes: self.max_sample_bytes,
            keystore: self.keystore.clone(),
            enclave: self.enclave.clone(),
            lifecycle: self.lifecycle,
        }
    }
}

fn parse_sample_bytes(s: &str) -> Result<usize, String> {
    use ridematch::protocol::parts::{LOOPBACK_SAMPLE_BYTES, MIN_SAMPLE_BYTES};
    let n: usize = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of bytes"))?;
    if !(MIN_SAMPLE_BYTES..=LOOPBACK_SAMPLE_BYTES).contains(&n) {
        return Err(format!(
            "{n} is outside {MIN_SAMPLE_BYTES}..={LOOPBACK_SAMPLE_BYTES} bytes (a sample must fit one UDP datagram)"
        ));
    }
    Ok(n)
}
