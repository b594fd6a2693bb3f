//! Between the world's types and the ROS 2 messages, both ways, with the validation every message
//! from the network gets: a node never trusts a sample it did not produce.
//!
//! Each rejection has a [`Reject`] reason whose [`Reject::counter`] name is what the nodes count
//! and publish on `/ridematch/counters`.

use crate::data::RoadGraph;
use crate::matching::{Mode, Sequence};
use crate::protocol::msgs::{ridematch_msgs as rm, stamp, tick_of};
use crate::sim::city::{NodeId, RoadNetwork};
use crate::sim::demand::RequestSpec;
use crate::sim::world;
use std::collections::{BTreeMap, HashMap};
use thiserror::Error;

/// Coordinates may differ from their road node's by at most this (they are informational; the
/// node id is what routes).
pub const MAX_COORDINATE_OFFSET_M: f64 = 250.0;

/// A received sample with its sender, or why it was refused: what every node's machine takes in.
pub type Received<T> = Result<(T, Participant), Reject>;

/// Why a message from the network was refused.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum Reject {
    #[error("undecodable sample: {0}")]
    Undecodable(String),
    #[error("over its bound: {0}")]
    OverBound(String),
    #[error("stamp {sec}.{nanosec:09} is not a whole non-negative second")]
    BadStamp { sec: i32, nanosec: u32 },
    #[error("road node {0} is not in the network")]
    UnknownNode(u32),
    #[error("zone {given} does not contain road node {node} (its zone is {actual})")]
    ZoneMismatch { node: u32, given: u16, actual: u16 },
    #[error("coordinates ({lat}, {lon}) are not finite or are more than {MAX_COORDINATE_OFFSET_M} m from road node {node}")]
    BadCoordinates { node: u32, lat: f64, lon: f64 },
    #[error("id 0 is reserved")]
    ZeroId,
    #[error("{what} {id} is already known")]
    DuplicateId { what: &'static str, id: u64 },
    #[error("{what} {id} is not known")]
    UnknownId { what: &'static str, id: u64 },
    #[error("driver {0} is not idle")]
    DriverNotIdle(u64),
    #[error("message for tick {got} arrived while at tick {now} (time went backwards)")]
    TimeBackwards { got: u32, now: u32 },
    #[error("message for tick {got} arrived while at tick {now} (no tick is skipped and none comes early)")]
    FutureTick { got: u32, now: u32 },
    #[error("{what} from a DDS participant that is not {owner} of this episode")]
    ForeignParticipant {
        what: &'static str,
        owner: &'static str,
    },
    #[error("parts: {0}")]
    BadParts(String),
    #[error("batch {batch:#x}: part {part} arrived without the parts before it (the matcher restarted or dropped the batch): send the whole batch again")]
    MissingParts { batch: u64, part: u32 },
    #[error("{0}")]
    BadField(String),
}

/// Longest run id accepted (it names a bag directory).
pub const MAX_RUN_ID_LEN: usize = 64;

/// A run id names the bag directory `<bags>/<run_id>/`, so it must be a plain file name: 1–64
/// characters of `A–Z a–z 0–9 . _ -`, not starting with a dot (no `..`, no `/`, no hidden files).
pub fn check_run_id(id: &str) -> Result<(), Reject> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
    if id.is_empty() || id.len() > MAX_RUN_ID_LEN || id.starts_with('.') || !id.chars().all(ok_char)
    {
        return Err(Reject::BadField(format!(
            "run id {:?} is not a safe file name (1–{MAX_RUN_ID_LEN} of A–Z a–z 0–9 . _ -, not starting with a dot)",
            id.chars().take(80).collect::<String>()
        )));
    }
    Ok(())
}

/// A DDS participant: the 12-byte GUID prefix that every reader and writer of one participant
/// shares, i.e. which process a sample came from. An episode is locked to participants (see
/// [`Owners`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize)]
pub struct Participant(pub [u8; 12]);

impl std::fmt::Display for Participant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

