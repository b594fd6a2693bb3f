//! Seeded fuzzing of everything a node reads from the network: valid CDR samples of every message
//! type, mutated (bit flips, overwritten words, extreme numbers, forged lengths, truncation,
//! trailing bytes), then decoded as the nodes decode them (`cdr_encoding`, the deserializer
//! rustdds uses) and, when they decode, validated as the nodes validate them (`wire`, the
//! matcher's `solve`, episode ownership). A panic, an abort on a forged length or a hang fails the
//! test; each type must also produce both decodable and undecodable mutants, so the fuzzer really
//! exercised both paths.

mod common;

use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use ridematch::matching::Mode;
use ridematch::protocol::msgs::{
    builtin_interfaces::Time, cdr_decode, cdr_encode, ridematch_msgs as rm,
};
use ridematch::protocol::wire::{self, Owners, Participant};
use serde::{de::DeserializeOwned, Serialize};

/// Mutants per message type.
const MUTANTS: usize = 4_000;

fn mutate(rng: &mut Xoshiro256PlusPlus, base: &[u8]) -> Vec<u8> {
    let mut b = base.to_vec();
    for _ in 0..rng.random_range(1..=3) {
        let len = b.len().max(1);
        match rng.random_range(0..7) {
            // Flip a few bits.
            0 => {
                for _ in 0..rng.random_range(1..=8) {
                    let i = rng.random_range(0..len);
                    if let Some(x) = b.get_mut(i) {
                        *x ^= 1 << rng.random_range(0..8);
                    }
                }
            }
            // Overwrite an aligned 4-byte word: a forged length, count or id.
            1 => {
                let words = [0u32, 1, 0x7fff_ffff, 0xffff_ffff, 65_536, rng.random()];
                let w = words[rng.random_range(0..words.len())].to_le_bytes();
                let i = 4 + 4 * rng.random_range(0..(len / 4).max(1));
                for (k, x) in w.iter().enumerate() {
                    if let Some(y) = b.get_mut(i + k) {
                        *y = *x;
                    }
                }
            }
            // Overwrite an 8-byte word with an extreme float or integer.
            2 => {
                let f = [
                    f64::NAN,
                    f64::INFINITY,
                    -f64::INFINITY,
                    1e308,
                    -0.0,
                    f64::MIN_POSITIVE,
                ];
                let w = if rng.random() {
                    f[rng.random_range(0..f.len())].to_le_bytes()
                } else {
                    [u64::MAX, 0, 1 << 63][rng.random_range(0..3)].to_le_bytes()
                };
                let i = 4 + rng.random_range(0..len);
                for (k, x) in w.iter().enumerate() {
                    if let Some(y) = b.get_mut(i + k) {
                        *y = *x;
                    }
                }
            }
            // Truncate.
            3 => b.truncate(rng.random_range(0..=b.len())),
            // Append garbage.
            4 => {
                for _ in 0..rng.random_range(1..64) {
                    b.push(rng.random());
                }
            }
            // Random bytes anywhere.
            5 => {
                for _ in 0..rng.random_range(1..16) {
                    let i = rng.random_range(0..len);
                    if let Some(x) = b.get_mut(i) {
                        *x = rng.random();
                    }
                }
            }
            // A slice repeated (shifts everything after it).
            _ => {
                let i = rng.random_range(0..len);
                let j = (i + rng.random_range(1..32)).min(b.len());
                let piece = b.get(i..j).map(<[u8]>::to_vec).unwrap_or_default();
                let at = rng.random_range(0..=b.len());
                b.splice(at..at, piece);
            }
        }
    }
    b
}

/// Mutates `base` [`MUTANTS`] times; every mutant that decodes goes through `check`. Returns
/// (decoded, refused by the decoder).
fn fuzz<T: Serialize + DeserializeOwned>(
    seed: u64,
    base: &T,
    mut check: impl FnMut(T),
) -> (usize, usize) {
    let bytes = cdr_encode(base).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let (mut ok, mut refused) = (0, 0);
    for _ in 0..MUTANTS {
        match cdr_decode::<T>(&mutate(&mut rng, &bytes)) {
            Ok(m) => {
                ok += 1;
                check(m);
            }
            Err(_) => refused += 1,
        }
    }
    (ok, refused)
}

fn stamp(sec: i32) -> Time {
    Time { sec, nanosec: 0 }
}

