//! Notices when a participant's DDS threads end.
//!
//! RustDDS gives no handle on its threads: a participant's event loop and discovery stop on an
//! error they only log, and the participant then neither sends nor hears anything while every
//! call on it still succeeds. So the threads are watched from outside: the ones a participant's
//! `build` starts are found by name in `/proc/self/task` (RustDDS names them "RustDDS
//! Participant … event loop" and "RustDDS discovery thread"), and [`DdsThreads::ended`] says
//! which of them no longer exist.
//!
//! [`Unheard`] notices the other way a participant can be lost: a peer that discovered it but
//! lost part of its discovery data for good, so never matches some of its endpoints.

use crate::protocol::wire::Participant;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// What every thread RustDDS starts is called (`comm`, cut to 15 bytes by the kernel).
const DDS_THREAD_PREFIX: &str = "RustDDS";

/// The DDS threads of one participant: thread id → name.
#[derive(Debug, Clone, Default)]
pub struct DdsThreads {
    threads: BTreeMap<u32, String>,
}

/// Participants are built one at a time, so the threads that appear belong to the one built.
static BUILDING: Mutex<()> = Mutex::new(());

fn dds_threads_now() -> BTreeMap<u32, String> {
    let mut found = BTreeMap::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return found;
    };
    for t in tasks.flatten() {
        let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if let Ok(comm) = std::fs::read_to_string(t.path().join("comm")) {
            let comm = comm.trim_end();
            if comm.starts_with(DDS_THREAD_PREFIX) {
                found.insert(tid, comm.to_string());
            }
        }
    }
    found
}

impl DdsThreads {
    /// Runs `build` (which creates a participant) and returns what it built with the DDS
    /// threads it started.
    pub fn started_by<T, E>(build: impl FnOnce() -> Result<T, E>) -> Result<(T, DdsThreads), E> {
        let _one = BUILDING
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let before = dds_threads_now();
        let built = build()?;
        let threads = dds_threads_now()
            .into_iter()
            .filter(|(tid, _)| !before.contains_key(tid))
            .collect();
        Ok((built, DdsThreads { threads }))
    }

    /// How many threads are watched (none where `/proc` is not there to tell).
    pub fn len(&self) -> usize {
        self.threads.len()
    }

    pub fn is_empty(&self) -> bool {
        self.threads.is_empty()
    }

    /// The watched threads that have ended, by name.
    pub fn ended(&self) -> Vec<String> {
        self.threads
            .iter()
            .filter(|(tid, name)| {
                std::fs::read_to_string(format!("/proc/self/task/{tid}/comm"))
                    .map_or(true, |now| now.trim_end() != name.as_str())
            })
            .map(|(_, name)| name.clone())
            .collect()
    }
}

/// What a node watches its participant by: the DDS threads its build started, the participant
/// itself (a handle; the watch lets it go within a `WATCH_PERIOD` of the node's stop, so a
/// replaced participant does not linger) and its [`DiscoveryInfoReader`].
pub struct Watch {
    pub threads: DdsThreads,
    pub participant: rustdds::DomainParticipant,
    pub discovery_info: DiscoveryInfoReader,
}

/// A `ros_discovery_info` sample, of which only its sender matters here: none of its content is
/// read (so a peer's distribution or a malformed sample makes no difference).
#[derive(serde::Deserialize)]
pub struct AnySample {}

/// This participant's own reader of `ros_discovery_info`, created before anything else on it (so
/// its discovery sample is the first subscription it announces: the one a peer that lost a
/// block of them always lost) with a history deep enough that no peer's sample is lost in a
/// burst (ros2-client's own reader keeps the last sample of all writers together).
pub type DiscoveryInfoReader =
    rustdds::no_key::DataReader<AnySample, rustdds::CDRDeserializerAdapter<AnySample>>;

/// Creates [`DiscoveryInfoReader`] on a new participant: reliable, transient-local (a peer's
/// last sample arrives on matching), 64 deep.
pub fn discovery_info_reader(
    dp: &rustdds::DomainParticipant,
) -> Result<DiscoveryInfoReader, rustdds::dds::CreateError> {
    use rustdds::policy::{Durability, History, Reliability};
    let qos = rustdds::QosPolicyBuilder::new()
        .durability(Durability::TransientLocal)
        .reliability(Reliability::Reliable {
            max_blocking_time: rustdds::Duration::ZERO,
        })
        .history(History::KeepLast { depth: 64 })
        .build();
    let topic = dp.create_topic(
        ROS_DISCOVERY_TOPIC.to_string(),
        "rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_".to_string(),
        &qos,
        rustdds::TopicKind::NoKey,
    )?;
    dp.create_subscriber(&qos)?
        .create_datareader_no_key::<AnySample, rustdds::CDRDeserializerAdapter<AnySample>>(
            &topic,
            Some(qos.clone()),
        )
}

/// The DDS topic on which every ROS 2 participant says which nodes it holds (`rmw_dds_common`'s
/// `ParticipantEntitiesInfo`, transient-local: a late joiner gets the last one).
pub const ROS_DISCOVERY_TOPIC: &str = "ros_discovery_info";

/// How long a discovered ROS 2 participant may go without a `ros_discovery_info` sample reaching
/// this one before this one takes itself as unknown to it. Every peer that matched this
/// participant's reader sends its (transient-local) sample within a second of matching, also
/// under DDS Security and on a loaded machine; 15 s is far beyond that.
pub const UNHEARD_LIMIT: Duration = Duration::from_secs(15);