/// Who owns an episode, as a consumer (match_maker, matcher, recorder) learns it: the world is
/// the participant whose `Episode` came first; the match_maker and recorder are the participants
/// whose `Progress` JOINED that episode (by its nonce) first. Samples from anybody else are
/// refused ([`Reject::ForeignParticipant`]) and never obeyed: a second world on the domain, a
/// stray or forged `done` tick, pre-published decisions.
///
/// It does not authenticate anybody (a participant that reads the nonce can join first; DDS
/// Security is what stops that): it keeps one episode's messages apart from everything else on
/// the domain.
///
/// The world may move to a new participant mid-episode (a handover, [`EpisodeNews::HandedOver`]):
/// only a participant that knows the world's secret key can, since an `Episode` carries the lock
/// of the next handover and a handover reveals the key ([`handover_lock`]); a stranger that read
/// the nonce, or copied an older handover, is refused.
#[derive(Debug, Clone, Default)]
pub struct Owners {
    world: Option<(Participant, u64)>,
    /// The lock the world's next handover must open.
    world_lock: u64,
    /// Handovers taken so far.
    handovers: u32,
    match_maker: Option<Participant>,
    recorder: Option<Participant>,
}

/// Whether a sample's sender is the owner a topic needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ownership {
    /// The owner: take it.
    Owner,
    /// Nobody holds that role yet: keep it until somebody does, or refuse it.
    Unknown,
    /// Somebody else holds the role.
    Foreign,
}

impl Owners {
    /// The world's own view of its episode: it is the world, others join.
    pub fn of_world(nonce: u64) -> Self {
        Owners {
            world: Some((Participant::default(), nonce)),
            ..Owners::default()
        }
    }

    /// An `Episode` from `from`: the first (the episode is now this one), the same episode again
    /// (a transient-local copy), its world's handover to `from`; an error for any other episode
    /// or a handover whose key does not open the lock.
    pub fn episode(&mut self, from: Participant, e: &rm::Episode) -> Result<EpisodeNews, Reject> {
        match self.world {
            None => {
                self.world = Some((from, e.nonce));
                self.world_lock = e.handover_lock;
                self.handovers = e.handover;
                Ok(EpisodeNews::First)
            }
            Some(w) if w == (from, e.nonce) => Ok(EpisodeNews::Again),
            Some((_, nonce))
                if nonce == e.nonce
                    && e.handover > self.handovers
                    && e.handover_key != 0
                    && handover_lock(e.handover_key) == self.world_lock =>
            {
                self.world = Some((from, nonce));
                self.world_lock = e.handover_lock;
                self.handovers = e.handover;
                Ok(EpisodeNews::HandedOver)
            }
            Some((_, nonce)) if nonce == e.nonce && e.handover > 0 => Err(Reject::BadField(format!(
                "handover {} of episode {nonce:#018x} from participant {from}: its key does not open the world's lock",
                e.handover
            ))),
            Some(_) => Err(Reject::ForeignParticipant {
                what: "episode",
                owner: "the world",
            }),
        }
    }

    /// How many handovers of the world were taken.
    pub fn handovers(&self) -> u32 {
        self.handovers
    }

    /// The nonce of the episode, once there is one.
    pub fn nonce(&self) -> Option<u64> {
        self.world.map(|w| w.1)
    }

    /// Whether a match_maker joined.
    pub fn has_match_maker(&self) -> bool {
        self.match_maker.is_some()
    }

    /// Makes `from` the match_maker (a new one taking over a running episode from one that went
    /// silent, as the world decided).
    pub fn take_over_match_maker(&mut self, from: Participant) {
        self.match_maker = Some(from);
    }

    /// A new recorder takes the role over (the world saw the old one go silent).
    pub fn take_over_recorder(&mut self, from: Participant) {
        self.recorder = Some(from);
    }

    /// The recorder's participant, once one joined.
    pub fn recorder_participant(&self) -> Option<Participant> {
        self.recorder
    }

    /// The match_maker's participant, once one joined.
    pub fn match_maker_participant(&self) -> Option<Participant> {
        self.match_maker
    }

