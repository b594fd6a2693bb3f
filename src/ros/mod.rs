//! The ROS 2 nodes (feature `ros`), thin layers over the offline core, on `ros2-client`/`rustdds`
//! (no ROS installation needed):
//!
//! | node | module | job |
//! |---|---|---|
//! | `demand_generator` | [`demand_generator`] | the world: publishes requests, driver states, events, ticks and `/clock`; applies assignments |
//! | `match_maker` | [`match_maker`] | keeps the pool from the topics, runs the timing policy every tick, calls the matcher |
//! | `matcher` | [`matcher`] | the `MatchBatch` service |
//! | `recorder` | [`recorder`] | writes every topic of [`crate::protocol::topics::RECORDED`] to a rosbag2-compatible MCAP bag |
//!
//! Each runs its [`crate::machine`] state machine under the one node loop, [`driver::drive`]; the
//! node's module is its topic wiring.
//!
//! ## Lockstep protocol (docs/ARCHITECTURE.md, "Lockstep protocol")
//! For tick t the world publishes the tick's requests, driver-state changes and events, then a
//! `WorldTick` with running totals per topic, then `/clock` = t. The match-maker decides for t
//! only when it holds as many messages as the totals say (DDS orders samples per writer, not
//! across topics), calls the matcher when it matches, publishes the `Assignments` and then the
//! `MatchDecision` for t. The world applies them and only then runs tick t+1; it also never runs
//! more than [`crate::protocol::topics::RECORDER_MAX_LAG_TICKS`] ahead of the recorder's `Progress`. Every
//! topic is reliable, with a KeepLast depth on both sides far beyond what a reader may lag (a
//! whole default episode for the world's streams, over 100 ticks for the per-tick topics). So
//! nothing is lost and a run is exactly the in-process `ridematch simulate` episode of the same
//! seed.
//!
//! ## Network safety
//! Participants bind to loopback only unless `--all-interfaces` is given; the domain id comes from
//! `--domain-id`, else `ROS_DOMAIN_ID`, else 0.

pub mod demand_generator;
pub mod driver;
pub mod lifecycle;
pub mod match_maker;
pub mod matcher;
pub mod names;
pub mod poll_guard;
pub mod recorder;
pub mod signals;
pub mod watchdog;

use crate::protocol::msgs::{ridematch_msgs as rm, RosMessage};
use crate::protocol::topics::{Qos, Topic};
use crate::protocol::wire::{Counters, Participant, Reject};
use anyhow::{Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::{
    qos::{Durability, History, Reliability, WhenFull},
    Context, MessageTypeName, Name, Node, NodeName, NodeOptions, ParameterValue, QosProfile,
    ServiceMapping, ServiceTypeName,
};
use std::net::{IpAddr, Ipv4Addr};
use std::time::Duration;

/// Options every node takes (the CLI's flags are `cli::node::RosFlags`); `Default` is a
/// loopback-only node on domain ROS_DOMAIN_ID (else 0) in the root namespace.
#[derive(Debug, Clone)]
pub struct RosOptions {
    /// DDS domain id (default: ROS_DOMAIN_ID, else 0).
    pub domain_id: Option<u16>,
    /// Node namespace (ROS style, e.g. /fleet_a); every topic and the service resolve against it
    /// (`--ros-args -r __ns:=/fleet_a` does the same).
    pub namespace: String,
    /// Service mapping of MatchBatch: `enhanced` talks to rmw_fastrtps peers, `cyclone` to
    /// rmw_cyclonedds peers (both sides must agree).
    pub service_mapping: Mapping,
    /// Discover and talk on every network interface instead of loopback only (`--all-interfaces`
    /// alone = true; `--all-interfaces=false` as launch files pass it).
    pub all_interfaces: bool,
    /// Largest sample this node sends, bytes: larger pools, answers and assignments travel in
    /// parts, because rustdds cannot deliver a sample that needs fragmentation [default: 60000 on
    /// loopback, 1200 with --all-interfaces]
    pub max_sample_bytes: Option<usize>,
    /// DDS Security: an SROS2-style keystore (made by launch_scripts/keystore.sh); the node
    /// authenticates with its enclave's identity, and talks only to participants of the same
    /// CA, on the topics its permissions allow, encrypted. Needs the `security` build feature.
    /// As with SROS2, ROS_SECURITY_ENABLE=true with ROS_SECURITY_KEYSTORE does the same
    pub keystore: Option<std::path::PathBuf>,
    /// The enclave within the keystore (else ROS_SECURITY_ENCLAVE) [default: /ridematch/<node>]
    pub enclave: Option<String>,
    /// A managed node (ROS 2 lifecycle): start unconfigured and take part in episodes only once
    /// a client has configured and activated it (`ros2 lifecycle set /<node> configure`, then
    /// `activate`). Without it the node starts active. Either way its lifecycle services answer:
    /// `deactivate` lets it finish its episode and take no new one, `shutdown` stops it
    pub lifecycle: bool,
}

impl Default for RosOptions {
    fn default() -> Self {
        RosOptions {
            domain_id: None,
            namespace: "/".into(),
            service_mapping: Mapping::Enhanced,
            all_interfaces: false,
            max_sample_bytes: None,
            keystore: None,
            enclave: None,
            lifecycle: false,
        }
    }
}

/// The participant builder with DDS Security from `keystore/enclaves/<enclave>` (SROS2 file
/// names: identity_ca.cert.pem, cert.pem, key.pem, permissions_ca.cert.pem, governance.p7s,
/// permissions.p7s).
#[cfg(feature = "security")]
fn secured(
    builder: rustdds::DomainParticipantBuilder,
    keystore: &std::path::Path,
    enclave: &str,
) -> Result<rustdds::DomainParticipantBuilder> {
    let dir = keystore
        .join("enclaves")
        .join(enclave.trim_start_matches('/'));
    for f in crate::protocol::keystore::ENCLAVE_FILES {
        anyhow::ensure!(
            dir.join(f).is_file(),
            "the keystore enclave {} has no {f} (make it with launch_scripts/keystore.sh {})",
            dir.display(),
            keystore.display()
        );
    }
    Ok(builder.builtin_security(
        rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(dir, String::new()),
    ))
}

#[cfg(not(feature = "security"))]
fn secured(
    _: rustdds::DomainParticipantBuilder,
    _: &std::path::Path,
    _: &str,
) -> Result<rustdds::DomainParticipantBuilder> {
    anyhow::bail!(
        "--keystore needs DDS Security, which this binary was built without (cargo feature `security`)"
    )
}

/// The MatchBatch service mapping: `Enhanced` talks to rmw_fastrtps peers, `Cyclone` to
/// rmw_cyclonedds peers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mapping {
    #[default]
    Enhanced,
    Cyclone,
}

