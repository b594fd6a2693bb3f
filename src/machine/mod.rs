//! The nodes as plain state machines: inputs (decoded messages with their sender, the time) →
//! state → outputs (messages to publish, log lines). No DDS, no threads, no clock of their own:
//! the `ros` feature's nodes are thin shells that feed these from their subscriptions and
//! publish what comes out, and the tests drive them directly, with invented senders and times
//! (pacing, late inputs, restarts and re-synchronisation are unit-tested here, without DDS).
//!
//! | machine | shell (feature `ros`) | job |
//! |---|---|---|
//! | [`demand_generator::DemandGenerator`] | `ros::demand_generator` | one episode of the world: publishes what happens, applies decided batches |
//! | [`match_maker::MatchMaker`] | `ros::match_maker` | episode after episode: the pool from the topics, the timing policy each tick |
//! | [`matcher::Matcher`] ([`matcher::solve`], [`matcher::Serving`]) | `ros::matcher` | one `MatchBatch` pool solved, or refused with the reason; which episode is served, and what ends it |
//! | [`recorder::Recorder`] | `ros::recorder` | episode after episode: what the topics' owners publish, as bag writes; confirms whole ticks |
//! | [`lifecycle::Lifecycle`] | `ros::lifecycle` | every node's managed-node state (configure, activate, deactivate, shutdown) |
//!
//! Each implements [`Machine`], which the one node loop (`ros::driver::drive`) runs. The protocol
//! they speak is docs/ARCHITECTURE.md, "Lockstep protocol".

pub mod demand_generator;
pub mod lifecycle;
pub mod match_maker;
pub mod matcher;
pub mod recorder;

use crate::protocol::msgs::{ridematch_msgs as rm, stamp};
use crate::protocol::wire::{self, Counters, Participant, Reject};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// A node's state machine as the one node driver (`ros::driver::drive`) runs it, sans-IO: inputs
/// (a decoded sample with its sender, an answer) at a time → state → outputs and log lines. The
/// driver takes every input at hand (a bounded number), then the time, then carries out the
/// outputs until none are left; it stops on a signal, a lost participant, an error, or when the
/// machine is finished.
pub trait Machine {
    type Input;
    type Output;
    /// One input, at `now`.
    fn on_input(&mut self, input: Self::Input, now: Instant) -> anyhow::Result<()>;
    /// Time passed: after every batch of inputs, and at [`Machine::wake_at`].
    fn on_time(&mut self, now: Instant) -> anyhow::Result<()>;
    /// When [`Machine::on_time`] must run next although nothing arrives (`None`: only after an
    /// input).
    fn wake_at(&self) -> Option<Instant> {
        None
    }
    /// How long it may hear nothing now (`None`: as long as it takes).
    fn idle_limit(&self) -> Option<Duration> {
        None
    }
    /// It heard nothing for `silent` (at least [`Machine::idle_limit`]): the error that ends its
    /// node's loop, saying what it waited for.
    fn on_silence(&mut self, silent: Duration) -> anyhow::Error {
        anyhow::anyhow!("nothing arrived for {silent:?}")
    }
    /// What to do, in order.
    fn take_output(&mut self) -> Vec<Self::Output>;
    fn journal(&mut self) -> &mut Journal;
    /// Its work is done: the loop ends.
    fn is_finished(&self) -> bool {
        false
    }
}

/// Severity of a [`LogLine`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warn,
}

/// A line a machine wants logged (the shell prints it and sends it to `/rosout`).
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    pub level: Level,
    pub text: String,
}

/// Log lines and counters, as every machine keeps them.
#[derive(Debug, Default)]
pub struct Journal {
    pub counters: Counters,
    lines: Vec<LogLine>,
}

impl Journal {
    pub fn info(&mut self, text: impl Into<String>) {
        self.lines.push(LogLine {
            level: Level::Info,
            text: text.into(),
        });
    }

    pub fn warn(&mut self, text: impl Into<String>) {
        self.lines.push(LogLine {
            level: Level::Warn,
            text: text.into(),
        });
    }

    /// A refused input: logged with its reason and counted.
    pub fn reject(&mut self, what: &str, r: Reject) {
        self.warn(format!("rejected {what}: {r}"));
        self.counters.reject(&r);
    }

    pub fn handled(&mut self, what: &'static str) {
        self.counters.handled(what);
    }

    /// The lines logged since the last call.
    pub fn take_lines(&mut self) -> Vec<LogLine> {
        std::mem::take(&mut self.lines)
    }
}

/// The last few episodes that ended at a consumer (match-maker, recorder), with the consumer's
/// last word on each (DONE, the final HOLDS): a copy of their `Episode` is not a new episode, and
/// a handover of their world gets that word again (the world's old participant may not have got
/// it).
#[derive(Debug, Default)]
pub struct Ended(VecDeque<(wire::Owners, rm::Progress)>);

impl Ended {
    /// Episodes remembered.
    pub const KEPT: usize = 4;

    pub fn remember(&mut self, owners: wire::Owners, last: rm::Progress) {
        if self.0.len() >= Self::KEPT {
            self.0.pop_front();
        }
        self.0.push_back((owners, last));
    }

    /// `None` when `e` is of none of them; else what to publish: RESUMED and the last word for a
    /// handover, nothing for a copy or a refused one (counted in `journal`).
    pub fn on_episode(
        &mut self,
        e: &rm::Episode,
        from: Participant,
        journal: &mut Journal,
    ) -> Option<Vec<rm::Progress>> {
        let (owners, last) = self
            .0
            .iter_mut()
            .find(|(o, _)| o.nonce() == Some(e.nonce))?;
        Some(match owners.episode(from, e) {
            Ok(wire::EpisodeNews::HandedOver) => {
                journal.handled("world_handovers");
                let resumed = rm::Progress {
                    stamp: stamp(e.handover),
                    kind: rm::Progress::RESUMED,
                    tick: e.handover,
                    ..last.clone()
                };
                vec![resumed, last.clone()]
            }
            Ok(_) => {
                journal.handled("ended_episode_repeats");
                Vec::new()
            }
            Err(r) => {
                journal.reject("episode", r);
                Vec::new()
            }
        })
    }
}
