//! Messages in parts. rustdds 0.15 cannot deliver a sample that needs DATAFRAG fragmentation (see
//! docs/ROS.md, "Large batches"), so every sample a node sends must fit one UDP datagram. A
//! `MatchBatch` pool, its answer and a tick's `Assignments` are therefore split into parts below a
//! byte budget and put together again where they arrive:
//!
//! - **`Assignments`**: part 0 to `parts`-1 of a tick, published in order on one reliable topic
//!   (DDS keeps one writer's order), joined by the world with an [`Assembler`].
//! - **`MatchBatch`**: a ROS 2 service answers each call once, so a large pool is several calls
//!   with one random `batch` id; the matcher ([`BatchServer`]) stores the parts, answers each but
//!   the last with an acknowledgement and the last with part 0 of the answer; the client asks for
//!   the answer's other parts with `result_part`. A call that fits one datagram is one call, as
//!   any rclpy client makes it.
//!
//! Plain data in, data out: no DDS here, so the protocol is unit-tested; the nodes carry the parts.

use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::wire::Reject;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// Sample budget on loopback (MTU 65,536): below rustdds's largest unfragmented sample.
pub const LOOPBACK_SAMPLE_BYTES: usize = 60_000;
/// Sample budget across a network (`--all-interfaces`): a 1,500-byte Ethernet MTU less the IP,
/// UDP and RTPS headers (measured: 20 assignments arrive at MTU 1,500, 30 do not).
pub const NETWORK_SAMPLE_BYTES: usize = 1_200;
/// Smallest budget `--max-sample-bytes` accepts: a part holds the repeated fields plus at least
/// one request, driver or assignment of ordinary size.
pub const MIN_SAMPLE_BYTES: usize = 512;
/// Most parts one batch, answer or tick may come in: what a receiver holds for one is bounded.
pub const MAX_PARTS: u32 = 4_096;
/// Pools (and answers) of different batches a matcher holds at once; an older one is dropped and
/// its client told to send it again ([`Reject::MissingParts`]).
pub const MAX_OPEN_BATCHES: usize = 8;
/// Bytes kept free in each part for the fields that repeat in every part (mode, speeds, stamps,
/// counters, an empty error text) and the CDR encapsulation header.
const REPEATED_FIELDS_BYTES: usize = 160;
/// CDR aligns every element to at most 8 bytes: what an element can cost beyond its own bytes.
const ALIGNMENT_SLACK: usize = 8;

fn cdr_len<T: Serialize>(x: &T) -> usize {
    cdr_encoding::to_vec::<T, byteorder::LittleEndian>(x).map_or(usize::MAX / 4, |v| v.len())
}

/// Splits `items` into consecutive runs whose CDR size (with alignment) fits `budget` bytes. Each
/// run holds at least one item (an item larger than the budget goes alone); no items: no runs.
pub fn split_to_budget<T: Serialize>(items: Vec<T>, budget: usize) -> Vec<Vec<T>> {
    let mut runs = Vec::new();
    let mut run = Vec::new();
    let mut used = 0;
    for item in items {
        let size = cdr_len(&item).saturating_add(ALIGNMENT_SLACK);
        if !run.is_empty() && used + size > budget {
            runs.push(std::mem::take(&mut run));
            used = 0;
        }
        used += size;
        run.push(item);
    }
    if !run.is_empty() {
        runs.push(run);
    }
    runs
}

fn item_budget(budget: usize) -> usize {
    budget.saturating_sub(REPEATED_FIELDS_BYTES).max(1)
}

fn too_many_parts(what: &str, parts: usize, budget: usize) -> Reject {
    Reject::BadParts(format!(
        "{what} needs {parts} parts of at most {budget} bytes (at most {MAX_PARTS}): raise --max-sample-bytes or send less"
    ))
}

/// A message that travels in parts: its part number, part count, and how to join a later part.
pub trait Parted: Sized {
    /// What the parts of one message share (a tick, a batch id).
    fn key(&self) -> u64;
    /// (part, parts); `parts` 0 means 1.
    fn part_of(&self) -> (u32, u32);
    /// Elements held per side (requests and drivers; assignments and 0), bounded when joined.
    fn sides(&self) -> (usize, usize);
    /// Appends the elements of the next part; its repeated fields must equal this one's.
    fn join(&mut self, next: Self) -> Result<(), Reject>;
}