    /// Whether a recorder joined.
    pub fn has_recorder(&self) -> bool {
        self.recorder.is_some()
    }

    /// `Ok` when `from` is the world, else [`Reject::ForeignParticipant`] for `what`.
    pub fn require_world(&self, from: Participant, what: &'static str) -> Result<(), Reject> {
        Self::require(self.world(from), what, "the world")
    }

    /// `Ok` when `from` is the match_maker that joined, else [`Reject::ForeignParticipant`].
    pub fn require_match_maker(&self, from: Participant, what: &'static str) -> Result<(), Reject> {
        Self::require(self.match_maker(from), what, "the match_maker")
    }

    fn require(o: Ownership, what: &'static str, owner: &'static str) -> Result<(), Reject> {
        match o {
            Ownership::Owner => Ok(()),
            _ => Err(Reject::ForeignParticipant { what, owner }),
        }
    }

    /// Whether `from` is the world.
    pub fn world(&self, from: Participant) -> Ownership {
        Self::is(self.world.map(|w| w.0), from)
    }

    /// Whether `from` is the match_maker that joined.
    pub fn match_maker(&self, from: Participant) -> Ownership {
        Self::is(self.match_maker, from)
    }

    /// Whether `from` is the recorder that joined.
    pub fn recorder(&self, from: Participant) -> Ownership {
        Self::is(self.recorder, from)
    }

    fn is(owner: Option<Participant>, from: Participant) -> Ownership {
        match owner {
            None => Ownership::Unknown,
            Some(o) if o == from => Ownership::Owner,
            Some(_) => Ownership::Foreign,
        }
    }

    /// A `Progress` from `from`: checked against the episode and the role's owner; a JOINED
    /// makes its sender the owner of the role when nobody is. `Ok(true)` when it joined now.
    pub fn progress(&mut self, from: Participant, p: &rm::Progress) -> Result<bool, Reject> {
        let foreign = |owner| Reject::ForeignParticipant {
            what: "progress",
            owner,
        };
        if self.nonce() != Some(p.episode) {
            return Err(Reject::BadField(format!(
                "progress of episode {:#018x}, not of this one",
                p.episode
            )));
        }
        let (slot, owner) = match p.role {
            rm::Progress::ROLE_MATCH_MAKER => (&mut self.match_maker, "the match_maker"),
            rm::Progress::ROLE_RECORDER => (&mut self.recorder, "the recorder"),
            r => {
                return Err(Reject::BadField(format!(
                    "progress role {r} is not MATCH_MAKER or RECORDER"
                )))
            }
        };
        if p.kind > rm::Progress::DONE && p.kind != rm::Progress::RESUMED {
            return Err(Reject::BadField(format!(
                "progress kind {} is not JOINED, HOLDS, DONE or RESUMED",
                p.kind
            )));
        }
        match *slot {
            Some(o) if o == from => Ok(false),
            Some(_) => Err(foreign(owner)),
            None if p.kind == rm::Progress::JOINED => {
                *slot = Some(from);
                Ok(true)
            }
            None => Err(foreign(owner)),
        }
    }
}

/// What an `Episode` sample is to a consumer that may already hold one ([`Owners::episode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeNews {
    /// The first: the episode is now this one.
    First,
    /// The same episode from the same world again (a transient-local copy).
    Again,
    /// The episode's world moved to the sender's participant (its key opened the lock).
    HandedOver,
}

/// The lock that a world's handover key opens: the first 8 bytes (little-endian) of SHA-256 over
/// a fixed label and the key. Knowing a lock does not tell the key, so only the world that drew
/// the key can hand its episode over.
pub fn handover_lock(key: u64) -> u64 {
    use sha2::Digest as _;
    let mut h = sha2::Sha256::new();
    h.update(b"ridematch handover");
    h.update(key.to_le_bytes());
    let d = h.finalize();
    u64::from_le_bytes(d[..8].try_into().expect("SHA-256 has 32 bytes"))
}