impl Mapping {
    pub fn to_ros(self) -> ServiceMapping {
        match self {
            Mapping::Enhanced => ServiceMapping::Enhanced,
            Mapping::Cyclone => ServiceMapping::Cyclone,
        }
    }
}

impl RosOptions {
    pub fn domain(&self) -> Result<u16> {
        if let Some(d) = self.domain_id {
            return Ok(d);
        }
        match std::env::var("ROS_DOMAIN_ID") {
            Ok(s) if !s.trim().is_empty() => s
                .trim()
                .parse()
                .with_context(|| format!("ROS_DOMAIN_ID=`{s}` is not a domain id")),
            _ => Ok(0),
        }
    }

    /// Bytes per sample this node sends ([`crate::protocol::parts`]).
    pub fn sample_budget(&self) -> usize {
        self.max_sample_bytes.unwrap_or(if self.all_interfaces {
            crate::protocol::parts::NETWORK_SAMPLE_BYTES
        } else {
            crate::protocol::parts::LOOPBACK_SAMPLE_BYTES
        })
    }

    /// A DDS participant (loopback-only unless `--all-interfaces`) and its ROS context, with the
    /// DDS threads it started (for [`start_node`]'s watch). The threads inherit a mask that
    /// blocks the stop signals ([`signals`]), and an interrupted wait does not end their loops
    /// ([`poll_guard`]).
    pub fn context(&self, node: &str) -> Result<(Context, watchdog::Watch)> {
        limit_allocator_arenas();
        show_dds_log();
        signals::block_in_this_thread();
        poll_guard::install();
        let mut builder = rustdds::DomainParticipantBuilder::new(self.domain()?);
        if !self.all_interfaces {
            builder = builder.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
        }
        if let Some(keystore) = self.keystore()? {
            builder = secured(builder, &keystore, &self.enclave(node))?;
        }
        let (dp, threads) = watchdog::DdsThreads::started_by(|| builder.build())
            .context("cannot create the DDS participant")?;
        let participant = dp.clone();
        let discovery_info = watchdog::discovery_info_reader(&dp)
            .context("cannot create the ros_discovery_info watch")?;
        let ctx =
            Context::from_domain_participant(dp).context("cannot create the ROS 2 context")?;
        Ok((
            ctx,
            watchdog::Watch {
                threads,
                participant,
                discovery_info,
            },
        ))
    }

    /// The keystore: `--keystore`, else (as SROS2 reads them) ROS_SECURITY_KEYSTORE when
    /// ROS_SECURITY_ENABLE is `true`; none means plain DDS.
    pub fn keystore(&self) -> Result<Option<std::path::PathBuf>> {
        if let Some(k) = &self.keystore {
            return Ok(Some(k.clone()));
        }
        if std::env::var("ROS_SECURITY_ENABLE").is_ok_and(|v| v.eq_ignore_ascii_case("true")) {
            return match std::env::var_os("ROS_SECURITY_KEYSTORE") {
                Some(k) if !k.is_empty() => Ok(Some(k.into())),
                _ => anyhow::bail!(
                    "ROS_SECURITY_ENABLE=true but ROS_SECURITY_KEYSTORE is not set (or give --keystore)"
                ),
            };
        }
        Ok(None)
    }

    /// The keystore enclave a node's identity and permissions come from.
    pub fn enclave(&self, node: &str) -> String {
        self.enclave
            .clone()
            .or_else(|| {
                std::env::var("ROS_SECURITY_ENCLAVE")
                    .ok()
                    .filter(|e| !e.is_empty())
            })
            .unwrap_or_else(|| format!("/ridematch/{node}"))
    }

    /// A node named `name` in the namespace, with read-only parameters describing its settings
    /// (visible to `ros2 param list/get`).
    pub fn node(
        &self,
        ctx: &Context,
        name: &str,
        params: &[(&str, ParameterValue)],
    ) -> Result<Node> {
        let mut opts = NodeOptions::new()
            .enable_rosout(true)
            .start_parameter_services(true);
        for (k, v) in params {
            opts = opts.declare_parameter(k, v.clone());
        }
        let args = process_ros_args();
        let name = args.node_name(name);
        let namespace = args.namespace(&name, &self.namespace)?;
        let node_name = NodeName::new(&namespace, &name)
            .with_context(|| format!("bad node name {namespace}/{name}"))?;
        ctx.new_node(node_name, opts)
            .context("cannot create the node")
    }
}