impl Parted for rm::Assignments {
    fn key(&self) -> u64 {
        u64::from(self.tick)
    }
    fn part_of(&self) -> (u32, u32) {
        (self.part, self.parts)
    }
    fn sides(&self) -> (usize, usize) {
        (self.assignments.len(), 0)
    }
    fn join(&mut self, next: Self) -> Result<(), Reject> {
        let same = (next.stamp.sec, next.stamp.nanosec) == (self.stamp.sec, self.stamp.nanosec)
            && next.f_pick_s.to_bits() == self.f_pick_s.to_bits()
            && next.f_detour_s.to_bits() == self.f_detour_s.to_bits()
            && next.solve_time_s.to_bits() == self.solve_time_s.to_bits();
        if !same {
            return Err(Reject::BadParts(format!(
                "part {} of the assignments of tick {} does not repeat part 0's stamp and totals",
                next.part, self.tick
            )));
        }
        self.assignments.extend(next.assignments);
        self.part = next.part;
        Ok(())
    }
}

impl Parted for rm::MatchBatchRequest {
    fn key(&self) -> u64 {
        self.batch
    }
    fn part_of(&self) -> (u32, u32) {
        (self.part, self.parts)
    }
    fn sides(&self) -> (usize, usize) {
        (self.requests.len(), self.drivers.len())
    }
    fn join(&mut self, next: Self) -> Result<(), Reject> {
        let same = next.mode == self.mode
            && next.speed_mps.to_bits() == self.speed_mps.to_bits()
            && next.min_ddr.to_bits() == self.min_ddr.to_bits()
            && next.pickup_cost == self.pickup_cost
            && next.result_part == 0;
        if !same {
            return Err(Reject::BadParts(format!(
                "part {} of batch {:#x} does not repeat part 0's mode, speed, min_ddr and pickup_cost",
                next.part, self.batch
            )));
        }
        self.requests.extend(next.requests);
        self.drivers.extend(next.drivers);
        self.part = next.part;
        Ok(())
    }
}

impl Parted for rm::MatchBatchResponse {
    fn key(&self) -> u64 {
        0
    }
    fn part_of(&self) -> (u32, u32) {
        (self.part, self.parts)
    }
    fn sides(&self) -> (usize, usize) {
        (self.assignments.len(), 0)
    }
    fn join(&mut self, next: Self) -> Result<(), Reject> {
        let same = next.ok
            && self.ok
            && next.parts == self.parts
            && next.f_pick_s.to_bits() == self.f_pick_s.to_bits()
            && next.f_detour_s.to_bits() == self.f_detour_s.to_bits();
        if !same {
            return Err(Reject::BadParts(format!(
                "answer part {} does not repeat part 0's totals",
                next.part
            )));
        }
        self.assignments.extend(next.assignments);
        self.part = next.part;
        Ok(())
    }
}

impl Parted for rm::WorldSnapshot {
    fn key(&self) -> u64 {
        u64::from(self.tick)
    }
    fn part_of(&self) -> (u32, u32) {
        (self.part, self.parts)
    }
    fn sides(&self) -> (usize, usize) {
        (self.waiting.len(), self.idle.len())
    }
    fn join(&mut self, next: Self) -> Result<(), Reject> {
        let same = next.episode == self.episode
            && next.match_maker == self.match_maker
            && next.recorder == self.recorder
            && (
                next.requests_total,
                next.driver_states_total,
                next.events_total,
            ) == (
                self.requests_total,
                self.driver_states_total,
                self.events_total,
            )
            && (next.last_match_tick, next.last_dispatch_tick)
                == (self.last_match_tick, self.last_dispatch_tick);
        if !same {
            return Err(Reject::BadParts(format!(
                "part {} of the snapshot of tick {} does not repeat part 0's episode, totals and match-maker",
                next.part, self.tick
            )));
        }
        self.waiting.extend(next.waiting);
        self.idle.extend(next.idle);
        self.recent_request_ticks.extend(next.recent_request_ticks);
        self.recent_decided_ticks.extend(next.recent_decided_ticks);
        self.recent_idle_drivers.extend(next.recent_idle_drivers);
        self.part = next.part;
        Ok(())
    }
}