/// A fresh handover key: random, never 0 (0 is "no handover"), drawn like a nonce.
pub fn new_handover_key() -> u64 {
    new_nonce()
}

/// How many of the requests, driver states and events a handed-over world sends again (its
/// `Episode`'s `replay_*_from` on) a consumer that holds `held` of them already has: the ones to
/// skip. An error when the world's replay starts after what the consumer holds (samples lost).
pub fn replay_skip(e: &rm::Episode, held: (u64, u64, u64)) -> Result<(u64, u64, u64), String> {
    let from = (
        e.replay_requests_from,
        e.replay_driver_states_from,
        e.replay_events_from,
    );
    match (
        held.0.checked_sub(from.0),
        held.1.checked_sub(from.1),
        held.2.checked_sub(from.2),
    ) {
        (Some(r), Some(d), Some(v)) => Ok((r, d, v)),
        _ => Err(format!(
            "the world's handover {} sends again from (requests, driver states, events) {from:?}, but {held:?} are held",
            e.handover
        )),
    }
}

/// A fresh episode nonce: random, never 0 (0 is "no episode" in a `Progress`).
pub fn new_nonce() -> u64 {
    rand::random::<u64>().max(1)
}

impl Reject {
    /// Counter name of the reason.
    pub fn counter(&self) -> &'static str {
        match self {
            Reject::Undecodable(_) => "undecodable",
            Reject::OverBound(_) => "over_bound",
            Reject::BadStamp { .. } => "bad_stamp",
            Reject::UnknownNode(_) => "unknown_node",
            Reject::ZoneMismatch { .. } => "zone_mismatch",
            Reject::BadCoordinates { .. } => "bad_coordinates",
            Reject::ZeroId => "zero_id",
            Reject::DuplicateId { .. } => "duplicate_id",
            Reject::UnknownId { .. } => "unknown_id",
            Reject::DriverNotIdle(_) => "driver_not_idle",
            Reject::TimeBackwards { .. } => "time_backwards",
            Reject::FutureTick { .. } => "future_tick",
            Reject::ForeignParticipant { .. } => "foreign_participant",
            Reject::BadParts(_) => "bad_parts",
            Reject::MissingParts { .. } => "missing_parts",
            Reject::BadField(_) => "bad_field",
        }
    }
}

/// Rejections by reason plus messages handled, as a node exposes them.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Counters {
    pub rejected: BTreeMap<&'static str, u64>,
    pub handled: BTreeMap<&'static str, u64>,
}

impl Counters {
    pub fn reject(&mut self, r: &Reject) {
        *self.rejected.entry(r.counter()).or_default() += 1;
    }
    pub fn handled(&mut self, what: &'static str) {
        *self.handled.entry(what).or_default() += 1;
    }
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
    /// As a `NodeCounters` message: `rejected.<reason>` and `handled.<what>` entries.
    pub fn to_msg(&self, node: &str, tick: u32) -> rm::NodeCounters {
        let mut names = Vec::new();
        let mut counts = Vec::new();
        for (k, v) in &self.rejected {
            names.push(format!("rejected.{k}"));
            counts.push(*v);
        }
        for (k, v) in &self.handled {
            names.push(format!("handled.{k}"));
            counts.push(*v);
        }
        rm::NodeCounters {
            stamp: stamp(tick),
            node: node.into(),
            names,
            counts,
        }
    }
}

pub fn tick_of_stamp(s: &crate::protocol::msgs::builtin_interfaces::Time) -> Result<u32, Reject> {
    tick_of(s).ok_or(Reject::BadStamp {
        sec: s.sec,
        nanosec: s.nanosec,
    })
}

/// What validation needs to know about road nodes (the full [`RoadNetwork`] or just the node list
/// of any [`RoadGraph`], which spares a node the distance table).
pub trait NodeLookup {
    fn node_count(&self) -> usize;
    fn zone_of(&self, node: NodeId) -> u16;
    /// (lon, lat)
    fn lon_lat(&self, node: NodeId) -> (f64, f64);
}