/// Participants a process replaces, at most, because of one peer that does not hear it: a peer
/// that stays silent after that (stopped, or not a ROS 2 node at all) is logged, not healed.
pub const MAX_HEALS_PER_UNHEARING_PEER: u32 = 2;

/// The remote ROS 2 participants this participant discovered (they have a
/// `ros_discovery_info` writer) and whether their `ros_discovery_info` ever reached it.
///
/// Why it matters: Fast DDS 3.2 can lose a block of a
/// participant's discovery data for good when it arrives out of order (an endpoint created while
/// the peer was catching up on the older ones; the older ones then sit unprocessed in its reader
/// history, acknowledged); the block always holds the context's first endpoints, among them its
/// `ros_discovery_info` reader. Such a peer never sends this participant anything on those
/// endpoints: no `ros_discovery_info`, no service replies, no node name in `ros2 node list`.
/// Only a new participant, discovered afresh, repairs it.
#[derive(Debug, Default)]
pub struct Unheard {
    first_seen: HashMap<Participant, Instant>,
    heard: HashSet<Participant>,
}

impl Unheard {
    /// The remote participants that have a `ros_discovery_info` writer now; ones gone since are
    /// forgotten.
    pub fn present(&mut self, present: &HashSet<Participant>, now: Instant) {
        self.first_seen.retain(|p, _| present.contains(p));
        for p in present {
            self.first_seen.entry(*p).or_insert(now);
        }
    }

    /// A `ros_discovery_info` sample of `from` arrived.
    pub fn heard(&mut self, from: Participant) {
        self.heard.insert(from);
    }

    /// A peer present for longer than `limit` whose `ros_discovery_info` never arrived, with how
    /// long it has been present (the longest first).
    pub fn overdue(&self, now: Instant, limit: Duration) -> Option<(Participant, Duration)> {
        self.first_seen
            .iter()
            .filter(|(p, _)| !self.heard.contains(p))
            .map(|(p, since)| (*p, now.saturating_duration_since(*since)))
            .filter(|(_, silent)| *silent > limit)
            .max_by_key(|(p, silent)| (*silent, p.0))
    }
}

/// How often this process replaced its participant because of each unhearing peer.
static BLAMED: Mutex<BTreeMap<[u8; 12], u32>> = Mutex::new(BTreeMap::new());

/// Counts a heal because `peer` does not hear this participant; false (and nothing counted) once
/// it caused [`MAX_HEALS_PER_UNHEARING_PEER`] of them.
pub fn blame(peer: Participant) -> bool {
    let mut blamed = BLAMED
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let count = blamed.entry(peer.0).or_insert(0);
    if *count >= MAX_HEALS_PER_UNHEARING_PEER {
        return false;
    }
    *count += 1;
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peer(n: u8) -> Participant {
        Participant([n; 12])
    }

    /// A peer is overdue only once it has been present for longer than the limit without a
    /// sample; a sample or its departure ends that.
    #[test]
    fn a_peer_that_never_sends_its_discovery_info_is_overdue_after_the_limit() {
        let t0 = Instant::now();
        let limit = Duration::from_secs(15);
        let mut u = Unheard::default();
        u.present(&HashSet::from([peer(1), peer(2)]), t0);
        assert_eq!(u.overdue(t0 + Duration::from_secs(14), limit), None);
        u.heard(peer(1));
        let late = t0 + Duration::from_secs(16);
        assert_eq!(
            u.overdue(late, limit),
            Some((peer(2), Duration::from_secs(16)))
        );
        // Seen again later, the time still counts from the first sighting.
        u.present(&HashSet::from([peer(1), peer(2)]), late);
        assert_eq!(u.overdue(late, limit).map(|o| o.0), Some(peer(2)));
        // Gone: forgotten; back: counted afresh.
        u.present(&HashSet::from([peer(1)]), late);
        assert_eq!(u.overdue(late, limit), None);
        u.present(&HashSet::from([peer(1), peer(2)]), late);
        assert_eq!(u.overdue(late + Duration::from_secs(10), limit), None);
        u.heard(peer(2));
        assert_eq!(u.overdue(late + Duration::from_secs(60), limit), None);
    }

    /// One peer causes at most MAX_HEALS_PER_UNHEARING_PEER heals; another peer has its own count.
    #[test]
    fn a_peer_is_blamed_for_a_bounded_number_of_heals() {
        let (a, b) = (Participant([0xa1; 12]), Participant([0xb2; 12]));
        for _ in 0..MAX_HEALS_PER_UNHEARING_PEER {
            assert!(blame(a));
        }
        assert!(!blame(a));
        assert!(blame(b));
    }

    /// A thread named like RustDDS's that a build starts is watched, and reported once it ends.
    #[test]
    fn a_thread_started_by_the_build_is_reported_when_it_ends() {
        let (stop, threads) = DdsThreads::started_by(|| {
            let (tx, rx) = std::sync::mpsc::channel::<()>();
            let (ready_tx, ready) = std::sync::mpsc::channel();
            let handle = std::thread::Builder::new()
                .name("RustDDS test loop".into())
                .spawn(move || {
                    ready_tx.send(()).unwrap();
                    let _ = rx.recv();
                })
                .unwrap();
            ready.recv().unwrap();
            Ok::<_, std::io::Error>((tx, handle))
        })
        .unwrap();
        assert_eq!(threads.len(), 1);
        assert!(threads.ended().is_empty());
        drop(stop.0);
        stop.1.join().unwrap();
        assert_eq!(
            threads.ended(),
            vec!["RustDDS test lo".to_string()],
            "the kernel keeps 15 bytes of a name"
        );
    }
}
