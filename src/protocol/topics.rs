//! Every ROS 2 topic and service of ridematch: name, type, QoS, who publishes, who listens.
//! The nodes, the recorder's bag metadata and the table in docs/ROS.md (`ridematch topics`) all read this
//! one table.

use crate::protocol::msgs::{foxglove_msgs, ridematch_msgs as rm, rosgraph_msgs, RosMessage};

/// The QoS a topic is offered with (and requested with: readers use the same).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    /// Transient-local: late joiners get the last `depth` samples.
    pub transient_local: bool,
    /// KeepLast depth on both writer and reader (never KeepAll: RustDDS readers cap KeepAll at 64).
    pub depth: i32,
}

/// Deep enough for a whole default episode on one topic (≈ 5,000 driver-state changes), so even a
/// stalled reader loses nothing; the world also never runs more than [`RECORDER_MAX_LAG_TICKS`]
/// ahead of the recorder.
///
/// The depth is also what every node holds in memory: RustDDS keeps the last `depth` samples of a
/// topic in each writer's history and each reader's cache, taken or not. A topic's memory grows
/// until it holds `depth` samples and then stays flat; topics of a few samples per tick use
/// [`TICK_DEPTH`], so that point comes within a few episodes (at 16,384, the 20 batches of a
/// default episode took 800 episodes to fill it: 0.09 MB more per episode in every node that
/// reads or writes them).
pub const STREAM_DEPTH: i32 = 16_384;
/// For topics of at most a few samples per tick (ticks, clock, batches in parts, snapshots in
/// parts): more than 100 ticks' worth, far beyond the [`RECORDER_MAX_LAG_TICKS`] a reader may lag.
pub const TICK_DEPTH: i32 = 1_024;
/// Of progress reports a late reader gets this many (transient-local): an episode's JOINED and
/// DONE, and the recorder's HOLDS of the last 2,000 ticks.
pub const HISTORY_DEPTH: i32 = 256;
/// How many ticks the world may run ahead of the recorder's last complete tick.
pub const RECORDER_MAX_LAG_TICKS: u32 = 8;

pub const RELIABLE_STREAM: Qos = Qos {
    reliable: true,
    transient_local: false,
    depth: STREAM_DEPTH,
};
/// A stream whose history late readers also get: a node's JOINED reaches every reader of
/// /ridematch/progress, whenever discovery matched it.
pub const RELIABLE_HISTORY: Qos = Qos {
    reliable: true,
    transient_local: true,
    depth: HISTORY_DEPTH,
};
/// A stream of a few samples per tick.
pub const RELIABLE_PER_TICK: Qos = Qos {
    reliable: true,
    transient_local: false,
    depth: TICK_DEPTH,
};
pub const LATCHED: Qos = Qos {
    reliable: true,
    transient_local: true,
    depth: 1,
};

/// The nodes of ridematch, as the table's "published by" / "read by" cells name them.
pub const NODES: [&str; 4] = ["demand_generator", "match_maker", "matcher", "recorder"];

/// Whether `cell` (a table cell such as "match_maker, recorder" or "every node") names `node`.
fn names(cell: &str, node: &str) -> bool {
    cell.contains("every node")
        || cell
            .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .any(|w| w == node)
}

/// One topic of the system.
pub struct Topic {
    pub name: &'static str,
    pub ros_type: fn() -> String,
    /// The ros2msg definition with dependencies (the MCAP schema).
    pub definition: &'static str,
    /// RIHS01 hash of the type (discovery, rosbag2 metadata).
    pub type_hash: &'static str,
    /// Field names of the type, in `.msg` order.
    pub fields: &'static [&'static str],
    pub qos: Qos,
    pub publisher: &'static str,
    pub subscribers: &'static str,
    pub what: &'static str,
}

macro_rules! topic {
    ($const:ident, $name:literal, $ty:ty, $qos:expr, $pubr:literal, $subs:literal, $what:literal) => {
        pub const $const: Topic = Topic {
            name: $name,
            ros_type: <$ty as RosMessage>::ros_type,
            definition: <$ty as RosMessage>::DEFINITION,
            type_hash: <$ty as RosMessage>::TYPE_HASH,
            fields: <$ty as RosMessage>::FIELDS,
            qos: $qos,
            publisher: $pubr,
            subscribers: $subs,
            what: $what,
        };
    };
}

topic!(
    EPISODE,
    "/ride/episode",
    rm::Episode,
    LATCHED,
    "demand_generator",
    "match_maker, matcher, recorder",
    "the episode's nonce, mode, seed, scenario and world rules (latched; published again, with the key of its lock, when the world hands the episode over to a new participant)"
);
topic!(
    REQUESTS,
    "/ride/requests",
    rm::RideRequest,
    RELIABLE_STREAM,
    "demand_generator",
    "match_maker, recorder",
    "new ride requests, in the tick they are made"
);
topic!(
    DRIVER_STATES,
    "/ride/driver_states",
    rm::DriverState,
    RELIABLE_STREAM,
    "demand_generator",
    "match_maker, recorder",
    "driver state changes: IDLE (joins the pool), EN_ROUTE, ON_TRIP, OFFLINE"
);
topic!(EVENTS, "/ride/events", rm::RideEvent, RELIABLE_STREAM, "demand_generator", "match_maker, recorder",
    "passenger lifecycle: MATCHED (with planned pickup and detour), PICKED_UP, DROPPED_OFF, CANCELLED");