/// A snapshot in parts below `budget` bytes each (one part when it fits): runs of waiting
/// requests, of idle drivers, of recent request ticks and of recent decided ticks.
pub fn snapshot_parts(
    mut s: rm::WorldSnapshot,
    budget: usize,
) -> Result<Vec<rm::WorldSnapshot>, Reject> {
    if cdr_len(&s) + 4 <= budget {
        (s.part, s.parts) = (0, 1);
        return Ok(vec![s]);
    }
    let items = item_budget(budget);
    let waiting = split_to_budget(std::mem::take(&mut s.waiting), items);
    let idle = split_to_budget(std::mem::take(&mut s.idle), items);
    let ticks = split_to_budget(std::mem::take(&mut s.recent_request_ticks), items);
    let decided: Vec<(u32, u32)> = std::mem::take(&mut s.recent_decided_ticks)
        .into_iter()
        .zip(std::mem::take(&mut s.recent_idle_drivers))
        .collect();
    let decided = split_to_budget(decided, items);
    let total = waiting.len() + idle.len() + ticks.len() + decided.len();
    if total > MAX_PARTS as usize {
        return Err(too_many_parts("the snapshot", total, budget));
    }
    let mut parts: Vec<rm::WorldSnapshot> = Vec::with_capacity(total.max(1));
    let empty = || rm::WorldSnapshot {
        part: 0,
        parts: total.max(1) as u32,
        ..s.clone()
    };
    for w in waiting {
        parts.push(rm::WorldSnapshot {
            waiting: w,
            ..empty()
        });
    }
    for i in idle {
        parts.push(rm::WorldSnapshot { idle: i, ..empty() });
    }
    for t in ticks {
        parts.push(rm::WorldSnapshot {
            recent_request_ticks: t,
            ..empty()
        });
    }
    for d in decided {
        let (ticks, idle) = d.into_iter().unzip();
        parts.push(rm::WorldSnapshot {
            recent_decided_ticks: ticks,
            recent_idle_drivers: idle,
            ..empty()
        });
    }
    if parts.is_empty() {
        parts.push(empty());
    }
    for (i, p) in parts.iter_mut().enumerate() {
        p.part = i as u32;
    }
    Ok(parts)
}

/// `msg` split into parts whose `assignments` fit `budget` bytes each, numbered with `number`
/// (one part when they fit or there are none): the one splitter of `Assignments` and of
/// `MatchBatch` answers.
fn assignment_parts<M: Clone>(
    mut msg: M,
    budget: usize,
    field: fn(&mut M) -> &mut Vec<rm::Assignment>,
    number: fn(&mut M, u32, u32),
) -> Vec<M> {
    let runs = split_to_budget(std::mem::take(field(&mut msg)), item_budget(budget));
    if runs.is_empty() {
        number(&mut msg, 0, 1);
        return vec![msg];
    }
    let parts = runs.len() as u32;
    runs.into_iter()
        .enumerate()
        .map(|(i, run)| {
            let mut part = msg.clone();
            *field(&mut part) = run;
            number(&mut part, i as u32, parts);
            part
        })
        .collect()
}

/// The parts of one tick's assignments below `budget` bytes each (one part when they fit).
pub fn assignments_parts(
    msg: rm::Assignments,
    budget: usize,
) -> Result<Vec<rm::Assignments>, Reject> {
    let parts = assignment_parts(
        msg,
        budget,
        |m| &mut m.assignments,
        |m, part, parts| (m.part, m.parts) = (part, parts),
    );
    if parts.len() > MAX_PARTS as usize {
        return Err(too_many_parts("the assignments", parts.len(), budget));
    }
    Ok(parts)
}