/// The DDS QoS of a topic's table entry; writers and readers use the same.
pub fn qos(q: Qos) -> QosProfile {
    let p = QosProfile::publisher_default()
        .history(History::KeepLast {
            depth: q.depth as usize,
        })
        .durability(if q.transient_local {
            Durability::TransientLocal
        } else {
            Durability::Volatile
        });
    if q.reliable {
        p.reliability(Reliability::Reliable {
            when_full: WhenFull::Block,
        })
    } else {
        p.reliability(Reliability::BestEffort)
    }
}

/// The `--ros-args` of this process (remaps, parameters), set once by the CLI.
static ROS_ARGS: std::sync::OnceLock<names::RosCliArgs> = std::sync::OnceLock::new();

/// Sets the process's ROS arguments (before any node is created; later calls are ignored).
pub fn set_process_ros_args(args: names::RosCliArgs) {
    let _ = ROS_ARGS.set(args);
}

fn process_ros_args() -> &'static names::RosCliArgs {
    ROS_ARGS.get_or_init(names::RosCliArgs::default)
}

/// The full name of one of our topics or services for `node`: the table's name taken relative to
/// the node's namespace, then the process's remaps.
pub fn resolved_name(node: &Node, name: &str) -> Result<Name> {
    let fq = node.fully_qualified_name();
    let base = fq.rsplit('/').next().unwrap_or_default();
    let full =
        process_ros_args().topic_name(name.trim_start_matches('/'), node.namespace(), base)?;
    Name::parse(&full).with_context(|| format!("bad topic name {full}"))
}

fn topic_of<T: RosMessage>(node: &mut Node, t: &Topic) -> Result<rustdds::Topic> {
    let name = resolved_name(node, t.name)?;
    node.create_topic(
        &name,
        MessageTypeName::new(T::PACKAGE, T::NAME),
        &qos(t.qos),
    )
    .with_context(|| format!("cannot create topic {}", t.name))
}

pub fn publisher<T: RosMessage + ros2_client::Message>(
    node: &mut Node,
    t: &Topic,
) -> Result<ros2_client::Publisher<T>> {
    let topic = topic_of::<T>(node, t)?;
    node.create_publisher(&topic, Some(qos(t.qos)))
        .with_context(|| format!("cannot publish {}", t.name))
}

/// Publishes `m` on `topic` through `p`, naming the topic if it cannot.
pub fn put<T: ros2_client::Message + std::fmt::Debug>(
    p: &ros2_client::Publisher<T>,
    topic: &Topic,
    m: T,
) -> Result<()> {
    p.publish(m)
        .map_err(|e| anyhow::anyhow!("cannot publish on {}: {e:?}", topic.name))
}

pub fn subscription<T: RosMessage + ros2_client::Message + 'static>(
    node: &mut Node,
    t: &Topic,
) -> Result<ros2_client::Subscription<T>> {
    let topic = topic_of::<T>(node, t)?;
    node.create_subscription(&topic, Some(qos(t.qos)))
        .with_context(|| format!("cannot subscribe to {}", t.name))
}

/// A subscription's samples as `Result<(T, sender), Reject>`: undecodable samples become
/// [`Reject::Undecodable`] instead of ending the stream, and samples with a string or sequence
/// longer than its `.msg` bound [`Reject::OverBound`].
pub fn samples<T: RosMessage + 'static>(
    sub: &ros2_client::Subscription<T>,
) -> futures::stream::LocalBoxStream<'_, Result<(T, Participant), Reject>> {
    numbered_samples(sub)
        .map(|r| r.map(|(m, from, _)| (m, from)))
        .boxed_local()
}

/// [`samples`] with each sample's writer sequence number (1 for a writer's first sample).
pub fn numbered_samples<T: RosMessage + 'static>(
    sub: &ros2_client::Subscription<T>,
) -> futures::stream::LocalBoxStream<'_, Result<(T, Participant, u64), Reject>> {
    sub.async_stream()
        .map(|r| {
            let (m, info) = r.map_err(|e| Reject::Undecodable(e.to_string()))?;
            m.check_bounds().map_err(Reject::OverBound)?;
            let seq = info.sequence_number().max(0) as u64;
            Ok((m, participant_of(&info), seq))
        })
        .boxed_local()
}

/// A node that is up ([`start_node`]): its lifecycle, its log, and what tells its loop to stop.
/// Dropping it stops the heartbeat and lifecycle threads of this participant.
pub struct Started {
    pub lifecycle: lifecycle::LifecycleHandle,
    pub log: NodeLog,
    /// Says once, within [`WATCH_PERIOD`], that this participant's DDS threads ended or that the
    /// process did not run for longer than [`SILENCE_PEERS_FORGET`].
    pub lost: smol::channel::Receiver<ParticipantLost>,
    _threads_stop: smol::channel::Sender<()>,
}

impl Started {
    /// What stops the node's loop: SIGHUP, SIGINT, SIGTERM (subscribed from now on; before, they
    /// end the process) or the loss of the participant.
    pub fn stops(&self) -> futures::stream::BoxStream<'static, Stop> {
        futures::stream::select(
            signals::subscribe().map(Stop::Signal),
            self.lost.clone().map(Stop::ParticipantLost),
        )
        .boxed()
    }
}

/// Why a node's loop stops before its work is done.
#[derive(Debug, Clone)]
pub enum Stop {
    Signal(signals::Signal),
    ParticipantLost(ParticipantLost),
}

/// This node's DDS participant stopped working. The node replaces the participant
/// ([`healing`]) or, where it cannot, stops with this error.
#[derive(Debug, Clone, thiserror::Error)]
#[error("this node's DDS participant stopped working: {why}")]
pub struct ParticipantLost {
    pub why: LostBecause,
}