#[test]
fn mutated_samples_of_every_type_are_decoded_or_refused_never_a_panic() {
    let (_, net) = common::manhattan();
    let net = &**net;
    let spec = ridematch::sim::demand::RequestSpec {
        id: 7,
        t: 3,
        origin: 100,
        destination: 2000,
    };
    let request = wire::request_msg(net, &spec);
    let driver = wire::driver_msg(net, 3, 11, rm::DriverState::IDLE, 100);
    let mut results = Vec::new();

    results.push((
        "RideRequest",
        fuzz(1, &request, |m| {
            let _ = wire::parse_request(net, &m);
        }),
    ));
    results.push((
        "DriverState",
        fuzz(2, &driver, |m| {
            let _ = wire::parse_driver(net, &m);
        }),
    ));
    let event = rm::RideEvent {
        stamp: stamp(4),
        kind: rm::RideEvent::MATCHED,
        request: 7,
        driver: 11,
        pickup_s: 60.0,
        detour_s: 0.0,
    };
    results.push((
        "RideEvent",
        fuzz(3, &event, |m| {
            let _ = wire::tick_of_stamp(&m.stamp);
        }),
    ));
    let tick = rm::WorldTick {
        stamp: stamp(4),
        tick: 4,
        requests_total: 10,
        driver_states_total: 20,
        events_total: 5,
        done: false,
        last_match_tick: 2,
        last_dispatch_tick: 2,
    };
    results.push((
        "WorldTick",
        fuzz(4, &tick, |m| {
            let _ = wire::tick_of_stamp(&m.stamp);
        }),
    ));
    let episode = rm::Episode {
        run_id: "fuzz-1".into(),
        nonce: 42,
        mode: "pooling".into(),
        duration_s: 600,
        shocks: vec![rm::DemandShock {
            zones: vec![1, 2, 3],
            start_s: 10,
            length_s: 60,
            multiplier: 2.0,
        }],
        ..Default::default()
    };
    let owner = Participant([1; 12]);
    results.push((
        "Episode",
        fuzz(5, &episode, |m| {
            let _ = wire::check_run_id(&m.run_id);
            let mut owners = Owners::default();
            let _ = owners.episode(owner, &m);
            // A mutant from another participant: a handover whose key is whatever the bits say.
            let _ = owners.episode(Participant([2; 12]), &m);
        }),
    ));
    let assignments = rm::Assignments {
        stamp: stamp(5),
        tick: 5,
        assignments: vec![
            rm::Assignment {
                driver: 11,
                requests: vec![7],
                sequence: rm::Assignment::SINGLE,
                pickup_s: 30.0,
                detour_s: 0.0,
            },
            rm::Assignment {
                driver: 12,
                requests: vec![8, 9],
                sequence: rm::Assignment::FIRST_DROPPED_FIRST,
                pickup_s: 40.0,
                detour_s: 12.0,
            },
        ],
        f_pick_s: 70.0,
        f_detour_s: 12.0,
        solve_time_s: 0.001,
        part: 1,
        parts: 3,
    };
    // One assembler across all mutants, as the world keeps one: part numbers, counts and
    // totals of every kind reach it (the unmutated sample is part 1 of 3 after a part 0).
    let mut tick_parts = ridematch::protocol::parts::Assembler::new(
        1,
        ridematch::sim::batch::MAX_BATCH_SIDE,
        ridematch::protocol::parts::Order::Any,
    );
    results.push((
        "Assignments",
        fuzz(6, &assignments, |m| {
            let mut first = m.clone();
            first.part = 0;
            let _ = tick_parts.push(first);
            let _ = tick_parts.push(m.clone());
            for a in &m.assignments {
                let _ = wire::parse_assignment(Mode::Hailing, a);
                let _ = wire::parse_assignment(Mode::Pooling, a);
            }
        }),
    ));
    let decision = rm::MatchDecision {
        stamp: stamp(5),
        tick: 5,
        r#match: true,
        policy: "fixed:30".into(),
        ..Default::default()
    };
    results.push((
        "MatchDecision",
        fuzz(7, &decision, |m| {
            let _ = wire::tick_of_stamp(&m.stamp);
        }),
    ));
    let progress = rm::Progress {
        stamp: stamp(0),
        node: "/match_maker".into(),
        role: rm::Progress::ROLE_MATCH_MAKER,
        kind: rm::Progress::JOINED,
        episode: 42,
        tick: 0,
    };
    results.push((
        "Progress",
        fuzz(8, &progress, |m| {
            let mut owners = Owners::of_world(42);
            let _ = owners.progress(owner, &m);
            let _ = owners.progress(Participant([3; 12]), &m);
        }),
    ));
    #[cfg(feature = "ros")]
    {
        let batch = rm::MatchBatchRequest {
            mode: "pooling".into(),
            speed_mps: 11.1,
            min_ddr: 0.5,
            pickup_cost: "per-rider".into(),
            requests: vec![
                request.clone(),
                wire::request_msg(net, &ridematch::sim::demand::RequestSpec { id: 8, ..spec }),
            ],
            drivers: vec![driver.clone()],
            ..Default::default()
        };
        // Through the parts protocol first, as the matcher node takes a call.
        let mut server = ridematch::protocol::parts::BatchServer::new(
            ridematch::ros::matcher::MAX_POOL,
            ridematch::protocol::parts::NETWORK_SAMPLE_BYTES,
        );
        results.push((
            "MatchBatchRequest",
            fuzz(9, &batch, |m| {
                if let Ok(ridematch::protocol::parts::Serve::Solve(pool)) =
                    server.receive(m.clone())
                {
                    if let Ok(answer) = ridematch::ros::matcher::solve(net, &pool) {
                        let _ = server.answer(pool.batch, answer);
                    }
                }
                let _ = ridematch::ros::matcher::solve(net, &m);
            }),
        ));
    }
    for (name, (ok, refused)) in &results {
        eprintln!("{name}: {ok} mutants decoded and validated, {refused} refused by the decoder");
        assert!(
            *ok > 0 && *refused > 0,
            "{name}: {ok} decoded, {refused} refused"
        );
    }
}