/// The calls that carry `request` as batch `batch`, each below `budget` bytes: one call when it
/// fits, else runs of requests then runs of drivers.
pub fn pool_parts(
    mut request: rm::MatchBatchRequest,
    batch: u64,
    budget: usize,
) -> Result<Vec<rm::MatchBatchRequest>, Reject> {
    request.batch = batch;
    request.result_part = 0;
    // + 20: the CDR encapsulation header `cdr_len` leaves out, and the 16-byte request header
    // of the rmw_cyclonedds service mapping.
    if cdr_len(&request) + 20 <= budget {
        request.part = 0;
        request.parts = 1;
        return Ok(vec![request]);
    }
    let requests = split_to_budget(std::mem::take(&mut request.requests), item_budget(budget));
    let drivers = split_to_budget(std::mem::take(&mut request.drivers), item_budget(budget));
    let total = requests.len() + drivers.len();
    if total > MAX_PARTS as usize {
        return Err(too_many_parts("the pool", total, budget));
    }
    let parts = total as u32;
    let with = |i: usize, requests, drivers| rm::MatchBatchRequest {
        part: i as u32,
        parts,
        requests,
        drivers,
        ..request.clone()
    };
    let mut calls = Vec::with_capacity(total);
    for r in requests {
        calls.push(with(calls.len(), r, Vec::new()));
    }
    for d in drivers {
        calls.push(with(calls.len(), Vec::new(), d));
    }
    Ok(calls)
}

/// The call that asks for part `part` of the answer of `batch`.
pub fn answer_request(batch: u64, part: u32) -> rm::MatchBatchRequest {
    rm::MatchBatchRequest {
        batch,
        result_part: part,
        ..Default::default()
    }
}

/// The parts of an answer below `budget` bytes each (a refusal or a small answer is one part).
pub fn answer_parts(answer: rm::MatchBatchResponse, budget: usize) -> Vec<rm::MatchBatchResponse> {
    assignment_parts(
        answer,
        budget,
        |m| &mut m.assignments,
        |m, part, parts| (m.part, m.parts) = (part, parts),
    )
}

/// What [`Assembler::push`] made of a part.
#[derive(Debug, PartialEq)]
pub enum Pushed<M> {
    /// The last part arrived (or the message was whole): the joined message.
    Complete(M),
    /// Stored; more parts are due.
    Stored { part: u32 },
    /// This part had arrived already (a resent call): ignored.
    Repeat { part: u32 },
}

/// Whether the parts of one key must come in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// Any order (a topic: DDS may hand a repaired sample over after later ones).
    Any,
    /// Part 0 first, then each next one (a service client sends one call at a time): a part that
    /// skips ahead means the earlier ones are lost ([`Reject::MissingParts`]); part 0 again
    /// starts the message anew.
    Sequential,
}

struct Open<M> {
    parts: u32,
    got: BTreeMap<u32, M>,
    sides: (usize, usize),
}

/// Joins the parts of messages, several keys at a time (at most `max_open`; a new one beyond
/// that drops the oldest), each at most `max_side` elements per side when joined and at most
/// [`MAX_PARTS`] parts.
pub struct Assembler<M> {
    open: BTreeMap<u64, Open<M>>,
    age: VecDeque<u64>,
    max_open: usize,
    max_side: usize,
    order: Order,
    /// Keys dropped for newer ones.
    pub dropped: u64,
}

impl<M: Parted> Assembler<M> {
    pub fn new(max_open: usize, max_side: usize, order: Order) -> Self {
        Assembler {
            open: BTreeMap::new(),
            age: VecDeque::new(),
            max_open: max_open.max(1),
            max_side,
            order,
            dropped: 0,
        }
    }

    /// Keys with parts held.
    pub fn open(&self) -> usize {
        self.open.len()
    }

    fn over(&self, (a, b): (usize, usize)) -> Option<Reject> {
        (a.max(b) > self.max_side).then(|| {
            Reject::OverBound(format!(
                "{} elements on one side (at most {})",
                a.max(b),
                self.max_side
            ))
        })
    }