impl NodeLookup for RoadNetwork {
    fn node_count(&self) -> usize {
        RoadNetwork::node_count(self)
    }
    fn zone_of(&self, node: NodeId) -> u16 {
        RoadNetwork::zone_of(self, node)
    }
    fn lon_lat(&self, node: NodeId) -> (f64, f64) {
        RoadNetwork::lon_lat(self, node)
    }
}

impl<G: RoadGraph> NodeLookup for G {
    fn node_count(&self) -> usize {
        self.nodes().len()
    }
    fn zone_of(&self, node: NodeId) -> u16 {
        self.nodes()[node as usize].zone
    }
    fn lon_lat(&self, node: NodeId) -> (f64, f64) {
        let n = &self.nodes()[node as usize];
        (n.lon, n.lat)
    }
}

fn check_node(
    net: &dyn NodeLookup,
    node: u32,
    zone: u16,
    lat: f64,
    lon: f64,
) -> Result<NodeId, Reject> {
    if node as usize >= net.node_count() {
        return Err(Reject::UnknownNode(node));
    }
    let actual = net.zone_of(node);
    if actual != zone {
        return Err(Reject::ZoneMismatch {
            node,
            given: zone,
            actual,
        });
    }
    let (nlon, nlat) = net.lon_lat(node);
    let ok = lat.is_finite()
        && lon.is_finite()
        && crate::sim::city::haversine_m(lon, lat, nlon, nlat) <= MAX_COORDINATE_OFFSET_M;
    if !ok {
        return Err(Reject::BadCoordinates { node, lat, lon });
    }
    Ok(node)
}

/// The message of a generated request.
pub fn request_msg(net: &RoadNetwork, r: &RequestSpec) -> rm::RideRequest {
    let (olon, olat) = net.lon_lat(r.origin);
    let (dlon, dlat) = net.lon_lat(r.destination);
    rm::RideRequest {
        stamp: stamp(r.t),
        id: r.id,
        origin_node: r.origin,
        destination_node: r.destination,
        origin_zone: net.zone_of(r.origin),
        destination_zone: net.zone_of(r.destination),
        origin_lat: olat,
        origin_lon: olon,
        destination_lat: dlat,
        destination_lon: dlon,
    }
}

/// A request from the network, validated against the road network.
pub fn parse_request(net: &dyn NodeLookup, m: &rm::RideRequest) -> Result<RequestSpec, Reject> {
    let t = tick_of_stamp(&m.stamp)?;
    if m.id == 0 {
        return Err(Reject::ZeroId);
    }
    let origin = check_node(
        net,
        m.origin_node,
        m.origin_zone,
        m.origin_lat,
        m.origin_lon,
    )?;
    let destination = check_node(
        net,
        m.destination_node,
        m.destination_zone,
        m.destination_lat,
        m.destination_lon,
    )?;
    Ok(RequestSpec {
        id: m.id,
        t,
        origin,
        destination,
    })
}

/// A driver state change.
pub fn driver_msg(net: &RoadNetwork, t: u32, id: u64, status: u8, node: NodeId) -> rm::DriverState {
    let (lon, lat) = net.lon_lat(node);
    rm::DriverState {
        stamp: stamp(t),
        id,
        status,
        node,
        zone: net.zone_of(node),
        lat,
        lon,
    }
}

/// A driver state from the network: (tick, id, status, node).
pub fn parse_driver(
    net: &dyn NodeLookup,
    m: &rm::DriverState,
) -> Result<(u32, u64, u8, NodeId), Reject> {
    let t = tick_of_stamp(&m.stamp)?;
    if m.id == 0 {
        return Err(Reject::ZeroId);
    }
    if m.status > rm::DriverState::OFFLINE {
        return Err(Reject::BadField(format!(
            "driver status {} is not IDLE, EN_ROUTE, ON_TRIP or OFFLINE",
            m.status
        )));
    }
    let node = check_node(net, m.node, m.zone, m.lat, m.lon)?;
    Ok((t, m.id, m.status, node))
}