/// How a participant is known to be lost.
#[derive(Debug, Clone)]
pub enum LostBecause {
    /// Threads of it ended: RustDDS ends its event loop and discovery on any error it meets, and
    /// logs it only with `RUST_LOG`.
    ThreadsEnded(Vec<String>),
    /// The process did not run for this long (stopped, frozen): longer than its peers keep a
    /// silent participant ([`SILENCE_PEERS_FORGET`]). RustDDS then drops it; when it is heard
    /// again under the same GUID, its peers match its built-in endpoints anew but never its
    /// topics (they take the re-sent discovery data for data they have read), so neither side
    /// hears the other again. A new participant is discovered from scratch.
    Paused(Duration),
    /// A peer this node needs was not discovered in time although it may be there: a discovery
    /// exchange that stalls is not repaired (seen: a matcher serving, and a match-maker that
    /// never matched its service), and a new participant starts it afresh.
    NotDiscovered(String),
    /// A ROS 2 peer discovered this participant but its `ros_discovery_info` never arrived: the
    /// peer lost this participant's first subscriptions ([`watchdog::Unheard`]), so it never
    /// talks to them; a new participant is discovered afresh.
    Unheard { peer: Participant, silent: Duration },
}

/// How long a node waits for a peer's endpoints on one participant before it tries a new one
/// (within its start-up timeout).
pub const DISCOVERY_RETRY: Duration = Duration::from_secs(10);

impl std::fmt::Display for LostBecause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LostBecause::ThreadsEnded(threads) => write!(
                f,
                "its threads {threads:?} ended (RUST_LOG=rustdds=error shows why)"
            ),
            LostBecause::Paused(d) => write!(
                f,
                "the process did not run for {:.1} s (more than {} s): its peers may have dropped this participant, and RustDDS never matches a dropped participant's topics again",
                d.as_secs_f64(),
                SILENCE_PEERS_FORGET.as_secs()
            ),
            LostBecause::NotDiscovered(what) => {
                write!(f, "{what} (its discovery may have stalled)")
            }
            LostBecause::Unheard { peer, silent } => write!(
                f,
                "the ROS 2 participant {peer} discovered it {:.0} s ago but never sent it its {} (that peer lost this participant's first endpoints)",
                silent.as_secs_f64(),
                watchdog::ROS_DISCOVERY_TOPIC
            ),
        }
    }
}

/// A pause after which this node's peers may have forgotten its participant: RustDDS drops a
/// participant 50 s after its last announcement (it announces every 10 s), so 40 s of silence
/// can be enough; a margin below that.
pub const SILENCE_PEERS_FORGET: Duration = Duration::from_secs(30);