    pub fn push(&mut self, msg: M) -> Result<Pushed<M>, Reject> {
        let key = msg.key();
        let (part, parts) = msg.part_of();
        let parts = parts.max(1);
        if parts > MAX_PARTS || part >= parts {
            return Err(Reject::BadParts(format!(
                "part {part} of {parts} (parts are numbered 0 to parts-1, at most {MAX_PARTS})"
            )));
        }
        let sides = msg.sides();
        if let Some(r) = self.over(sides) {
            return Err(r);
        }
        if parts == 1 {
            return Ok(Pushed::Complete(msg));
        }
        let sequential = self.order == Order::Sequential;
        if sequential && part == 0 {
            self.remove(key);
        }
        if !self.open.contains_key(&key) {
            if sequential && part != 0 {
                return Err(Reject::MissingParts { batch: key, part });
            }
            if self.open.len() >= self.max_open {
                if let Some(oldest) = self.age.pop_front() {
                    self.open.remove(&oldest);
                    self.dropped += 1;
                }
            }
            self.open.insert(
                key,
                Open {
                    parts,
                    got: BTreeMap::new(),
                    sides: (0, 0),
                },
            );
            self.age.push_back(key);
        }
        let held = self.open.get_mut(&key).expect("inserted");
        if held.parts != parts {
            let said = held.parts;
            self.remove(key);
            return Err(Reject::BadParts(format!(
                "part {part} says {parts} parts, an earlier part said {said}"
            )));
        }
        if held.got.contains_key(&part) {
            return Ok(Pushed::Repeat { part });
        }
        if sequential && part as usize != held.got.len() {
            self.remove(key);
            return Err(Reject::MissingParts { batch: key, part });
        }
        held.sides = (held.sides.0 + sides.0, held.sides.1 + sides.1);
        let total = held.sides;
        held.got.insert(part, msg);
        let complete = held.got.len() == parts as usize;
        if let Some(r) = self.over(total) {
            self.remove(key);
            return Err(r);
        }
        if !complete {
            return Ok(Pushed::Stored { part });
        }
        let mut got = self.remove(key).expect("held").got.into_values();
        let mut whole = got.next().expect("parts ≥ 2");
        for next in got {
            whole.join(next)?;
        }
        Ok(Pushed::Complete(whole))
    }

    fn remove(&mut self, key: u64) -> Option<Open<M>> {
        let held = self.open.remove(&key)?;
        self.age.retain(|&k| k != key);
        Some(held)
    }
}

/// What the matcher does with one `MatchBatch` call.
#[derive(Debug, PartialEq)]
pub enum Serve {
    /// Answer with this (an acknowledged part, or a part of a stored answer).
    Reply(rm::MatchBatchResponse),
    /// The pool is complete: solve it and give the answer to [`BatchServer::answer`].
    Solve(rm::MatchBatchRequest),
}

/// The matcher's side of the protocol: pools arriving in parts, answers sent in parts.
pub struct BatchServer {
    pools: Assembler<rm::MatchBatchRequest>,
    answers: VecDeque<(u64, Vec<rm::MatchBatchResponse>)>,
    budget: usize,
}

impl BatchServer {
    /// `max_side`: most requests (and drivers) of one pool; `budget`: bytes per answer part.
    pub fn new(max_side: usize, budget: usize) -> Self {
        BatchServer {
            pools: Assembler::new(MAX_OPEN_BATCHES, max_side, Order::Sequential),
            answers: VecDeque::new(),
            budget,
        }
    }

    pub fn receive(&mut self, call: rm::MatchBatchRequest) -> Result<Serve, Reject> {
        if call.result_part > 0 {
            let k = call.result_part;
            let Some((_, parts)) = self.answers.iter().find(|(b, _)| *b == call.batch) else {
                return Err(Reject::MissingParts {
                    batch: call.batch,
                    part: k,
                });
            };
            return match parts.get(k as usize) {
                Some(p) => Ok(Serve::Reply(p.clone())),
                None => Err(Reject::BadParts(format!(
                    "the answer of batch {:#x} has {} parts, part {k} was asked for",
                    call.batch,
                    parts.len()
                ))),
            };
        }
        let parts = call.parts.max(1);
        // The last part sent again (its answer was lost): the same answer again.
        if parts > 1 && call.part + 1 == parts {
            if let Some((_, answer)) = self.answers.iter().find(|(b, _)| *b == call.batch) {
                return Ok(Serve::Reply(answer[0].clone()));
            }
        }
        match self.pools.push(call)? {
            Pushed::Complete(pool) => Ok(Serve::Solve(pool)),
            Pushed::Stored { part } | Pushed::Repeat { part } => {
                Ok(Serve::Reply(rm::MatchBatchResponse {
                    ok: true,
                    part,
                    parts: 0,
                    ..Default::default()
                }))
            }
        }
    }