pub fn sequence_code(s: Option<Sequence>) -> u8 {
    match s {
        None => rm::Assignment::SINGLE,
        Some(Sequence::FirstDroppedFirst) => rm::Assignment::FIRST_DROPPED_FIRST,
        Some(Sequence::SecondDroppedFirst) => rm::Assignment::SECOND_DROPPED_FIRST,
    }
}

/// An assignment from the network, shape-checked for the mode (the world checks it against its
/// pools when applying it).
pub fn parse_assignment(mode: Mode, m: &rm::Assignment) -> Result<world::Assignment, Reject> {
    let max = match mode {
        Mode::Hailing => 1,
        Mode::Pooling => 2,
    };
    if m.requests.is_empty() || m.requests.len() > max {
        return Err(Reject::BadField(format!(
            "assignment of driver {} has {} requests ({} mode allows 1..={max})",
            m.driver,
            m.requests.len(),
            mode.as_str()
        )));
    }
    let sequence = match (m.requests.len(), m.sequence) {
        (1, rm::Assignment::SINGLE) => None,
        (2, rm::Assignment::FIRST_DROPPED_FIRST) => Some(Sequence::FirstDroppedFirst),
        (2, rm::Assignment::SECOND_DROPPED_FIRST) => Some(Sequence::SecondDroppedFirst),
        (n, s) => {
            return Err(Reject::BadField(format!(
                "sequence code {s} does not fit an assignment of {n} request(s)"
            )))
        }
    };
    if m.requests.len() == 2 && m.requests[0] == m.requests[1] {
        return Err(Reject::DuplicateId {
            what: "request",
            id: m.requests[0],
        });
    }
    Ok(world::Assignment {
        driver: m.driver,
        requests: m.requests.clone(),
        sequence,
    })
}

/// The message of an event the world produced (`Requested` and `DriverIdle`/`DriverLeft` travel as
/// `RideRequest` / `DriverState` instead and give `None`). `planned` = (pickup s, detour s) of a
/// match.
pub fn event_msg(e: &world::Event) -> Option<rm::RideEvent> {
    let mut planned = (0.0, 0.0);
    let (t, kind, request, driver) = match *e {
        world::Event::Matched {
            t,
            request,
            driver,
            pickup_s,
            detour_s,
        } => {
            planned = (pickup_s, detour_s);
            (t, rm::RideEvent::MATCHED, request, driver)
        }
        world::Event::PickedUp { t, request, driver } => {
            (t, rm::RideEvent::PICKED_UP, request, driver)
        }
        world::Event::DroppedOff { t, request, driver } => {
            (t, rm::RideEvent::DROPPED_OFF, request, driver)
        }
        world::Event::Cancelled { t, request } => (t, rm::RideEvent::CANCELLED, request, 0),
        _ => return None,
    };
    let (pickup_s, detour_s) = planned;
    Some(rm::RideEvent {
        stamp: stamp(t),
        kind,
        request,
        driver,
        pickup_s,
        detour_s,
    })
}

/// A role's name, as logs say it.
pub fn role_name(role: u8) -> &'static str {
    match role {
        rm::Progress::ROLE_WORLD => "world",
        rm::Progress::ROLE_MATCH_MAKER => "match_maker",
        rm::Progress::ROLE_MATCHER => "matcher",
        rm::Progress::ROLE_RECORDER => "recorder",
        _ => "unknown role",
    }
}

/// Most peers a [`Liveness`] tracks (a flood of forged heartbeats cannot grow it beyond this).
pub const MAX_PEERS: usize = 64;

/// A change in a peer's liveliness.
#[derive(Debug, Clone, PartialEq)]
pub enum Liveliness {
    /// No heartbeat for the lease: it died or lost contact.
    Silent {
        participant: Participant,
        role: u8,
        node: String,
        for_: std::time::Duration,
    },
    /// Beating again after it was silent.
    Back {
        participant: Participant,
        role: u8,
        node: String,
    },
}