topic!(
    TICK,
    "/ride/tick",
    rm::WorldTick,
    RELIABLE_PER_TICK,
    "demand_generator",
    "match_maker, matcher, recorder",
    "end of a tick's world messages, with running totals so readers can check completeness"
);
topic!(
    CLOCK,
    "/clock",
    rosgraph_msgs::Clock,
    RELIABLE_PER_TICK,
    "demand_generator",
    "recorder (and any use_sim_time node)",
    "sim time: seconds since the episode start, one per tick"
);
// Decisions keep a stream's depth although they come once a tick: RustDDS caches a topic once per
// participant, for all its writers, so a stranger's burst of decisions beyond the depth evicts the
// match_maker's before the world or the recorder has taken it. (At 1,024 the flood test once
// stalled at tick 0 in CI, the recorder short of a sample; not reproduced since, so this is the
// likely cause, not a proven one.) A decision is ≈ 150 bytes: 16,384 hold ≈ 2.5 MB per node.
topic!(
    DECISIONS,
    "/match/decisions",
    rm::MatchDecision,
    RELIABLE_STREAM,
    "match_maker",
    "demand_generator, recorder",
    "the timing decision of every tick with the observation it was made on"
);
topic!(
    ASSIGNMENTS,
    "/match/assignments",
    rm::Assignments,
    RELIABLE_PER_TICK,
    "match_maker",
    "demand_generator, recorder",
    "the batch of a match decision: driver → request(s), pickup/detour, solve time"
);
topic!(
    COUNTERS,
    "/ridematch/counters",
    rm::NodeCounters,
    Qos {
        reliable: true,
        transient_local: true,
        depth: 8
    },
    "every node",
    "(monitoring)",
    "per node: inputs rejected, by reason, and messages handled"
);
topic!(
    PROGRESS,
    "/ridematch/progress",
    rm::Progress,
    RELIABLE_HISTORY,
    "match_maker",
    "demand_generator, matcher, recorder",
    "JOINED: the match-maker takes part in the episode (the world listens only to participants that joined); DONE: it saw the episode end; RESUMED: it took the world's handover to a new participant"
);
// The recorder's progress has a topic of its own because the recorder also reads the
// match-maker's: a node must never read a reliable topic it writes (see
// `no_node_reads_a_reliable_topic_it_writes`).
topic!(
    RECORDER_PROGRESS,
    "/ridematch/recorder_progress",
    rm::Progress,
    RELIABLE_HISTORY,
    "recorder",
    "demand_generator",
    "JOINED: the recorder records the episode; HOLDS: last tick it holds in full, on disk (bounds how far the world runs ahead); RESUMED: it took the world's handover"
);

/// Heartbeats are not history: a late reader needs none, and a lost one is replaced in 0.5 s.
pub const HEARTBEATS: Qos = Qos {
    reliable: false,
    transient_local: false,
    depth: 64,
};
topic!(
    HEARTBEAT,
    "/ridematch/heartbeat",
    rm::Progress,
    HEARTBEATS,
    "every node",
    "every node",
    "ALIVE, twice a second, with the node's role: a peer silent for 1.5 s is reported as gone (rustdds tracks liveliness per participant only, with a 50-s lease)"
);

topic!(
    MAP,
    "/ride/map",
    foxglove_msgs::GeoJSON,
    RELIABLE_STREAM,
    "recorder (into the bag, from the world's topics)",
    "Foxglove's Map panel, GeoJSON tools",
    "per tick: idle drivers, en-route and on-trip vehicles, waiting passengers, the tick's matches (GeoJSON)"
);

topic!(
    STATS,
    "/ride/stats",
    rm::RideStats,
    RELIABLE_PER_TICK,
    "recorder (into the bag, from the world's topics)",
    "Foxglove's Plot panel",
    "per tick: waiting riders, idle / en-route / on-trip drivers, requests, matched, served, cancelled, mean wait to pickup so far"
);

topic!(
    SNAPSHOT,
    "/ride/snapshot",
    rm::WorldSnapshot,
    RELIABLE_PER_TICK,
    "demand_generator",
    "match_maker, recorder",
    "the pool and history at the tick being decided, for a match-maker that rejoins a running episode (in parts when large); names the match-maker the world obeys from then on"
);