/// Brings a node up once its endpoints exist: its heartbeats (as `role`, watching the peers of
/// the roles in `watch`) and the watch over its participant's DDS `threads`, its lifecycle
/// services (in the state of `keep` after a heal; `keep` then holds them for the next), the spinner (parameters, graph), and its log,
/// which says it is ready.
pub fn start_node(
    node: &mut Node,
    ros: &RosOptions,
    name: &'static str,
    (role, watch): (u8, &'static [u8]),
    on_shutdown: lifecycle::OnShutdown,
    (watched, keep): (watchdog::Watch, &mut Option<lifecycle::LifecycleHandle>),
) -> Result<Started> {
    let (stop_tx, stop_rx) = smol::channel::bounded(1);
    let (lost_tx, lost) = smol::channel::bounded(1);
    let watchdog::Watch {
        threads,
        participant,
        discovery_info,
    } = watched;
    start_liveliness(
        node,
        name,
        (role, watch),
        threads,
        (lost_tx.clone(), stop_rx.clone()),
    )?;
    let lifecycle = lifecycle::serve(node, ros, name, on_shutdown, keep.take(), stop_rx.clone())?;
    *keep = Some(lifecycle.clone());
    spin(node)?;
    watch_unheard(
        node,
        name,
        (participant, discovery_info),
        (lost_tx, stop_rx),
    )?;
    let log = NodeLog::new(name, node);
    log.info(&format!("ready as {}", node.fully_qualified_name()));
    Ok(Started {
        lifecycle,
        log,
        lost,
        _threads_stop: stop_tx,
    })
}

/// What a node's loop does with a [`Stop`]: a signal is returned (the node stops cleanly), a lost
/// participant becomes the error that makes [`healing`] replace it.
pub fn signal_or_lost(stop: Option<Stop>) -> Result<signals::Signal> {
    match stop {
        Some(Stop::Signal(s)) => Ok(s),
        Some(Stop::ParticipantLost(lost)) => Err(lost.into()),
        None => Err(anyhow::anyhow!("the node's stop stream ended")),
    }
}

/// Heals in a row (each participant lost within [`HEALTHY_RUN`] of the one before) after which a
/// node gives up: a participant that dies again and again is not something a new one fixes.
pub const MAX_HEALS: u32 = 20;

/// A participant that worked this long before it was lost starts the count of
/// [`MAX_HEALS`] afresh: a service that heals after each of many laptop suspends over months
/// is not failing.
pub const HEALTHY_RUN: Duration = Duration::from_secs(600);

/// Runs a node's shell, and again on a fresh participant whenever it returns
/// [`ParticipantLost`] (at most [`MAX_HEALS`] times in a row): `run` gets how many participants
/// it replaced so far. Any other end, good or bad, is returned as it is.
pub fn healing<T>(name: &str, mut run: impl FnMut(u32) -> Result<T>) -> Result<T> {
    let (mut restarts, mut in_a_row) = (0, 0);
    loop {
        let started = std::time::Instant::now();
        match run(restarts) {
            Err(e) if e.downcast_ref::<ParticipantLost>().is_some() => {
                in_a_row = if started.elapsed() > HEALTHY_RUN {
                    1
                } else {
                    in_a_row + 1
                };
                if in_a_row > MAX_HEALS {
                    return Err(e.context(format!(
                        "{MAX_HEALS} participants in a row were lost within {HEALTHY_RUN:?} of each other: giving up"
                    )));
                }
                restarts += 1;
                eprintln!(
                    "[{name}] {e}: replacing it (participant_restarts = {restarts}) and rejoining"
                );
            }
            other => return other,
        }
    }
}

/// This process's participant (its GUID prefix), as peers and the world's snapshot name it.
pub fn own_participant(ctx: &Context) -> Participant {
    use rustdds::RTPSEntity;
    let mut prefix = [0u8; 12];
    prefix.copy_from_slice(&ctx.domain_participant().guid().to_bytes()[..12]);
    Participant(prefix)
}

/// Wall-clock time, nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The participant (GUID prefix: the first 12 bytes of the writer's GID) that sent a sample.
pub fn participant_of(info: &ros2_client::MessageInfo) -> Participant {
    let gid = info.publisher_gid();
    let mut prefix = [0u8; 12];
    prefix.copy_from_slice(&gid.as_bytes()[..12]);
    Participant(prefix)
}

/// Longest a node waits, once it has an episode, for a writer on each topic it reads before it
/// joins anyway (with a warning).
pub const JOIN_WAIT: Duration = Duration::from_secs(10);

/// Waits until every count of `writers()` (matched writers per topic the node reads) is at least
/// 1, at most [`JOIN_WAIT`], then returns; warns when it gave up. A node joins an episode only once
/// it can hear every peer it needs: the world starts at the JOINEDs, and a volatile sample sent
/// before a reader matched is lost. Under DDS Security a pair of participants matches only after
/// its handshake, so seconds later than plain discovery.
pub fn await_writers(log: &NodeLog, run_id: &str, writers: impl Fn() -> Vec<usize>) {
    let deadline = std::time::Instant::now() + JOIN_WAIT;
    while writers().contains(&0) {
        if std::time::Instant::now() > deadline {
            log.warn(&format!(
                "joining episode {run_id} although a topic it reads has no matched writer after {JOIN_WAIT:?} (matched writers per topic: {:?})",
                writers()
            ));
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// How often a node beats on `/ridematch/heartbeat`.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(500);
/// Silence after which a watched peer counts as gone (3 missed beats; with the 100-ms check, a
/// dead peer is reported within 1.6 s of its last beat, i.e. within 2 s of its death).
pub const PEER_LEASE: Duration = Duration::from_millis(1500);

/// How often the heartbeat thread looks at the participant's DDS threads.
pub const WATCH_PERIOD: Duration = Duration::from_millis(100);

/// This node's heartbeat, its watch over the peers whose roles are in `watch` and over its own
/// participant's DDS `threads`, on a thread of their own (so no wait of the node delays them):
/// beats every [`HEARTBEAT_PERIOD`], logs (stderr and `/rosout`) a watched peer silent for
/// [`PEER_LEASE`] and its return, and says on the returned channel when a DDS thread of its own
/// ended (then the thread stops, as it does when `stop`'s sender is dropped). DDS liveliness QoS
/// would be the standard tool for peers, but rustdds tracks it per participant only, with a
/// fixed 50-s lease.
fn start_liveliness(
    node: &mut Node,
    name: &'static str,
    (me, watch): (u8, &'static [u8]),
    threads: watchdog::DdsThreads,
    (lost_tx, stop): (
        smol::channel::Sender<ParticipantLost>,
        smol::channel::Receiver<()>,
    ),
) -> Result<()> {
    let publisher = publisher::<rm::Progress>(node, &crate::protocol::topics::HEARTBEAT)?;
    let subscription = subscription::<rm::Progress>(node, &crate::protocol::topics::HEARTBEAT)?;
    let log = NodeLog::new(name, node);
    let me_name = node.fully_qualified_name();
    if threads.is_empty() {
        log.warn("cannot find this participant's DDS threads (no /proc?): a DDS loop that ends will go unnoticed");
    }
    std::thread::Builder::new()
        .name("heartbeat".into())
        .spawn(move || {
            let mut live = crate::protocol::wire::Liveness::new(PEER_LEASE);
            let mut next_beat = std::time::Instant::now();
            let mut last_round = std::time::Instant::now();
            while !stop.is_closed() {
                let ended = threads.ended();
                // The monotonic clock runs on while the process is stopped.
                let gap = last_round.elapsed();
                let why = if !ended.is_empty() {
                    Some(LostBecause::ThreadsEnded(ended))
                } else if gap > SILENCE_PEERS_FORGET {
                    Some(LostBecause::Paused(gap))
                } else {
                    None
                };
                if let Some(why) = why {
                    let lost = ParticipantLost { why };
                    eprintln!("[{name}] {lost}");
                    let _ = lost_tx.try_send(lost);
                    return;
                }
                let now = std::time::Instant::now();
                last_round = now;
                if now >= next_beat {
                    let _ = publisher.publish(rm::Progress {
                        node: me_name.clone(),
                        role: me,
                        kind: rm::Progress::ALIVE,
                        ..Default::default()
                    });
                    next_beat = now + HEARTBEAT_PERIOD;
                }
                // Undecodable or stray samples are not this thread's business: skip them.
                while let Ok(Some((h, info))) = subscription.take() {
                    if h.kind == rm::Progress::ALIVE && h.role != me && watch.contains(&h.role) {
                        if let Some(back) = live.beat(participant_of(&info), h.role, &h.node, now) {
                            log.info(&back.to_string());
                        }
                    }
                }
                for gone in live.check(now) {
                    log.warn(&gone.to_string());
                }
                std::thread::sleep(WATCH_PERIOD);
            }
        })
        .context("cannot spawn the heartbeat thread")?;
    Ok(())
}

/// How often the ROS 2 participants this one discovered are looked up.
const UNHEARD_CHECK_PERIOD: Duration = Duration::from_secs(1);

/// Says (on `lost`) that a ROS 2 peer discovered this participant but none of its
/// `ros_discovery_info` samples reached it within [`watchdog::UNHEARD_LIMIT`]
/// ([`LostBecause::Unheard`]), at most [`watchdog::MAX_HEALS_PER_UNHEARING_PEER`] times per
/// peer; after that the peer is only logged. The samples come from the participant's own
/// [`watchdog::DiscoveryInfoReader`].
fn watch_unheard(
    node: &Node,
    name: &'static str,
    (participant, mut samples): (rustdds::DomainParticipant, watchdog::DiscoveryInfoReader),
    (lost_tx, stop): (
        smol::channel::Sender<ParticipantLost>,
        smol::channel::Receiver<()>,
    ),
) -> Result<()> {
    let log = NodeLog::new(name, node);
    std::thread::Builder::new()
        .name("unheard-watch".into())
        .spawn(move || {
            let mut unheard = watchdog::Unheard::default();
            let mut next_check = std::time::Instant::now();
            while !stop.is_closed() {
                std::thread::sleep(WATCH_PERIOD);
                // Undecodable samples say nothing about their sender here: skipped.
                while let Ok(Some(sample)) = samples.take_next_sample() {
                    let mut prefix = [0u8; 12];
                    prefix.copy_from_slice(sample.sample_info().writer_guid().prefix.as_ref());
                    unheard.heard(Participant(prefix));
                }
                let now = std::time::Instant::now();
                if now < next_check {
                    continue;
                }
                next_check = now + UNHEARD_CHECK_PERIOD;
                unheard.present(&ros_peers(&participant), now);
                if let Some((peer, silent)) = unheard.overdue(now, watchdog::UNHEARD_LIMIT) {
                    if watchdog::blame(peer) {
                        let lost = ParticipantLost {
                            why: LostBecause::Unheard { peer, silent },
                        };
                        eprintln!("[{name}] {lost}");
                        let _ = lost_tx.try_send(lost);
                        return;
                    }
                    log.warn(&format!(
                        "the ROS 2 participant {peer} has not sent its {} for {:.0} s although it was discovered; {} new participants did not change that, so this one stays (is that peer stopped, or not a ROS 2 node?)",
                        watchdog::ROS_DISCOVERY_TOPIC,
                        silent.as_secs_f64(),
                        watchdog::MAX_HEALS_PER_UNHEARING_PEER
                    ));
                    unheard.heard(peer);
                }
            }
        })
        .context("cannot spawn the unheard-watch thread")?;
    Ok(())
}

/// The remote participants with a `ros_discovery_info` writer (every ROS 2 participant has one).
fn ros_peers(dp: &rustdds::DomainParticipant) -> std::collections::HashSet<Participant> {
    use rustdds::RTPSEntity;
    let me = dp.guid().prefix;
    dp.discovered_writers()
        .into_iter()
        .filter(|w| w.publication_topic_data.topic_name == watchdog::ROS_DISCOVERY_TOPIC)
        .map(|w| w.writer_proxy.remote_writer_guid.prefix)
        .filter(|p| *p != me)
        .map(|p| {
            let mut prefix = [0u8; 12];
            prefix.copy_from_slice(&p.as_ref()[..12]);
            Participant(prefix)
        })
        .collect()
}

/// The request/reply QoS of `MatchBatch`.
pub(crate) fn service_qos() -> QosProfile {
    qos(Qos {
        reliable: true,
        transient_local: false,
        depth: crate::protocol::topics::SERVICE_DEPTH,
    })
}

fn match_batch_name(node: &Node) -> Result<(Name, ServiceTypeName)> {
    Ok((
        resolved_name(node, crate::protocol::topics::MATCH_BATCH_SERVICE)?,
        ServiceTypeName::new("ridematch_msgs", "MatchBatch"),
    ))
}

pub type MatchBatchClient = ros2_client::Client<rm::MatchBatchRequest, rm::MatchBatchResponse>;
pub type MatchBatchServer = ros2_client::Server<rm::MatchBatchRequest, rm::MatchBatchResponse>;

/// A `MatchBatch` client with the configured service mapping.
pub fn match_batch_client(node: &mut Node, ros: &RosOptions) -> Result<MatchBatchClient> {
    let (name, ty) = match_batch_name(node)?;
    node.create_client(
        ros.service_mapping.to_ros(),
        &name,
        &ty,
        service_qos(),
        service_qos(),
    )
    .context("cannot create the MatchBatch client")
}

/// The `MatchBatch` server with the configured service mapping.
pub fn match_batch_server(node: &mut Node, ros: &RosOptions) -> Result<MatchBatchServer> {
    let (name, ty) = match_batch_name(node)?;
    node.create_server(
        ros.service_mapping.to_ros(),
        &name,
        &ty,
        service_qos(),
        service_qos(),
    )
    .context("cannot create the MatchBatch server")
}

/// Waits until a matcher serves `MatchBatch`, or fails after `timeout`.
pub fn wait_for_matcher(client: &MatchBatchClient, node: &Node, timeout: Duration) -> Result<()> {
    smol::block_on(async {
        futures::select! {
            _ = client.wait_for_service(node).fuse() => Ok(()),
            _ = after(timeout).fuse() => Err(anyhow::anyhow!("no matcher serving {} within {timeout:?}", crate::protocol::topics::MATCH_BATCH_SERVICE)),
        }
    })
}

/// Tries of one `MatchBatch` call before the matcher counts as gone.
pub const MATCH_TRIES: u32 = 2;

/// How `MatchBatch` is called: the wait per call and the bytes per sample.
#[derive(Debug, Clone, Copy)]
pub struct MatchCall {
    pub timeout: Duration,
    pub sample_budget: usize,
}

/// One call, sent again when no answer comes within the timeout (a lost request or a restarted
/// matcher); an error naming the matcher after [`MATCH_TRIES`].
async fn call_with_retry(
    client: &MatchBatchClient,
    request: &rm::MatchBatchRequest,
    label: &str,
    timeout: Duration,
    log: &NodeLog,
    counters: &mut Counters,
) -> Result<rm::MatchBatchResponse> {
    for attempt in 1..=MATCH_TRIES {
        let answer = futures::select! {
            r = client.async_call_service(request.clone()).fuse() => Some(r),
            _ = after(timeout).fuse() => None,
        };
        match answer {
            Some(Ok(r)) => return Ok(r),
            Some(Err(e)) => anyhow::bail!("MatchBatch call for {label} failed: {e:?}"),
            None => {
                counters.handled("matcher_timeouts");
                log.warn(&format!(
                    "no MatchBatch answer for {label} within {timeout:?} (try {attempt} of {MATCH_TRIES})"
                ));
            }
        }
    }
    anyhow::bail!(
        "the matcher did not answer the MatchBatch of {label} within {timeout:?}, {MATCH_TRIES} times: it died or lost contact (is `ridematch node matcher` running?)"
    )
}

/// What one answer of the matcher means for a batch in parts.
enum Judged {
    Take(rm::MatchBatchResponse),
    /// The matcher lost the earlier parts: send the whole batch again.
    Resend,
    /// Refused (logged and counted): the batch matches nobody.
    Refused,
}

fn judge(
    r: rm::MatchBatchResponse,
    refused: &dyn Fn(&rm::MatchBatchResponse, &mut Counters),
    counters: &mut Counters,
) -> Judged {
    match (r.ok, r.resend) {
        (true, _) => Judged::Take(r),
        (false, true) => Judged::Resend,
        (false, false) => {
            refused(&r, counters);
            Judged::Refused
        }
    }
}

/// One `MatchBatch` of `request`, in parts when the pool or its answer exceeds one sample
/// ([`crate::protocol::parts`]). `None`: the matcher refused the batch (logged and counted; it matches
/// nobody). A matcher that lost the earlier parts (restarted) gets the whole batch once more.
pub async fn call_match_batch(
    client: &MatchBatchClient,
    request: rm::MatchBatchRequest,
    label: &str,
    call: &MatchCall,
    log: &NodeLog,
    counters: &mut Counters,
) -> Result<Option<rm::MatchBatchResponse>> {
    use crate::protocol::parts;
    let refused = |r: &rm::MatchBatchResponse, counters: &mut Counters| {
        log.warn(&format!(
            "matcher refused the batch of {label}: {}",
            r.error
        ));
        counters.handled("matcher_errors");
    };
    for _ in 0..2 {
        let batch = crate::protocol::wire::new_nonce();
        let calls = parts::pool_parts(request.clone(), batch, call.sample_budget)
            .map_err(|r| anyhow::anyhow!("cannot send the pool of {label}: {r}"))?;
        let mut answer = Vec::new();
        let mut resend = false;
        for c in &calls {
            match judge(
                call_with_retry(client, c, label, call.timeout, log, counters).await?,
                &refused,
                counters,
            ) {
                Judged::Take(r) => answer = vec![r],
                Judged::Resend => {
                    resend = true;
                    break;
                }
                Judged::Refused => return Ok(None),
            }
        }
        let parts_due = answer.first().map_or(0, |a| a.parts);
        if !resend && !(1..=parts::MAX_PARTS).contains(&parts_due) {
            anyhow::bail!(
                "the matcher answered the last part of the batch of {label} with {parts_due} answer parts (1 to {} expected)",
                parts::MAX_PARTS
            );
        }
        for k in 1..if resend { 0 } else { parts_due } {
            let r = call_with_retry(
                client,
                &parts::answer_request(batch, k),
                label,
                call.timeout,
                log,
                counters,
            )
            .await?;
            match judge(r, &refused, counters) {
                Judged::Take(r) => answer.push(r),
                Judged::Resend => {
                    resend = true;
                    break;
                }
                Judged::Refused => return Ok(None),
            }
        }
        if resend {
            counters.handled("matcher_resends");
            log.warn(&format!(
                "the matcher lost the earlier parts of the batch of {label} (restarted?): sending it again"
            ));
            continue;
        }
        if calls.len() > 1 || parts_due > 1 {
            counters.handled("batches_in_parts");
        }
        return parts::join_answer(answer.into_iter())
            .map(Some)
            .map_err(|r| anyhow::anyhow!("the matcher's answer to {label}: {r}"));
    }
    anyhow::bail!("the matcher lost the parts of the batch of {label} twice")
}

/// Starts the node's spinner (discovery, parameter services) on a background thread.
pub fn spin(node: &mut Node) -> Result<()> {
    let spinner = node.spinner().context("cannot start the node spinner")?;
    std::thread::Builder::new()
        .name("ros-spinner".into())
        .spawn(move || {
            let _ = smol::block_on(spinner.spin());
        })
        .context("cannot spawn the spinner thread")?;
    Ok(())
}

/// A node's log: each line goes to stderr and to `/rosout` (where `ros2 topic echo /rosout` and
/// rqt_console see it).
pub struct NodeLog {
    pub name: &'static str,
    rosout: ros2_client::NodeLoggingHandle,
}

impl NodeLog {
    pub fn new(name: &'static str, node: &Node) -> Self {
        NodeLog {
            name,
            rosout: node.logging_handle(),
        }
    }

    fn log(&self, level: ros2_client::log::LogLevel, msg: &str) {
        use ros2_client::rosout::RosoutRaw;
        eprintln!("[{}] {msg}", self.name);
        self.rosout.rosout_raw(
            ros2_client::builtin_interfaces::Time::now(),
            level,
            self.name,
            msg,
            file!(),
            "",
            line!(),
        );
    }

    pub fn info(&self, msg: &str) {
        self.log(ros2_client::log::LogLevel::Info, msg);
    }

    pub fn warn(&self, msg: &str) {
        self.log(ros2_client::log::LogLevel::Warn, msg);
    }

    /// Logs what a state machine ([`crate::machine`]) wrote.
    pub fn lines(&self, lines: Vec<crate::machine::LogLine>) {
        for l in lines {
            match l.level {
                crate::machine::Level::Info => self.info(&l.text),
                crate::machine::Level::Warn => self.warn(&l.text),
            }
        }
    }
}

/// Logs a rejected input (stderr and `/rosout`) and counts it.
pub fn reject(counters: &mut Counters, log: &NodeLog, what: &str, r: Reject) {
    log.warn(&format!("rejected {what}: {r}"));
    counters.reject(&r);
}

/// This process's peak resident memory (VmHWM), MB; `None` where `/proc` has no such line.
/// Every node reports it at exit, so memory under load is visible without external tools.
pub fn peak_rss_mb() -> Option<f64> {
    proc_status_mb("VmHWM:")
}

/// Gives the C allocator's free pages back to the system; long-running nodes call it after each
/// episode. Without it, glibc keeps what an episode freed in per-thread arenas (the DDS threads
/// allocate too), and a node's resident memory creeps up episode after episode although nothing
/// leaks.
pub fn return_free_memory() {
    #[cfg(target_env = "gnu")]
    // SAFETY: malloc_trim only walks the allocator's own free lists.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// What RustDDS and ros2-client log about themselves (through the `log` crate) goes to stderr when
/// `RUST_LOG` asks for it, e.g. `RUST_LOG=rustdds=warn` or
/// `RUST_LOG=rustdds::rtps::dp_event_loop=error,rustdds::discovery::discovery=error` (a DDS
/// event loop that stops on an error says so there and nowhere else). Off by default: the nodes'
/// own lines say what a user needs.
fn show_dds_log() {
    // Several participants in one process (tests, bench) share the logger: the first installs it.
    let _ = env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("off"))
        .format_timestamp_millis()
        .try_init();
}

/// Caps the C allocator's arenas at two before the DDS threads start, so freed memory is reused
/// instead of spread over one arena per thread (see [`return_free_memory`]).
fn limit_allocator_arenas() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt sets a tuning parameter; called before this process's DDS threads exist.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

/// This process's resident memory now (VmRSS), MB: the long-running nodes report it after each
/// episode, so a leak shows as growth from one episode to the next.
pub fn rss_mb() -> Option<f64> {
    proc_status_mb("VmRSS:")
}

/// Memory the C allocator has handed out and not had back (`mallinfo2`: in-use bytes of every
/// arena plus mmapped blocks), MB. Unlike [`rss_mb`] it excludes free memory the allocator keeps:
/// growth here is memory something still holds, growth of RSS alone is fragmentation.
pub fn heap_in_use_mb() -> Option<f64> {
    #[cfg(target_env = "gnu")]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics.
        let info = unsafe { libc::mallinfo2() };
        Some((info.uordblks + info.hblkhd) as f64 / (1024.0 * 1024.0))
    }
    #[cfg(not(target_env = "gnu"))]
    None
}

fn proc_status_mb(key: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix(key))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

/// "No timeout" for [`after`].
pub const FOREVER: Duration = Duration::from_secs(100 * 365 * 86_400);

/// A timer future for `select!`.
pub async fn after(d: Duration) {
    smol::Timer::after(d).await;
}

#[cfg(test)]
mod healing_tests {
    use super::*;

    fn lost() -> anyhow::Error {
        ParticipantLost {
            why: LostBecause::ThreadsEnded(vec!["RustDDS discove".into()]),
        }
        .into()
    }

    /// A lost participant is replaced and the shell runs again, told how many it replaced;
    /// another error, or success, ends the healing.
    #[test]
    fn a_lost_participant_is_replaced_and_other_ends_are_returned() {
        let mut seen = Vec::new();
        let out = healing("test", |restarts| {
            seen.push(restarts);
            if restarts < 2 {
                Err(lost())
            } else {
                Ok(restarts)
            }
        });
        assert_eq!(out.unwrap(), 2);
        assert_eq!(seen, [0, 1, 2]);
        let other = healing("test", |_| -> Result<()> { anyhow::bail!("no matcher") });
        assert_eq!(other.unwrap_err().to_string(), "no matcher");
    }

    /// A participant lost again and again (each soon after the last) ends the node with the
    /// reason, after MAX_HEALS replacements.
    #[test]
    fn participants_lost_in_a_row_end_the_node_after_max_heals() {
        let mut runs = 0;
        let out = healing("test", |_| -> Result<()> {
            runs += 1;
            Err(lost())
        });
        let e = out.unwrap_err();
        assert_eq!(runs, MAX_HEALS + 1);
        assert!(format!("{e:#}").contains("giving up"), "{e:#}");
        assert!(e.downcast_ref::<ParticipantLost>().is_some());
    }
}