    /// Part 0 of the answer to the pool of `batch`; the other parts are kept for `result_part`
    /// calls (for the last [`MAX_OPEN_BATCHES`] batches).
    pub fn answer(&mut self, batch: u64, answer: rm::MatchBatchResponse) -> rm::MatchBatchResponse {
        let parts = answer_parts(answer, self.budget);
        let first = parts[0].clone();
        self.answers.retain(|(b, _)| *b != batch);
        if self.answers.len() >= MAX_OPEN_BATCHES {
            self.answers.pop_front();
        }
        self.answers.push_back((batch, parts));
        first
    }

    /// The answer to a refused call (`resend` when the client must send the batch again).
    pub fn refusal(r: &Reject, error: String) -> rm::MatchBatchResponse {
        rm::MatchBatchResponse {
            ok: false,
            error,
            resend: matches!(r, Reject::MissingParts { .. }),
            parts: 1,
            ..Default::default()
        }
    }
}

/// Joins the parts of an answer, fetched in order (part 0 first).
pub fn join_answer(
    mut parts: impl Iterator<Item = rm::MatchBatchResponse>,
) -> Result<rm::MatchBatchResponse, Reject> {
    let Some(mut whole) = parts.next() else {
        return Err(Reject::BadParts("no answer".into()));
    };
    for (i, p) in parts.enumerate() {
        if p.part as usize != i + 1 {
            return Err(Reject::BadParts(format!(
                "answer part {} arrived where part {} was due",
                p.part,
                i + 1
            )));
        }
        whole.join(p)?;
    }
    whole.part = 0;
    whole.parts = 1;
    Ok(whole)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assignment(driver: u64) -> rm::Assignment {
        rm::Assignment {
            driver,
            requests: vec![driver + 100_000],
            sequence: 0,
            pickup_s: driver as f64,
            detour_s: 0.0,
        }
    }

    fn pool(n: u64) -> rm::MatchBatchRequest {
        rm::MatchBatchRequest {
            mode: "hailing".into(),
            speed_mps: 11.1,
            min_ddr: 0.5,
            pickup_cost: "per-rider".into(),
            requests: (1..=n)
                .map(|id| rm::RideRequest {
                    id,
                    origin_node: id as u32,
                    ..Default::default()
                })
                .collect(),
            drivers: (1..=n)
                .map(|id| rm::DriverState {
                    id,
                    node: id as u32,
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }

    #[test]
    fn every_part_fits_the_budget_and_the_parts_join_to_the_original() {
        let msg = rm::Assignments {
            tick: 7,
            assignments: (1..=10_000).map(assignment).collect(),
            f_pick_s: 12.5,
            ..Default::default()
        };
        for budget in [NETWORK_SAMPLE_BYTES, LOOPBACK_SAMPLE_BYTES] {
            let mut parts = assignments_parts(msg.clone(), budget).unwrap();
            assert!(parts.len() > 1);
            // A topic may hand parts over in any order: the last one pushed completes it.
            parts.swap(0, 1);
            parts.reverse();
            let mut asm = Assembler::new(4, 10_000, Order::Any);
            let mut whole = None;
            for p in parts {
                assert!(crate::protocol::msgs::cdr_encode(&p).unwrap().len() <= budget);
                assert_eq!(whole, None, "complete before the last part");
                if let Pushed::Complete(m) = asm.push(p).unwrap() {
                    whole = Some(m);
                }
            }
            let whole = whole.unwrap();
            assert_eq!(whole.assignments, msg.assignments);
            assert_eq!(asm.open(), 0);
        }
        // Small: one part, as an rclpy publisher sends it (parts = 0 counts as 1).
        let small = rm::Assignments {
            assignments: vec![assignment(1)],
            ..Default::default()
        };
        assert_eq!(assignments_parts(small.clone(), 1_200).unwrap().len(), 1);
        assert!(matches!(
            Assembler::new(1, 10, Order::Any).push(small),
            Ok(Pushed::Complete(_))
        ));
    }

    #[test]
    fn a_snapshot_in_parts_fits_the_budget_and_joins_to_the_original_in_any_order() {
        let p = pool(800);
        let snap = rm::WorldSnapshot {
            episode: 9,
            match_maker: [3; 12],
            recorder: [4; 12],
            tick: 1_234,
            requests_total: 5_000,
            driver_states_total: 9_000,
            events_total: 7_000,
            last_match_tick: 1_230,
            last_dispatch_tick: 1_200,
            waiting: p.requests,
            idle: p.drivers,
            recent_request_ticks: (1_175..=1_234).flat_map(|t| [t, t]).collect(),
            recent_decided_ticks: (1_174..=1_234).collect(),
            recent_idle_drivers: (0..61).collect(),
            ..Default::default()
        };
        let mut parts = snapshot_parts(snap.clone(), NETWORK_SAMPLE_BYTES).unwrap();
        assert!(parts.len() > 4);
        parts.reverse();
        let mut asm = Assembler::new(1, 10_000, Order::Any);
        let mut whole = None;
        for part in parts {
            assert!(
                crate::protocol::msgs::cdr_encode(&part).unwrap().len() <= NETWORK_SAMPLE_BYTES
            );
            if let Pushed::Complete(m) = asm.push(part).unwrap() {
                whole = Some(m);
            }
        }
        let mut whole = whole.expect("the last part completes it");
        (whole.part, whole.parts) = (0, 1);
        assert_eq!(
            whole,
            rm::WorldSnapshot {
                parts: 1,
                ..snap.clone()
            }
        );
        // One that fits is one part.
        let small = rm::WorldSnapshot {
            waiting: Vec::new(),
            idle: Vec::new(),
            ..snap
        };
        assert_eq!(
            snapshot_parts(small, LOOPBACK_SAMPLE_BYTES).unwrap().len(),
            1
        );
    }

    #[test]
    fn parts_repeated_skipped_inconsistent_or_too_many_are_refused() {
        let msg = rm::Assignments {
            tick: 3,
            assignments: (1..=200).map(assignment).collect(),
            ..Default::default()
        };
        let parts = assignments_parts(msg, 1_200).unwrap();
        assert!(parts.len() >= 3);
        // Sequential (a service): a later part without its predecessors means they are lost.
        let mut seq = Assembler::new(4, 10_000, Order::Sequential);
        assert!(matches!(
            seq.push(parts[1].clone()),
            Err(Reject::MissingParts { part: 1, .. })
        ));
        seq.push(parts[0].clone()).unwrap();
        assert!(matches!(
            seq.push(parts[2].clone()),
            Err(Reject::MissingParts { part: 2, .. })
        ));
        seq.push(parts[0].clone()).unwrap();
        seq.push(parts[1].clone()).unwrap();
        assert_eq!(
            seq.push(parts[1].clone()).unwrap(),
            Pushed::Repeat { part: 1 }
        );
        // Part 0 again starts anew.
        assert_eq!(
            seq.push(parts[0].clone()).unwrap(),
            Pushed::Stored { part: 0 }
        );
        assert_eq!(
            seq.push(parts[1].clone()).unwrap(),
            Pushed::Stored { part: 1 }
        );
        // Any order (a topic): a repeat is ignored, a later part is held.
        let mut asm = Assembler::new(4, 10_000, Order::Any);
        asm.push(parts[1].clone()).unwrap();
        assert_eq!(
            asm.push(parts[1].clone()).unwrap(),
            Pushed::Repeat { part: 1 }
        );
        // A different part count, a changed total, a part beyond the count.
        let mut other = parts[2].clone();
        other.parts += 1;
        assert!(matches!(asm.push(other), Err(Reject::BadParts(_))));
        assert_eq!(asm.open(), 0, "a contradicted message is dropped");
        let mut changed = parts[0].clone();
        changed.f_pick_s = 1.0;
        asm.push(changed).unwrap();
        let mut last = None;
        for p in &parts[1..] {
            last = Some(asm.push(p.clone()));
        }
        assert!(matches!(last, Some(Err(Reject::BadParts(_)))));
        let mut beyond = parts[0].clone();
        beyond.part = beyond.parts;
        assert!(matches!(asm.push(beyond), Err(Reject::BadParts(_))));
        let mut huge = parts[0].clone();
        huge.parts = MAX_PARTS + 1;
        assert!(matches!(asm.push(huge), Err(Reject::BadParts(_))));
        // More elements than the bound, across parts.
        let mut small = Assembler::new(4, 30, Order::Any);
        small.push(parts[0].clone()).unwrap();
        assert!(matches!(
            small.push(parts[1].clone()),
            Err(Reject::OverBound(_))
        ));
        // More keys than `max_open`: the oldest is dropped.
        let mut two = Assembler::new(2, 10_000, Order::Any);
        for tick in 0..3 {
            let mut p = parts[0].clone();
            p.tick = tick;
            two.push(p).unwrap();
        }
        assert_eq!((two.open(), two.dropped), (2, 1));
    }

    #[test]
    fn the_batch_server_takes_a_pool_in_parts_and_answers_in_parts() {
        let whole = pool(10_000);
        let calls = pool_parts(whole.clone(), 42, NETWORK_SAMPLE_BYTES).unwrap();
        assert!(calls.len() > 100, "{} calls", calls.len());
        let mut server = BatchServer::new(10_000, NETWORK_SAMPLE_BYTES);
        let mut solved = None;
        for (i, c) in calls.iter().enumerate() {
            assert!(crate::protocol::msgs::cdr_encode(c).unwrap().len() <= NETWORK_SAMPLE_BYTES);
            match server.receive(c.clone()).unwrap() {
                Serve::Reply(ack) => {
                    assert!(ack.ok && ack.parts == 0 && ack.part == i as u32);
                    // A resent part is acknowledged again, not stored twice.
                    assert!(matches!(server.receive(c.clone()), Ok(Serve::Reply(_))));
                }
                Serve::Solve(p) => {
                    assert_eq!(i + 1, calls.len());
                    solved = Some(p);
                }
            }
        }
        let solved = solved.unwrap();
        assert_eq!(solved.requests, whole.requests);
        assert_eq!(solved.drivers, whole.drivers);
        let answer = rm::MatchBatchResponse {
            ok: true,
            assignments: (1..=10_000).map(assignment).collect(),
            f_pick_s: 3.0,
            ..Default::default()
        };
        let first = server.answer(42, answer.clone());
        assert!(first.parts > 1);
        // The last part sent again gets the same first answer part.
        assert_eq!(
            server.receive(calls.last().unwrap().clone()).unwrap(),
            Serve::Reply(first.clone())
        );
        let rest = (1..first.parts).map(|k| match server.receive(answer_request(42, k)) {
            Ok(Serve::Reply(p)) => p,
            other => panic!("{other:?}"),
        });
        let joined = join_answer(std::iter::once(first.clone()).chain(rest)).unwrap();
        assert_eq!(joined.assignments, answer.assignments);
        assert_eq!(joined.f_pick_s, 3.0);
        // A part of an answer never made, or beyond the answer.
        assert!(matches!(
            server.receive(answer_request(7, 1)),
            Err(Reject::MissingParts { .. })
        ));
        assert!(matches!(
            server.receive(answer_request(42, first.parts)),
            Err(Reject::BadParts(_))
        ));
        // A restarted server asked for a later part: the client must send the batch again.
        let mut fresh = BatchServer::new(10_000, NETWORK_SAMPLE_BYTES);
        let r = fresh.receive(calls[5].clone()).unwrap_err();
        assert!(BatchServer::refusal(&r, r.to_string()).resend);
    }

    #[test]
    fn a_pool_that_fits_is_one_call_and_a_pool_too_large_for_the_parts_is_refused() {
        let calls = pool_parts(pool(20), 9, LOOPBACK_SAMPLE_BYTES).unwrap();
        assert_eq!(calls.len(), 1);
        assert_eq!((calls[0].part, calls[0].parts, calls[0].batch), (0, 1, 9));
        let mut server = BatchServer::new(10_000, LOOPBACK_SAMPLE_BYTES);
        assert!(matches!(
            server.receive(calls[0].clone()),
            Ok(Serve::Solve(_))
        ));
        assert!(matches!(
            pool_parts(pool(10_000), 1, 64),
            Err(Reject::BadParts(_))
        ));
        // An empty pool is one call too.
        assert_eq!(pool_parts(pool(0), 1, 1_200).unwrap().len(), 1);
    }
}