// A match-maker killed mid-episode can leave its last decisions with the world and not the
// recorder (a reliable reader that missed a sample waits for a resend a dead writer never sends):
// the world sends again, from its own participant, what it applied in the ticks the recorder has
// not said it holds, and the recorder writes what it lacks into the decisions' and assignments'
// channels.
topic!(
    APPLIED_DECISIONS,
    "/ride/applied_decisions",
    rm::MatchDecision,
    RELIABLE_PER_TICK,
    "demand_generator",
    "recorder",
    "when a match-maker is replaced: the decisions of it that the world applied in ticks the recorder has not said it holds, sent again (the recorder takes those it lacks)"
);
topic!(
    APPLIED_ASSIGNMENTS,
    "/ride/applied_assignments",
    rm::Assignments,
    RELIABLE_PER_TICK,
    "demand_generator",
    "recorder",
    "the batches of those decisions, in the parts they came in"
);

/// The service of the matcher.
pub const MATCH_BATCH_SERVICE: &str = "/match/match_batch";

/// Topics the recorder writes to a bag; a topic's position here is its channel index.
pub const RECORDED: [&Topic; 8] = [
    &EPISODE,
    &REQUESTS,
    &DRIVER_STATES,
    &EVENTS,
    &TICK,
    &CLOCK,
    &DECISIONS,
    &ASSIGNMENTS,
];

/// Every channel of a recorder's bag, in channel order: the [`RECORDED`] topics, then what the
/// recorder draws from them (`/ride/map`, `/ride/stats`). The live view streams the same.
pub fn bag_topics() -> impl Iterator<Item = &'static Topic> {
    RECORDED.into_iter().chain([&MAP, &STATS])
}

/// Channel index of a recorded topic (its position in [`RECORDED`]).
pub fn recorded_channel(topic: &Topic) -> Option<usize> {
    RECORDED.iter().position(|t| t.name == topic.name)
}

/// All topics.
pub const ALL: [&Topic; 17] = [
    &EPISODE,
    &REQUESTS,
    &DRIVER_STATES,
    &EVENTS,
    &TICK,
    &CLOCK,
    &DECISIONS,
    &ASSIGNMENTS,
    &COUNTERS,
    &PROGRESS,
    &RECORDER_PROGRESS,
    &HEARTBEAT,
    &MAP,
    &STATS,
    &SNAPSHOT,
    &APPLIED_DECISIONS,
    &APPLIED_ASSIGNMENTS,
];

impl Qos {
    /// Short human form for tables.
    pub fn describe(&self) -> String {
        format!(
            "{}, {}, KeepLast({})",
            if self.reliable {
                "reliable"
            } else {
                "best effort"
            },
            if self.transient_local {
                "transient local"
            } else {
                "volatile"
            },
            self.depth
        )
    }

    /// The `offered_qos_profiles` YAML rosbag2 stores per topic (enum values of rmw: history 1 =
    /// keep last, reliability 1 = reliable / 2 = best effort, durability 1 = transient local /
    /// 2 = volatile, liveliness 1 = automatic; infinite durations as rosbag2 writes them).
    pub fn rosbag2_yaml(&self) -> String {
        let inf = "\n    sec: 2147483647\n    nsec: 4294967295";
        format!(
            "- history: 1\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: 1\n  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { 1 } else { 2 },
            if self.transient_local { 1 } else { 2 },
        )
    }
}

impl Topic {
    /// Whether `node` writes this topic.
    pub fn published_by(&self, node: &str) -> bool {
        names(self.publisher, node)
    }

    /// Whether `node` reads this topic.
    pub fn read_by(&self, node: &str) -> bool {
        names(self.subscribers, node)
    }
}

/// The table of topics and the service in docs/ROS.md.
pub fn markdown_table() -> String {
    let mut s = String::from(
        "| topic | type | QoS | published by | read by | carries |\n|---|---|---|---|---|---|\n",
    );
    for t in ALL {
        s += &format!(
            "| `{}` | `{}` | {} | {} | {} | {} |\n",
            t.name,
            (t.ros_type)(),
            t.qos.describe(),
            t.publisher,
            t.subscribers,
            t.what
        );
    }
    s += &format!(
        "| `{}` (service) | `{}` | reliable, volatile, KeepLast({}) | matcher (server) | match_maker (client) | one batched matching: pool in, assignments + f_pick, f_detour, solve time out |\n",
        MATCH_BATCH_SERVICE,
        "ridematch_msgs/srv/MatchBatch",
        SERVICE_DEPTH
    );
    s
}

/// KeepLast depth of the service's request and reply topics.
pub const SERVICE_DEPTH: i32 = 64;

#[cfg(test)]
mod tests {
    use super::*;

    /// rustdds sends to a reader of its own participant only over a loopback locator it has seen
    /// traffic on, and it never records its own traffic: with loopback-only participants (ours)
    /// such a reader never acknowledges, and a reliable writer blocks for good once 8,192 samples
    /// are unacknowledged (the recorder's HOLDS did, in episode 107 of a long run).
    #[test]
    fn no_node_reads_a_reliable_topic_it_writes() {
        for t in ALL.iter().filter(|t| t.qos.reliable) {
            for node in NODES {
                assert!(
                    !(t.published_by(node) && t.read_by(node)),
                    "{node} both writes and reads {}",
                    t.name
                );
            }
        }
    }
}