impl std::fmt::Display for Liveliness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Liveliness::Silent {
                participant,
                role,
                node,
                for_,
            } => write!(
                f,
                "no heartbeat from the {} {node} (participant {participant}) for {:.1} s: it died or lost contact",
                role_name(*role),
                for_.as_secs_f64()
            ),
            Liveliness::Back {
                participant,
                role,
                node,
            } => write!(
                f,
                "the {} {node} (participant {participant}) is beating again",
                role_name(*role)
            ),
        }
    }
}

/// The heartbeats of the peers one node watches: each peer seen is reported once when it has
/// been silent for the lease, and once when it beats again.
pub struct Liveness {
    lease: std::time::Duration,
    peers: HashMap<Participant, (u8, String, std::time::Instant, bool)>,
}

impl Liveness {
    pub fn new(lease: std::time::Duration) -> Self {
        Liveness {
            lease,
            peers: HashMap::new(),
        }
    }

    /// A heartbeat of `role` from `from` at `now`; `Back` when that peer had been reported silent.
    pub fn beat(
        &mut self,
        from: Participant,
        role: u8,
        node: &str,
        now: std::time::Instant,
    ) -> Option<Liveliness> {
        if !self.peers.contains_key(&from) && self.peers.len() >= MAX_PEERS {
            return None;
        }
        let node: String = node.chars().take(256).collect();
        let was_silent = self.peers.get(&from).is_some_and(|p| p.3);
        self.peers.insert(from, (role, node.clone(), now, false));
        was_silent.then_some(Liveliness::Back {
            participant: from,
            role,
            node,
        })
    }

    /// Peers silent for the lease at `now` that were not reported yet.
    pub fn check(&mut self, now: std::time::Instant) -> Vec<Liveliness> {
        let mut out = Vec::new();
        for (p, (role, node, last, silent)) in self.peers.iter_mut() {
            let quiet = now.saturating_duration_since(*last);
            if !*silent && quiet >= self.lease {
                *silent = true;
                out.push(Liveliness::Silent {
                    participant: *p,
                    role: *role,
                    node: node.clone(),
                    for_: quiet,
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod liveness_tests {
    use super::*;
    use std::time::{Duration, Instant};

    #[test]
    fn a_peer_is_reported_once_when_silent_for_the_lease_and_once_when_back() {
        let mut live = Liveness::new(Duration::from_millis(1500));
        let t0 = Instant::now();
        let p = Participant([1; 12]);
        assert_eq!(
            live.beat(p, rm::Progress::ROLE_MATCHER, "/matcher", t0),
            None
        );
        assert!(live.check(t0 + Duration::from_millis(1400)).is_empty());
        let silent = live.check(t0 + Duration::from_millis(1600));
        assert_eq!(silent.len(), 1);
        assert!(silent[0]
            .to_string()
            .contains("no heartbeat from the matcher /matcher"));
        assert!(
            live.check(t0 + Duration::from_secs(5)).is_empty(),
            "reported once"
        );
        let back = live.beat(
            p,
            rm::Progress::ROLE_MATCHER,
            "/matcher",
            t0 + Duration::from_secs(6),
        );
        assert!(matches!(back, Some(Liveliness::Back { .. })));
        // Beating on time: never silent.
        let q = Participant([2; 12]);
        for i in 0..10 {
            live.beat(
                q,
                rm::Progress::ROLE_WORLD,
                "/w",
                t0 + Duration::from_millis(500 * i),
            );
            assert!(live
                .check(t0 + Duration::from_millis(500 * i + 100))
                .iter()
                .all(
                    |c| !matches!(c, Liveliness::Silent { participant, .. } if *participant == q)
                ));
        }
        // A flood of participants is bounded.
        for i in 0..1_000u32 {
            let mut id = [0u8; 12];
            id[..4].copy_from_slice(&i.to_le_bytes());
            id[11] = 9;
            live.beat(Participant(id), 0, "x", t0);
        }
        assert_eq!(live.peers.len(), MAX_PEERS);
    }
}
