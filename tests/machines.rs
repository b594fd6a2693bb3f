//! The node state machines (`ridematch::machine`) wired together in memory, without DDS: the
//! world's outputs go to the match-maker, its calls to the matcher's `solve`, its outputs back to
//! the world, with invented senders and an invented clock. Lockstep must equal the in-process
//! episode; wall pacing must count what comes late and never wait. The recorder machine writes
//! real bag files, which must evaluate to the in-process episode.

mod common;

use ridematch::bag::BagWriter;
use ridematch::data::RoadData;
use ridematch::eval::experiment::run_episode;
use ridematch::machine::demand_generator::{self, Clock, DemandGenerator};
use ridematch::machine::match_maker::{self, MatchMaker};
use ridematch::machine::matcher::solve;
use ridematch::machine::recorder::{self, Recorder, Sample};
use ridematch::matching::Mode;
use ridematch::policy::PolicySpec;
use ridematch::protocol::msgs::ridematch_msgs as rm;
use ridematch::protocol::wire::Participant;
use ridematch::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use std::time::{Duration, Instant};

const WORLD: Participant = Participant([1; 12]);
const MATCH_MAKER: Participant = Participant([2; 12]);
const STRANGER: Participant = Participant([9; 12]);

/// The `paper` scenario, shortened as the ROS tests shorten it.
fn setup(mode: Mode, duration_s: u32, warmup_s: u32) -> Setup {
    let (data, _) = common::manhattan();
    let mut scenario = ScenarioSpec::load("paper", &common::data_dir()).unwrap();
    scenario.duration_s = duration_s;
    scenario.warmup_s = warmup_s;
    scenario.drain = true;
    Setup::from_spec(data, scenario.clone(), scenario.world(Some(mode))).unwrap()
}

fn seed(k: u64) -> u64 {
    episode_seed(SeedPurpose::Evaluation, 1, k)
}

fn in_process(setup: &Setup, seed: u64, policy: &str) -> ridematch::sim::metrics::EpisodeMetrics {
    let spec = PolicySpec::parse(policy, setup.world.params.mode, &common::data_dir()).unwrap();
    run_episode(setup, setup.scenario(seed), seed, spec.build().as_mut()).unwrap()
}

fn match_maker(policy: &str) -> MatchMaker {
    MatchMaker::new(
        match_maker::Config {
            policy: policy.into(),
            sample: false,
            data_dir: common::data_dir(),
            node: "/match_maker".into(),
            idle_timeout: Duration::from_secs(30),
        },
        RoadData::load(&common::data_dir()).unwrap(),
    )
}

fn world(setup: &Setup, seed: u64, clock: Clock) -> DemandGenerator {
    world_with(setup, seed, clock, false)
}

fn world_with(setup: &Setup, seed: u64, clock: Clock, with_recorder: bool) -> DemandGenerator {
    DemandGenerator::new(
        setup,
        demand_generator::Config {
            run_id: format!("test-{seed}"),
            seed,
            with_recorder,
            clock,
            join_timeout: Duration::from_secs(5),
            decision_timeout: Duration::from_secs(5),
        },
    )
}

/// The `Episode` among a world's outputs.
fn episode_in(out: &[demand_generator::Output]) -> rm::Episode {
    out.iter()
        .find_map(|o| match o {
            demand_generator::Output::Episode(e) => Some(e.clone()),
            _ => None,
        })
        .expect("the world published its episode")
}

/// One world output reaches the match-maker (`me`: its participant, when it knows it), as sent
/// by `from`.
fn deliver(
    mm: &mut MatchMaker,
    o: demand_generator::Output,
    from: Participant,
    me: Option<Participant>,
) {
    match o {
        demand_generator::Output::Episode(e) => mm.on_episode(Ok((e, from))).unwrap(),
        demand_generator::Output::Request(r) => mm.on_request(Ok((r, from))).unwrap(),
        demand_generator::Output::DriverState(d) => mm.on_driver(Ok((d, from))).unwrap(),
        demand_generator::Output::Event(e) => mm.on_event(Ok((e, from))).unwrap(),
        demand_generator::Output::Tick(t) => mm.on_tick(Ok((t, from))).unwrap(),
        demand_generator::Output::Snapshot(snap) => mm.on_snapshot(Ok((snap, from)), me).unwrap(),
        demand_generator::Output::Clock(_)
        | demand_generator::Output::Counters(_)
        | demand_generator::Output::AppliedDecision { .. } => {}
    }
}

/// Everything the world published goes to the match-maker, as sent by `from`.
fn to_match_maker(w: &mut DemandGenerator, mm: &mut MatchMaker, from: Participant) {
    for o in w.take_output() {
        deliver(mm, o, from, None);
    }
    mm.step().unwrap();
}

/// What the match-maker sends the world, with its calls answered by the matcher on the way.
fn match_maker_output(mm: &mut MatchMaker, setup: &Setup) -> Vec<match_maker::Output> {
    let mut sent = Vec::new();
    loop {
        let out = mm.take_output();
        if out.is_empty() {
            return sent;
        }
        for o in out {
            match o {
                match_maker::Output::Call { pool, .. } => mm
                    .on_answer(Some(solve(&setup.net, &pool).unwrap()))
                    .unwrap(),
                o => sent.push(o),
            }
        }
    }
}

/// The match-maker's messages arrive at the world at `now`, as sent by `from`; the number of
/// episodes that ended on the match-maker's side.
fn to_world(
    sent: Vec<match_maker::Output>,
    w: &mut DemandGenerator,
    from: Participant,
    now: Instant,
) -> usize {
    let mut ended = 0;
    for o in sent {
        match o {
            match_maker::Output::Join { progress, .. }
            | match_maker::Output::Done(progress)
            | match_maker::Output::Progress(progress) => {
                w.on_progress(Ok((progress, from)), now).unwrap()
            }
            match_maker::Output::Assignments(a) => w.on_assignments(Ok((a, from)), now).unwrap(),
            match_maker::Output::Decision(d) => w.on_decision(Ok((d, from)), now).unwrap(),
            match_maker::Output::Ended(_) => ended += 1,
            match_maker::Output::Counters(_) | match_maker::Output::Call { .. } => {}
        }
    }
    ended
}

/// Starts the episode and lets the match-maker join it; the time it started.
fn start_and_join(setup: &Setup, w: &mut DemandGenerator, mm: &mut MatchMaker) -> Instant {
    let t0 = Instant::now();
    w.start(setup, t0);
    to_match_maker(w, mm, WORLD);
    let joins = match_maker_output(mm, setup);
    to_world(joins, w, MATCH_MAKER, t0);
    t0
}

/// One lockstep episode between `w` and `mm`, delivered at once.
fn lockstep(setup: &Setup, w: &mut DemandGenerator, mm: &mut MatchMaker) {
    let now = Instant::now();
    w.start(setup, now);
    let mut idle_rounds = 0;
    while !w.is_finished() {
        to_match_maker(w, mm, WORLD);
        let sent = match_maker_output(mm, setup);
        let quiet = sent.is_empty();
        to_world(sent, w, MATCH_MAKER, now);
        idle_rounds = if quiet { idle_rounds + 1 } else { 0 };
        assert!(idle_rounds < 3, "stuck at tick {}", w.tick());
    }
}

#[test]
fn lockstep_machines_in_memory_equal_in_process_in_both_modes() {
    for (mode, policy) in [
        (Mode::Hailing, "fixed:30"),
        (Mode::Pooling, "first-dispatch"),
    ] {
        let setup = setup(mode, 300, 60);
        let mut w = world(&setup, seed(0), Clock::Lockstep);
        let mut mm = match_maker(policy);
        lockstep(&setup, &mut w, &mut mm);
        let out = w.outcome();
        assert_eq!(out.metrics, in_process(&setup, seed(0), policy), "{mode:?}");
        assert_eq!(out.counters.rejected_total(), 0, "{:?}", out.counters);
        assert!(out.metrics.served > 0);
    }
}

#[test]
fn one_match_maker_serves_episode_after_episode_and_each_equals_in_process() {
    let setup = setup(Mode::Hailing, 200, 30);
    let mut mm = match_maker("fixed:20");
    for k in 0..3 {
        let mut w = world(&setup, seed(k), Clock::Lockstep);
        lockstep(&setup, &mut w, &mut mm);
        assert!(
            !mm.in_episode(),
            "episode {k} ended for the match-maker too"
        );
        assert_eq!(
            w.outcome().metrics,
            in_process(&setup, seed(k), "fixed:20"),
            "episode {k}"
        );
    }
    assert_eq!(mm.journal().counters.rejected_total(), 0);
}

#[test]
fn wall_pacing_with_a_prompt_match_maker_equals_in_process_and_keeps_time() {
    let setup = setup(Mode::Hailing, 120, 20);
    let factor = 10.0;
    let mut w = world(&setup, seed(0), Clock::Wall { factor });
    let mut mm = match_maker("fixed:15");
    let t0 = start_and_join(&setup, &mut w, &mut mm);
    // Time moves in steps of a tenth of a tick; the world must not run ahead of it.
    let step = Duration::from_secs_f64(0.1 / factor);
    let mut now = t0;
    while !w.is_finished() {
        to_match_maker(&mut w, &mut mm, WORLD);
        let sent = match_maker_output(&mut mm, &setup);
        to_world(sent, &mut w, MATCH_MAKER, now);
        now += step;
        w.on_time(now).unwrap();
        let due = ((now - t0).as_secs_f64() * factor).floor() as u32;
        assert!(w.tick() <= due + 1, "tick {} at {:?}", w.tick(), now - t0);
    }
    let out = w.outcome();
    assert_eq!(out.metrics, in_process(&setup, seed(0), "fixed:15"));
    assert!(!out.counters.handled.contains_key("decisions_missed"));
    // The episode took its ticks' time: ticks / factor wall seconds.
    let ticks = out.metrics.ticks as f64;
    assert!((now - t0).as_secs_f64() >= (ticks - 1.0) / factor);
}

#[test]
fn wall_pacing_never_waits_for_a_late_match_maker_and_counts_what_came_late() {
    let setup = setup(Mode::Hailing, 200, 20);
    let factor = 1.0;
    let mut w = world(&setup, seed(0), Clock::Wall { factor });
    let mut mm = match_maker("fixed:10");
    let t0 = start_and_join(&setup, &mut w, &mut mm);
    // Everything the match-maker says reaches the world one whole tick later.
    let mut in_flight: Vec<match_maker::Output> = Vec::new();
    let mut now = t0;
    while !w.is_finished() {
        to_match_maker(&mut w, &mut mm, WORLD);
        to_world(std::mem::take(&mut in_flight), &mut w, MATCH_MAKER, now);
        in_flight = match_maker_output(&mut mm, &setup);
        now += Duration::from_secs_f64(1.0 / factor);
        w.on_time(now).unwrap();
    }
    let out = w.outcome();
    let handled = |k: &str| out.counters.handled.get(k).copied().unwrap_or(0);
    // Every decided tick missed its own end, and each decision then came late.
    let window_ticks = out.metrics.ticks as u64;
    assert!(
        handled("decisions_missed") >= window_ticks - 1,
        "{:?}",
        out.counters
    );
    assert!(
        handled("late_decisions") >= window_ticks - 2,
        "{:?}",
        out.counters
    );
    assert_eq!(handled("decisions"), 0, "{:?}", out.counters);
    // The late batches were applied at the next tick: requests were served all the same.
    assert!(handled("late_batches") > 0, "{:?}", out.counters);
    assert!(out.metrics.served > 0);
    assert!(out.applied.iter().any(|(_, list)| !list.is_empty()));
}

#[test]
fn wall_pacing_runs_the_episode_to_its_end_without_any_decision() {
    let setup = setup(Mode::Hailing, 60, 10);
    let mut w = world(&setup, seed(0), Clock::Wall { factor: 100.0 });
    let mut mm = match_maker("fixed:10");
    let t0 = start_and_join(&setup, &mut w, &mut mm);
    // From here on the match-maker is silent (it died); the world keeps its pace.
    let mut now = t0;
    while !w.is_finished() {
        w.take_output();
        now += Duration::from_millis(10);
        w.on_time(now).unwrap();
    }
    let out = w.outcome();
    let window = out.metrics.ticks as u64;
    assert_eq!(out.counters.handled["decisions_missed"], window);
    assert_eq!(out.metrics.served, 0, "nobody matched the scored requests");
}

#[test]
fn a_stale_tick_is_skipped_by_a_match_maker_behind_a_paced_world() {
    let setup = setup(Mode::Hailing, 60, 5);
    let mut w = world(&setup, seed(0), Clock::Wall { factor: 1.0 });
    let mut mm = match_maker("fixed:10");
    let t0 = start_and_join(&setup, &mut w, &mut mm);
    // Run the warm-up and two window ticks before the match-maker hears anything more.
    for s in 1..=7 {
        w.on_time(t0 + Duration::from_secs(s)).unwrap();
    }
    to_match_maker(&mut w, &mut mm, WORLD);
    let sent = match_maker_output(&mut mm, &setup);
    let decisions: Vec<u32> = sent
        .iter()
        .filter_map(|o| match o {
            match_maker::Output::Decision(d) => Some(d.tick),
            _ => None,
        })
        .collect();
    assert_eq!(decisions, vec![w.tick()], "only the newest tick is decided");
    assert!(mm.journal().counters.handled["ticks_skipped"] >= 1);
}

#[test]
fn the_world_obeys_only_its_match_maker_and_only_for_the_tick_it_runs() {
    let setup = setup(Mode::Hailing, 60, 0);
    let mut w = world(&setup, seed(0), Clock::Lockstep);
    let mut mm = match_maker("fixed:10");
    let now = Instant::now();
    w.start(&setup, now);
    to_match_maker(&mut w, &mut mm, WORLD);
    let joins = match_maker_output(&mut mm, &setup);
    to_world(joins, &mut w, MATCH_MAKER, now);
    to_match_maker(&mut w, &mut mm, WORLD);
    let sent = match_maker_output(&mut mm, &setup);
    // A stranger's copy of the same decision, and a decision for a later tick: both refused.
    for o in &sent {
        if let match_maker::Output::Decision(d) = o {
            w.on_decision(Ok((d.clone(), STRANGER)), now).unwrap();
            let mut future = d.clone();
            future.tick += 5;
            w.on_decision(Ok((future, MATCH_MAKER)), now).unwrap();
        }
    }
    assert_eq!(w.tick(), 0, "nothing a stranger sends moves the world");
    let rejected = &w.journal().counters.rejected;
    assert_eq!(rejected["foreign_participant"], 1, "{rejected:?}");
    assert_eq!(rejected["future_tick"], 1, "{rejected:?}");
    to_world(sent, &mut w, MATCH_MAKER, now);
    assert_eq!(w.tick(), 1, "the match-maker's decision ends tick 0");
    // And the match-maker takes world samples from the episode's world only.
    mm.on_tick(Ok((
        rm::WorldTick {
            tick: 1,
            done: true,
            ..Default::default()
        },
        STRANGER,
    )))
    .unwrap();
    assert!(mm.in_episode(), "a stranger's `done` ends nothing");
}

/// kill -9 of the match-maker at tick `die_at` of a lockstep episode, and a new one started: it
/// gets the episode (transient local), says JOINED until the world, once the old one has been
/// silent for REJOIN_AFTER, takes it and sends it the snapshot of the tick being decided. The
/// episode then equals the uninterrupted in-process one. With `world_heals` the world also
/// replaces its participant right then (a handover that waits for the dead match-maker's
/// RESUMED until the new one takes over).
fn restarted_match_maker_episode(mode: Mode, policy: &str, die_at: u32, world_heals: bool) {
    const RESTARTED: Participant = Participant([3; 12]);
    const NEW_WORLD: Participant = Participant([5; 12]);
    let setup = setup(mode, 300, 60);
    let mut w = world(&setup, seed(0), Clock::Lockstep);
    let mut mm = match_maker(policy);
    let t0 = Instant::now();
    w.start(&setup, t0);
    let out = w.take_output();
    let episode = episode_in(&out);
    mm.on_episode(Ok((episode.clone(), WORLD))).unwrap();
    let sent = match_maker_output(&mut mm, &setup);
    to_world(sent, &mut w, MATCH_MAKER, t0);
    while w.tick() < die_at {
        to_match_maker(&mut w, &mut mm, WORLD);
        let sent = match_maker_output(&mut mm, &setup);
        to_world(sent, &mut w, MATCH_MAKER, t0);
    }
    // The world published tick `die_at`; the match-maker dies before it decides.
    drop(mm);
    w.take_output();
    let mut mm = match_maker(policy);
    let (episode, world_is) = if world_heals {
        w.handover(t0);
        let [demand_generator::Output::Episode(handover)] = &w.take_output()[..] else {
            panic!("a handover publishes the episode first");
        };
        assert!(w.is_resuming());
        (handover.clone(), NEW_WORLD)
    } else {
        (episode, WORLD)
    };
    mm.on_episode(Ok((episode, world_is))).unwrap();
    let mut now = t0;
    let mut rounds = 0;
    while !w.is_finished() {
        now += Duration::from_millis(250);
        mm.on_time(now);
        w.on_time(now).unwrap();
        to_match_maker(&mut w, &mut mm, world_is);
        let sent = match_maker_output(&mut mm, &setup);
        to_world(sent, &mut w, RESTARTED, now);
        rounds += 1;
        assert!(rounds < 100_000, "stuck at tick {}", w.tick());
    }
    assert!(!w.is_resuming());
    let taken = now - t0;
    let out = w.outcome();
    assert_eq!(
        out.counters.handled["match_maker_rejoined"], 1,
        "{:?}",
        out.counters
    );
    assert!(
        taken >= Duration::from_millis(1500),
        "took over only after the silence"
    );
    assert_eq!(
        out.metrics,
        in_process(&setup, seed(0), policy),
        "{mode:?} {policy}: the restarted episode equals the uninterrupted one"
    );
    assert_eq!(mm.journal().counters.handled["snapshots"], 1);
}

#[test]
fn a_restarted_match_maker_takes_over_from_the_snapshot_and_the_episode_equals_in_process() {
    restarted_match_maker_episode(Mode::Hailing, "fixed:30", 150, false);
    restarted_match_maker_episode(Mode::Pooling, "rule", 200, false);
}

#[test]
fn a_world_handover_that_waits_for_a_dead_match_maker_ends_when_a_new_one_takes_over() {
    restarted_match_maker_episode(Mode::Hailing, "fixed:30", 150, true);
    restarted_match_maker_episode(Mode::Pooling, "rule", 200, true);
}

/// A recorder's progress report.
fn recorder_progress(kind: u8, episode: u64, tick: u32) -> rm::Progress {
    rm::Progress {
        stamp: ridematch::protocol::msgs::stamp(tick),
        node: "/recorder".into(),
        role: rm::Progress::ROLE_RECORDER,
        kind,
        episode,
        tick,
    }
}

#[test]
fn a_restarted_recorder_takes_over_after_the_silence_and_the_world_resumes_where_it_held() {
    const RECORDER: Participant = Participant([4; 12]);
    const RESTARTED: Participant = Participant([5; 12]);
    let setup = setup(Mode::Hailing, 300, 60);
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let mut mm = match_maker("fixed:30");
    let t0 = start_and_join(&setup, &mut w, &mut mm);
    let nonce = w.nonce();
    let holds = |w: &mut DemandGenerator, from, now| {
        let t = w.tick();
        w.on_progress(
            Ok((recorder_progress(rm::Progress::HOLDS, nonce, t), from)),
            now,
        )
        .unwrap()
    };
    w.on_progress(
        Ok((recorder_progress(rm::Progress::JOINED, nonce, 0), RECORDER)),
        t0,
    )
    .unwrap();
    // The first recorder keeps up to tick 100, then dies: the world holds 8 ticks later.
    let mut rounds = 0;
    loop {
        to_match_maker(&mut w, &mut mm, WORLD);
        let sent = match_maker_output(&mut mm, &setup);
        let quiet = sent.is_empty();
        to_world(sent, &mut w, MATCH_MAKER, t0);
        if w.tick() <= 100 {
            holds(&mut w, RECORDER, t0);
        } else if quiet {
            break;
        }
        rounds += 1;
        assert!(rounds < 10_000);
    }
    let held_at = w.tick();
    assert!((101..=109).contains(&held_at), "held at {held_at}");
    // A new recorder too soon is refused: the old one might only be slow.
    let soon = t0 + Duration::from_millis(500);
    w.on_progress(
        Ok((recorder_progress(rm::Progress::JOINED, nonce, 0), RESTARTED)),
        soon,
    )
    .unwrap();
    assert_eq!(w.tick(), held_at);
    assert!(!w
        .take_output()
        .iter()
        .any(|o| matches!(o, demand_generator::Output::Snapshot(_))));
    // After the silence it takes over; the snapshot names it, at the tick the world went on from.
    let later = t0 + Duration::from_millis(1600);
    w.on_progress(
        Ok((recorder_progress(rm::Progress::JOINED, nonce, 0), RESTARTED)),
        later,
    )
    .unwrap();
    let out = w.take_output();
    let snapshot = out
        .iter()
        .find_map(|o| match o {
            demand_generator::Output::Snapshot(s) => Some(s.clone()),
            _ => None,
        })
        .expect("a snapshot for the new recorder");
    assert_eq!(snapshot.recorder, RESTARTED.0);
    assert_eq!(snapshot.match_maker, MATCH_MAKER.0);
    assert!(
        snapshot.tick >= held_at - 1 && snapshot.tick <= held_at + 1,
        "{}",
        snapshot.tick
    );
    let ticks_of_snapshot = out
        .iter()
        .filter(|o| matches!(o, demand_generator::Output::Tick(t) if t.tick == snapshot.tick))
        .count();
    assert!(ticks_of_snapshot <= 1, "no tick again for a recorder");
    // Replay what the world published to the match-maker (it ignores the snapshot: it is synced).
    for o in out {
        deliver(&mut mm, o, WORLD, Some(MATCH_MAKER));
    }
    mm.step().unwrap();
    // The old recorder's late reports no longer count; the new one's do.
    let mut rounds = 0;
    while !w.is_finished() {
        to_match_maker(&mut w, &mut mm, WORLD);
        let sent = match_maker_output(&mut mm, &setup);
        to_world(sent, &mut w, MATCH_MAKER, later);
        holds(&mut w, RECORDER, later);
        holds(&mut w, RESTARTED, later);
        rounds += 1;
        assert!(rounds < 10_000, "stuck at tick {}", w.tick());
    }
    let out = w.outcome();
    assert_eq!(
        out.counters.handled["recorder_rejoined"], 1,
        "{:?}",
        out.counters
    );
    assert!(
        out.counters.rejected_total() > 0,
        "the old recorder's reports are refused"
    );
    assert_eq!(out.metrics, in_process(&setup, seed(0), "fixed:30"));
}

/// A recorder machine with its bag: what the shell does with its outputs, on files in `dir`.
struct RecorderUnderTest {
    rec: Recorder,
    dir: std::path::PathBuf,
    bag: Option<BagWriter>,
    /// Its progress reports, to deliver to the world.
    reports: Vec<rm::Progress>,
    complete: Option<(rm::Progress, ridematch::protocol::wire::Counters)>,
    gaps: Vec<(u32, u32)>,
    /// Stepped once a round, after all of the round's samples (as the node's driver takes every
    /// sample at hand first), instead of after each.
    batched: bool,
}

impl RecorderUnderTest {
    fn new(participant: Participant, dir: &std::path::Path) -> Self {
        RecorderUnderTest {
            rec: Recorder::new(recorder::Config {
                node: "/recorder".into(),
                participant,
                idle_timeout: Duration::from_secs(30),
            }),
            dir: dir.to_path_buf(),
            bag: None,
            reports: Vec::new(),
            complete: None,
            gaps: Vec::new(),
            batched: false,
        }
    }

    /// Steps the machine at `now` and carries out what it asks for.
    fn step(&mut self, now: Instant) {
        self.rec.step(now, 0).unwrap();
        loop {
            let out = self.rec.take_output();
            if out.is_empty() {
                return;
            }
            for o in out {
                match o {
                    recorder::Output::Open(e) => {
                        let earlier =
                            ridematch::eval::replay::continuable_bag(&self.dir, e.nonce).unwrap();
                        let mut bag =
                            BagWriter::for_recording(&self.dir, earlier.is_some()).unwrap();
                        // Chunks close at the recorder's HOLDS only: what a kill loses is fixed.
                        bag.flush_interval = Duration::from_secs(3600);
                        self.bag = Some(bag);
                        self.rec.on_bag(earlier, now, 0).unwrap();
                    }
                    recorder::Output::Join { progress, .. }
                    | recorder::Output::Progress(progress) => self.reports.push(progress),
                    recorder::Output::Write {
                        channel,
                        sim_ns,
                        wall_ns,
                        data,
                    } => self
                        .bag
                        .as_mut()
                        .unwrap()
                        .write(channel, sim_ns, wall_ns, &data)
                        .unwrap(),
                    recorder::Output::Flush => self.bag.as_mut().unwrap().flush().unwrap(),
                    recorder::Output::Gap { first, last } => {
                        self.gaps.push((first, last));
                        self.bag.as_mut().unwrap().record_gap(first, last).unwrap()
                    }
                    recorder::Output::Complete { last, counters } => {
                        self.bag.take().unwrap().finish().unwrap();
                        self.reports.push(last.clone());
                        self.complete = Some((last, counters));
                    }
                }
            }
        }
    }

    /// One world output, as the world sent it (`published` says its sequence number).
    fn world(&mut self, o: &demand_generator::Output, now: Instant) {
        let seq = published(o, WORLD);
        self.world_from(o, WORLD, now, seq)
    }

    /// One world output, as sent by the participant `from` with writer sequence number `seq`.
    fn world_from(
        &mut self,
        o: &demand_generator::Output,
        from: Participant,
        now: Instant,
        seq: Option<u64>,
    ) {
        let sample = |s| Ok((s, from));
        match o.clone() {
            demand_generator::Output::Episode(e) => self.rec.on_episode(Ok((e, from))).unwrap(),
            demand_generator::Output::Request(r) => {
                self.rec.on_sample(sample(Sample::Requests(r)), seq, 0)
            }
            demand_generator::Output::DriverState(d) => {
                self.rec.on_sample(sample(Sample::Drivers(d)), seq, 0)
            }
            demand_generator::Output::Event(e) => {
                self.rec.on_sample(sample(Sample::Events(e)), seq, 0)
            }
            demand_generator::Output::Tick(t) => {
                self.rec.on_sample(sample(Sample::Tick(t)), None, 0)
            }
            demand_generator::Output::Clock(c) => {
                self.rec.on_sample(sample(Sample::Clock(c)), None, 0)
            }
            demand_generator::Output::Snapshot(s) => self.rec.on_snapshot(Ok((s, from))),
            demand_generator::Output::AppliedDecision { decision, batch } => {
                self.rec
                    .on_sample(sample(Sample::AppliedDecision(decision)), None, 0);
                for part in batch {
                    self.rec
                        .on_sample(sample(Sample::AppliedAssignments(part)), None, 0);
                }
            }
            demand_generator::Output::Counters(_) => return,
        }
        if !self.batched {
            self.step(now);
        }
    }

    /// One match-maker output, as sent by the match-maker.
    fn match_maker(&mut self, o: &match_maker::Output, now: Instant) {
        self.match_maker_from(o, MATCH_MAKER, now)
    }

    /// One match-maker output, as sent by the match-maker of participant `from`.
    fn match_maker_from(&mut self, o: &match_maker::Output, from: Participant, now: Instant) {
        match o.clone() {
            match_maker::Output::Join { progress, .. }
            | match_maker::Output::Done(progress)
            | match_maker::Output::Progress(progress) => self.rec.on_progress(Ok((progress, from))),
            match_maker::Output::Decision(d) => {
                self.rec
                    .on_sample(Ok((Sample::Decisions(d), from)), None, 0)
            }
            match_maker::Output::Assignments(a) => {
                self.rec
                    .on_sample(Ok((Sample::Assignments(a), from)), None, 0)
            }
            _ => return,
        }
        if !self.batched {
            self.step(now);
        }
    }

    /// Its reports reach the world, as sent by `me`.
    fn report_to(&mut self, w: &mut DemandGenerator, me: Participant, now: Instant) {
        for p in self.reports.drain(..) {
            w.on_progress(Ok((p, me)), now).unwrap();
        }
    }
}

thread_local! {
    /// What each world participant published so far, by topic: DDS numbers a writer's samples
    /// 1, 2, … (the recorder places a sample in the world's stream by it).
    static PUBLISHED: std::cell::RefCell<std::collections::HashMap<(Participant, &'static str), u64>> =
        Default::default();
}

/// The writer sequence number of world output `o` published by `from` (requests, driver
/// states and events; `None` for the rest). Call once per publication.
fn published(o: &demand_generator::Output, from: Participant) -> Option<u64> {
    let topic = match o {
        demand_generator::Output::Request(_) => "requests",
        demand_generator::Output::DriverState(_) => "driver_states",
        demand_generator::Output::Event(_) => "events",
        _ => return None,
    };
    PUBLISHED.with(|p| {
        let mut p = p.borrow_mut();
        let n = p.entry((from, topic)).or_default();
        *n += 1;
        Some(*n)
    })
}

/// What the world's shell adds to a snapshot: the sequence numbers its writers reached.
fn stamp_snapshot(o: &mut demand_generator::Output, from: Participant) {
    if let demand_generator::Output::Snapshot(snap) = o {
        let last = |topic| PUBLISHED.with(|p| p.borrow().get(&(from, topic)).copied().unwrap_or(0));
        snap.requests_seq = last("requests");
        snap.driver_states_seq = last("driver_states");
        snap.events_seq = last("events");
    }
}

/// New participants: their writers number from 1 again.
fn fresh_participants() {
    PUBLISHED.with(|p| p.borrow_mut().clear());
}

/// One lockstep round: the world's output to the match-maker and the recorders, the
/// match-maker's to the world and the recorders, the recorders' reports to the world. Whether
/// anything was sent.
fn round(
    setup: &Setup,
    w: &mut DemandGenerator,
    mm: &mut MatchMaker,
    recorders: &mut [(&mut RecorderUnderTest, Participant)],
    now: Instant,
) -> bool {
    round_from(WORLD, setup, w, mm, recorders, now)
}

/// [`round`] with the world publishing from participant `world_from`.
fn round_from(
    world_from: Participant,
    setup: &Setup,
    w: &mut DemandGenerator,
    mm: &mut MatchMaker,
    recorders: &mut [(&mut RecorderUnderTest, Participant)],
    now: Instant,
) -> bool {
    let links = Links {
        world: world_from,
        match_maker: MATCH_MAKER,
        match_maker_reaches_recorders: true,
        worlds_copies: true,
    };
    round_over(links, setup, w, mm, recorders, now)
}

/// Who sends in a [`round_over`], and which of the match-maker's and the world's messages
/// reach the recorders.
#[derive(Clone, Copy)]
struct Links {
    world: Participant,
    match_maker: Participant,
    /// false: the match-maker's samples reach the world only (a reliable reader that missed one
    /// waits for a resend that a killed writer never sends).
    match_maker_reaches_recorders: bool,
    /// false: the world's copies of a replaced match-maker's decisions are lost too.
    worlds_copies: bool,
}

/// [`round`] over the given links.
fn round_over(
    links: Links,
    setup: &Setup,
    w: &mut DemandGenerator,
    mm: &mut MatchMaker,
    recorders: &mut [(&mut RecorderUnderTest, Participant)],
    now: Instant,
) -> bool {
    let world_from = links.world;
    let out = w.take_output();
    let mut busy = !out.is_empty();
    for mut o in out {
        let seq = published(&o, world_from);
        stamp_snapshot(&mut o, world_from);
        let copy = matches!(o, demand_generator::Output::AppliedDecision { .. });
        if links.worlds_copies || !copy {
            for (r, _) in recorders.iter_mut() {
                r.world_from(&o, world_from, now, seq);
            }
        }
        deliver(mm, o, world_from, Some(links.match_maker));
    }
    mm.step().unwrap();
    let sent = match_maker_output(mm, setup);
    busy |= !sent.is_empty();
    if links.match_maker_reaches_recorders {
        for o in &sent {
            for (r, _) in recorders.iter_mut() {
                r.match_maker_from(o, links.match_maker, now);
            }
        }
    }
    to_world(sent, w, links.match_maker, now);
    for (r, _) in recorders.iter_mut().filter(|(r, _)| r.batched) {
        r.step(now);
    }
    for (r, me) in recorders.iter_mut() {
        busy |= !r.reports.is_empty();
        r.report_to(w, *me, now);
    }
    busy
}

/// The match-maker's decisions of two ticks reach the world and not the recorder, then the
/// match-maker is killed (a reliable reader that missed a sample waits for a resend a dead writer
/// never sends); a new one takes over. With the world's copies of what it applied
/// (`worlds_copies`), the bag is whole and equals the in-process episode; without them, the
/// recorder stays one tick short for ever and the world holds for it: the stall seen once in a
/// multi-process restart test.
fn replaced_match_maker_with_lost_decisions(policy: &str, worlds_copies: bool) -> Option<u64> {
    const RECORDER: Participant = Participant([4; 12]);
    const RESTARTED: Participant = Participant([3; 12]);
    let setup = setup(Mode::Hailing, 300, 60);
    fresh_participants();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bag");
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let mut mm = match_maker(policy);
    let mut r = RecorderUnderTest::new(RECORDER, &dir);
    let t0 = Instant::now();
    w.start(&setup, t0);
    let mut episode = None;
    for o in w.take_output() {
        r.world(&o, t0);
        if let demand_generator::Output::Episode(e) = &o {
            episode = Some(e.clone());
        }
        deliver(&mut mm, o, WORLD, Some(MATCH_MAKER));
    }
    let episode = episode.expect("the world publishes its episode first");
    let mut links = Links {
        world: WORLD,
        match_maker: MATCH_MAKER,
        match_maker_reaches_recorders: true,
        worlds_copies,
    };
    let mut rounds = 0;
    let mut step = |links: Links,
                    w: &mut DemandGenerator,
                    mm: &mut MatchMaker,
                    r: &mut RecorderUnderTest,
                    now| {
        round_over(links, &setup, w, mm, &mut [(r, RECORDER)], now);
        rounds += 1;
        assert!(rounds < 20_000, "stuck at tick {}", w.tick());
    };
    while w.tick() < 150 {
        step(links, &mut w, &mut mm, &mut r, t0);
    }
    links.match_maker_reaches_recorders = false;
    while w.tick() < 152 {
        step(links, &mut w, &mut mm, &mut r, t0);
    }
    let held = r.rec.confirmed().unwrap();
    assert!(held < 150, "the recorder lacks decisions: {held}");
    // kill -9 of the match-maker; the same command again.
    drop(mm);
    let mut mm = match_maker(policy);
    // The episode is latched: the new match-maker gets it at once.
    mm.on_episode(Ok((episode, WORLD))).unwrap();
    links.match_maker = RESTARTED;
    links.match_maker_reaches_recorders = true;
    let mut now = t0;
    let mut quiet = 0;
    while r.complete.is_none() && quiet < 200 {
        now += Duration::from_millis(250);
        mm.on_time(now);
        if let Err(e) = w.on_time(now) {
            // The world gives up on a recorder that stays behind.
            assert!(!worlds_copies, "{e}");
            assert!(
                e.to_string().contains("the recorder stopped at tick"),
                "{e}"
            );
            return None;
        }
        let tick = w.tick();
        step(links, &mut w, &mut mm, &mut r, now);
        quiet = if w.tick() == tick { quiet + 1 } else { 0 };
    }
    let (_, counters) = r.complete.take()?;
    assert!(w.is_finished());
    let expected = in_process(&setup, seed(0), policy);
    assert_eq!(w.outcome().metrics, expected);
    let rec = ridematch::eval::replay::Recording::from_bag(&dir).unwrap();
    assert!(rec.complete() && rec.gaps().is_empty());
    assert_eq!(rec.metrics().unwrap(), expected, "{policy}: the bag");
    assert_eq!(
        rec.decisions.len(),
        expected.ticks as usize,
        "every decision, once"
    );
    // Refused: only the new match-maker's JOINEDs before the world took it.
    assert!(
        counters
            .rejected
            .keys()
            .all(|k| *k == "foreign_participant"),
        "{counters:?}"
    );
    Some(counters.handled["applied_copies_taken"])
}

#[test]
fn a_replaced_match_makers_decisions_the_recorder_missed_come_from_the_world_and_the_bag_is_whole()
{
    // A batch every tick (decisions and assignments lost), and a decision every tick with a batch
    // every 30.
    for policy in ["fixed:1", "fixed:30"] {
        let taken = replaced_match_maker_with_lost_decisions(policy, true);
        let taken = taken.expect("the recorder completes the episode");
        assert!(taken >= 2, "{policy}: {taken} copies taken");
        assert_eq!(
            replaced_match_maker_with_lost_decisions(policy, false),
            None,
            "{policy}: without the world's copies the recorder never completes"
        );
    }
}

#[test]
fn a_recorder_in_memory_writes_bags_that_evaluate_to_the_in_process_episodes() {
    const RECORDER: Participant = Participant([4; 12]);
    let setup = setup(Mode::Hailing, 200, 30);
    let tmp = tempfile::tempdir().unwrap();
    let mut mm = match_maker("fixed:30");
    let mut r = RecorderUnderTest::new(RECORDER, &tmp.path().join("unused"));
    // Episode after episode, one bag each; the second stepped once a round, after all of its
    // samples.
    for k in 0..2 {
        let dir = tmp.path().join(format!("bag-{k}"));
        r.dir = dir.clone();
        r.batched = k == 1;
        let mut w = world_with(&setup, seed(k), Clock::Lockstep, true);
        let now = Instant::now();
        w.start(&setup, now);
        let mut rounds = 0;
        while r.complete.is_none() {
            round(&setup, &mut w, &mut mm, &mut [(&mut r, RECORDER)], now);
            rounds += 1;
            assert!(rounds < 10_000, "stuck at tick {}", w.tick());
        }
        assert!(w.is_finished());
        let (last, counters) = r.complete.take().unwrap();
        assert_eq!(last.kind, rm::Progress::HOLDS);
        assert_eq!(last.tick, w.tick());
        assert_eq!(counters.rejected_total(), 0, "{counters:?}");
        assert!(r.gaps.is_empty());
        assert!(!r.rec.in_episode(), "it waits for the next episode");
        let rec = ridematch::eval::replay::Recording::from_bag(&dir).unwrap();
        assert!(rec.complete() && rec.gaps().is_empty());
        assert_eq!(rec.episode().unwrap().nonce, w.nonce());
        let expected = in_process(&setup, seed(k), "fixed:30");
        assert_eq!(rec.metrics().unwrap(), expected, "episode {k}");
        assert_eq!(w.outcome().metrics, expected);
    }
}

#[test]
fn a_recorder_keeps_a_sample_of_a_writer_not_yet_known_and_refuses_a_strangers() {
    const RECORDER: Participant = Participant([4; 12]);
    let setup = setup(Mode::Hailing, 60, 0);
    let tmp = tempfile::tempdir().unwrap();
    let mut r = RecorderUnderTest::new(RECORDER, &tmp.path().join("bag"));
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let now = Instant::now();
    w.start(&setup, now);
    for o in &w.take_output() {
        r.world(o, now);
    }
    assert!(r.rec.in_episode());
    // A decision overtakes its match-maker's JOINED: it waits, and is written once it joined.
    let decision = rm::MatchDecision {
        stamp: ridematch::protocol::msgs::stamp(0),
        tick: 0,
        ..Default::default()
    };
    let messages = |r: &mut RecorderUnderTest| r.rec.journal().counters.handled["messages"];
    assert_eq!(messages(&mut r), 1, "the episode");
    r.rec.on_sample(
        Ok((Sample::Decisions(decision.clone()), MATCH_MAKER)),
        None,
        0,
    );
    r.step(now);
    assert_eq!(messages(&mut r), 1, "kept, not written");
    r.rec.on_progress(Ok((
        rm::Progress {
            stamp: ridematch::protocol::msgs::stamp(0),
            node: "/match_maker".into(),
            role: rm::Progress::ROLE_MATCH_MAKER,
            kind: rm::Progress::JOINED,
            episode: w.nonce(),
            tick: 0,
        },
        MATCH_MAKER,
    )));
    r.step(now);
    assert_eq!(messages(&mut r), 2, "written once its writer joined");
    // A stranger's decision and world sample are refused.
    r.rec
        .on_sample(Ok((Sample::Decisions(decision), STRANGER)), None, 0);
    r.rec
        .on_sample(Ok((Sample::Clock(Default::default()), STRANGER)), None, 0);
    r.step(now);
    assert_eq!(messages(&mut r), 2);
    let counters = r.rec.abandon();
    assert_eq!(counters.rejected_total(), 2, "{counters:?}");
    assert!(!r.rec.in_episode());
}

/// A recorder dies at tick 100 of an episode run with `policy`; the same command again continues
/// its bag once the world takes it.
fn restarted_recorder_episode(policy: &str) {
    const RECORDER: Participant = Participant([4; 12]);
    const RESTARTED: Participant = Participant([5; 12]);
    let setup = setup(Mode::Hailing, 300, 60);
    fresh_participants();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bag");
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let mut mm = match_maker(policy);
    let mut first = RecorderUnderTest::new(RECORDER, &dir);
    let t0 = Instant::now();
    w.start(&setup, t0);
    let episode = w
        .take_output()
        .into_iter()
        .inspect(|o| {
            first.world(o, t0);
            if let demand_generator::Output::Episode(e) = o {
                mm.on_episode(Ok((e.clone(), WORLD))).unwrap();
            }
        })
        .find_map(|o| match o {
            demand_generator::Output::Episode(e) => Some(e),
            _ => None,
        })
        .unwrap();
    // The first recorder records up to tick 100, then dies: its open file is cut off.
    let mut rounds = 0;
    while w.tick() <= 100 {
        round(&setup, &mut w, &mut mm, &mut [(&mut first, RECORDER)], t0);
        rounds += 1;
        assert!(rounds < 10_000, "stuck at tick {}", w.tick());
    }
    let held_by_first = first.rec.confirmed().unwrap();
    // kill -9: what was not flushed never reaches the file.
    std::mem::forget(first);
    while round(&setup, &mut w, &mut mm, &mut [], t0) {}
    let held_at = w.tick();
    assert!(
        held_at <= held_by_first + 9,
        "the world holds for its recorder"
    );
    // The same command again: the episode (transient-local) comes again, the bag is continued.
    let mut second = RecorderUnderTest::new(RESTARTED, &dir);
    let later = t0 + Duration::from_millis(1600);
    second.world(&demand_generator::Output::Episode(episode), later);
    assert!(second.rec.resyncing());
    assert_eq!(second.reports.len(), 1, "JOINED");
    // Not taken yet: it says JOINED again each second, and writes nothing meanwhile.
    second.step(later + Duration::from_millis(500));
    assert_eq!(second.reports.len(), 1);
    second.step(later + Duration::from_millis(1000));
    assert_eq!(second.reports.len(), 2);
    let again = later + Duration::from_millis(1000);
    second.report_to(&mut w, RESTARTED, again);
    let mut rounds = 0;
    while second.complete.is_none() {
        round(
            &setup,
            &mut w,
            &mut mm,
            &mut [(&mut second, RESTARTED)],
            again,
        );
        rounds += 1;
        assert!(rounds < 10_000, "stuck at tick {}", w.tick());
    }
    let (_, counters) = second.complete.take().unwrap();
    assert_eq!(counters.handled["rejoined"], 1, "{counters:?}");
    let rec = ridematch::eval::replay::Recording::from_bag(&dir).unwrap();
    assert!(rec.complete());
    assert_eq!(second.gaps.len(), 1);
    let (gap_first, gap_last) = second.gaps[0];
    assert!(
        gap_first <= held_by_first + 1,
        "{gap_first} {held_by_first}: flushed at a HOLDS"
    );
    assert!(
        (held_at - 1..=held_at + 1).contains(&gap_last),
        "{gap_last} {held_at}"
    );
    assert_eq!(
        rec.gaps(),
        second.gaps,
        "the bag lacks just the gap's ticks"
    );
    assert_eq!(w.outcome().metrics, in_process(&setup, seed(0), policy));
}

#[test]
fn a_restarted_recorder_continues_the_bag_after_the_world_takes_it_and_the_gap_is_recorded() {
    restarted_recorder_episode("fixed:30");
    // A batch every tick: the batch of the snapshot's tick reaches the world after the snapshot
    // (its MATCHED events and EN_ROUTE states are stamped with that tick, yet are new).
    restarted_recorder_episode("fixed:1");
}

#[test]
fn a_restarted_recorder_that_is_never_taken_gives_up_with_the_reason() {
    const RECORDER: Participant = Participant([4; 12]);
    let setup = setup(Mode::Hailing, 60, 0);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bag");
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let t0 = Instant::now();
    w.start(&setup, t0);
    let out = w.take_output();
    // A bag of the episode with tick 0 in it, as a recorder left it.
    let mut first = RecorderUnderTest::new(RECORDER, &dir);
    for o in &out {
        first.world(o, t0);
    }
    first.bag.take().unwrap().finish().unwrap();
    let mut second = RecorderUnderTest::new(RECORDER, &dir);
    for o in &out {
        second.world(o, t0);
    }
    assert!(second.rec.resyncing());
    let err = second
        .rec
        .step(t0 + recorder::REJOIN_WAIT, 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("did not take this recorder"), "{err}");
}

/// What a world's dying participant took with it.
#[derive(Debug, Clone, Copy)]
enum Lost {
    /// The second half of what it published in one round (its peers got the first).
    HalfOfARound,
    /// The match-maker's decision and batch (the recorder got them; the world did not).
    TheDecision,
}

/// A world whose participant dies at tick `die_at` of a lockstep episode with a recorder,
/// losing `lost`, hands the episode over to a new participant: its match-maker and recorder take
/// the new one for the world (after two forgeries are refused), skip what it sends again that
/// they hold, and the episode and the bag equal the uninterrupted in-process run.
fn handed_over_episode(mode: Mode, policy: &str, die_at: u32, lost: Lost) {
    const RECORDER: Participant = Participant([4; 12]);
    const NEW_WORLD: Participant = Participant([5; 12]);
    let setup = setup(mode, 200, 30);
    fresh_participants();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bag");
    let mut mm = match_maker(policy);
    let mut r = RecorderUnderTest::new(RECORDER, &dir);
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let now = Instant::now();
    w.start(&setup, now);
    let mut rounds = 0;
    while w.tick() < die_at {
        round(&setup, &mut w, &mut mm, &mut [(&mut r, RECORDER)], now);
        rounds += 1;
        assert!(rounds < 10_000, "stuck at tick {}", w.tick());
    }
    match lost {
        Lost::HalfOfARound => {
            let out = w.take_output();
            assert!(
                out.len() >= 2,
                "tick {die_at} published {} samples",
                out.len()
            );
            for o in &out[..out.len() / 2] {
                r.world(o, now);
                deliver(&mut mm, o.clone(), WORLD, Some(MATCH_MAKER));
            }
            mm.step().unwrap();
            for o in match_maker_output(&mut mm, &setup) {
                r.match_maker(&o, now);
            }
        }
        Lost::TheDecision => {
            // Tick `die_at` reaches both peers whole; the decision reaches the recorder only.
            for o in w.take_output() {
                r.world(&o, now);
                deliver(&mut mm, o, WORLD, Some(MATCH_MAKER));
            }
            mm.step().unwrap();
            let sent = match_maker_output(&mut mm, &setup);
            assert!(
                sent.iter()
                    .any(|o| matches!(o, match_maker::Output::Decision(_))),
                "tick {die_at} is decided"
            );
            for o in &sent {
                r.match_maker(o, now);
            }
        }
    }
    r.report_to(&mut w, RECORDER, now);
    let at = w.tick();
    w.handover(now);
    let out = w.take_output();
    let [demand_generator::Output::Episode(handover)] = &out[..] else {
        panic!("a handover publishes the episode alone first: {out:?}");
    };
    assert_eq!(handover.handover, 1);
    assert_eq!(handover.handover_tick, at);
    assert!(w.is_resuming());
    // A stranger with the nonce but a made-up key, then with no key at all: both refused.
    let mut forged = handover.clone();
    forged.handover_key ^= 1;
    let mut keyless = handover.clone();
    keyless.handover_key = 0;
    for e in [forged, keyless] {
        r.world_from(
            &demand_generator::Output::Episode(e.clone()),
            STRANGER,
            now,
            None,
        );
        mm.on_episode(Ok((e, STRANGER))).unwrap();
    }
    assert!(
        r.reports.is_empty() && mm.take_output().is_empty(),
        "nobody answers a forgery"
    );
    // The world's new participant.
    r.world_from(
        &demand_generator::Output::Episode(handover.clone()),
        NEW_WORLD,
        now,
        None,
    );
    mm.on_episode(Ok((handover.clone(), NEW_WORLD))).unwrap();
    // A stranger's copy of the real handover, now that its key is spent: refused too.
    mm.on_episode(Ok((handover.clone(), STRANGER))).unwrap();
    r.world_from(
        &demand_generator::Output::Episode(handover.clone()),
        STRANGER,
        now,
        None,
    );
    let answers = match_maker_output(&mut mm, &setup);
    assert!(
        answers.iter().any(|o| matches!(o, match_maker::Output::Progress(p) if p.kind == rm::Progress::RESUMED && p.tick == 1)),
        "{answers:?}"
    );
    let resent = answers
        .iter()
        .any(|o| matches!(o, match_maker::Output::Decision(_)));
    assert_eq!(
        resent,
        matches!(lost, Lost::TheDecision),
        "the decision the world lacks is sent again"
    );
    for o in &answers {
        r.match_maker(o, now);
    }
    to_world(answers, &mut w, MATCH_MAKER, now);
    assert!(w.is_resuming(), "the recorder has not resumed yet");
    r.report_to(&mut w, RECORDER, now);
    assert!(!w.is_resuming());
    // Nothing was skipped yet: the world sends again only now that both resumed.
    let mut skipped = mm_handled(&mut mm, "replayed_duplicates");
    assert_eq!(skipped, 0);
    while r.complete.is_none() {
        round_from(
            NEW_WORLD,
            &setup,
            &mut w,
            &mut mm,
            &mut [(&mut r, RECORDER)],
            now,
        );
        rounds += 1;
        assert!(
            rounds < 20_000,
            "stuck at tick {} after the handover: match-maker at {} ({:?}), world {:?}, recorder {:?}",
            w.tick(),
            mm.next_tick(),
            mm.journal().counters,
            w.journal().counters,
            r.rec.journal().counters
        );
    }
    skipped = mm_handled(&mut mm, "replayed_duplicates");
    assert!(
        skipped > 0,
        "the match-maker skipped what the world sent again"
    );
    assert!(w.is_finished());
    let (_, counters) = r.complete.take().unwrap();
    assert_eq!(counters.handled["world_handovers"], 1, "{counters:?}");
    assert!(counters.handled["replayed_duplicates"] > 0, "{counters:?}");
    // Refused: the two forgeries and the copy of the spent handover.
    assert_eq!(counters.rejected_total(), 3, "{counters:?}");
    assert!(r.gaps.is_empty());
    let mmc = &mm.journal().counters;
    assert_eq!(mmc.rejected_total(), 3, "{mmc:?}");
    assert_eq!(mmc.handled["world_handovers"], 1);
    let rec = ridematch::eval::replay::Recording::from_bag(&dir).unwrap();
    assert!(rec.complete() && rec.gaps().is_empty());
    let expected = in_process(&setup, seed(0), policy);
    assert_eq!(
        rec.metrics().unwrap(),
        expected,
        "{mode:?} {lost:?}: the bag"
    );
    let out = w.outcome();
    assert_eq!(out.counters.handled["handovers"], 1);
    assert_eq!(out.metrics, expected, "{mode:?} {lost:?}: the episode");
    // The bag holds each message once, in order: topic by topic, the uninterrupted run's.
    let uninterrupted = tmp.path().join("uninterrupted");
    fresh_participants();
    let mut mm = match_maker(policy);
    let mut r = RecorderUnderTest::new(RECORDER, &uninterrupted);
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    w.start(&setup, now);
    while r.complete.is_none() {
        round(&setup, &mut w, &mut mm, &mut [(&mut r, RECORDER)], now);
    }
    let (got, want) = (per_topic(&dir), per_topic(&uninterrupted));
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (topic, want) in &want {
        let got = &got[topic];
        let first_difference = got.iter().zip(want).position(|(a, b)| a != b);
        assert!(
            got.len() == want.len() && first_difference.is_none(),
            "{mode:?} {lost:?}: {topic} holds {} messages, the uninterrupted bag {}; first difference at {first_difference:?}",
            got.len(),
            want.len()
        );
    }
}

/// A bag's messages, topic by topic in order (the episode's own aside: its nonce and lock are
/// drawn afresh each run; so is the matcher's measured solve time of a batch).
fn per_topic(bag: &std::path::Path) -> std::collections::BTreeMap<String, Vec<Vec<u8>>> {
    use ridematch::protocol::msgs::{cdr_decode, cdr_encode};
    let mut topics = std::collections::BTreeMap::<String, Vec<Vec<u8>>>::new();
    for m in ridematch::bag::read_bag(bag).unwrap().messages {
        let data = match m.topic.as_str() {
            "/ride/episode" => continue,
            "/match/assignments" => {
                let mut a: rm::Assignments = cdr_decode(&m.data).unwrap();
                a.solve_time_s = 0.0;
                cdr_encode(&a).unwrap()
            }
            _ => m.data,
        };
        topics.entry(m.topic).or_default().push(data);
    }
    topics
}

fn mm_handled(mm: &mut MatchMaker, what: &str) -> u64 {
    mm.journal()
        .counters
        .handled
        .get(what)
        .copied()
        .unwrap_or(0)
}

#[test]
fn a_world_that_hands_its_episode_over_to_a_new_participant_goes_on_exactly_and_refuses_forgeries()
{
    handed_over_episode(Mode::Hailing, "fixed:30", 100, Lost::HalfOfARound);
    handed_over_episode(Mode::Hailing, "fixed:30", 120, Lost::TheDecision);
    handed_over_episode(Mode::Pooling, "rule", 150, Lost::HalfOfARound);
}

/// A world that hands over an episode its consumers finished (its old participant may have lost
/// their last word): each answers RESUMED and says its last word again (the match-maker DONE, the
/// recorder its final HOLDS); a plain copy of the old `Episode` starts nothing.
#[test]
fn consumers_of_a_finished_episode_answer_its_handover_with_their_last_word() {
    const RECORDER: Participant = Participant([4; 12]);
    const NEW_WORLD: Participant = Participant([5; 12]);
    let setup = setup(Mode::Hailing, 60, 0);
    let tmp = tempfile::tempdir().unwrap();
    let mut mm = match_maker("fixed:10");
    let mut r = RecorderUnderTest::new(RECORDER, &tmp.path().join("bag"));
    let mut w = world_with(&setup, seed(0), Clock::Lockstep, true);
    let now = Instant::now();
    w.start(&setup, now);
    let first = w.take_output();
    let episode = episode_in(&first);
    for o in first {
        r.world(&o, now);
        deliver(&mut mm, o, WORLD, Some(MATCH_MAKER));
    }
    while r.complete.is_none() {
        round(&setup, &mut w, &mut mm, &mut [(&mut r, RECORDER)], now);
    }
    let (final_holds, _) = r.complete.take().unwrap();
    assert!(!mm.in_episode() && !r.rec.in_episode());
    r.reports.clear();
    // A copy of the episode: nothing.
    mm.on_episode(Ok((episode.clone(), WORLD))).unwrap();
    r.world(&demand_generator::Output::Episode(episode), now);
    assert!(mm.take_output().is_empty() && r.reports.is_empty());
    // Its handover: RESUMED and the last word.
    w.handover(now);
    let [demand_generator::Output::Episode(handover)] = &w.take_output()[..] else {
        panic!("the handover of a finished episode is its Episode alone");
    };
    mm.on_episode(Ok((handover.clone(), NEW_WORLD))).unwrap();
    let said: Vec<(u8, u32)> = match_maker_output(&mut mm, &setup)
        .into_iter()
        .map(|o| match o {
            match_maker::Output::Progress(p) => (p.kind, p.tick),
            o => panic!("{o:?}"),
        })
        .collect();
    assert_eq!(
        said,
        [(rm::Progress::RESUMED, 1), (rm::Progress::DONE, w.tick())]
    );
    r.world_from(
        &demand_generator::Output::Episode(handover.clone()),
        NEW_WORLD,
        now,
        None,
    );
    let said: Vec<(u8, u32)> = r.reports.iter().map(|p| (p.kind, p.tick)).collect();
    assert_eq!(
        said,
        [
            (rm::Progress::RESUMED, 1),
            (final_holds.kind, final_holds.tick)
        ]
    );
    assert_eq!(mm.journal().counters.handled["ended_episode_repeats"], 1);
    assert_eq!(r.rec.journal().counters.handled["world_handovers"], 1);
}

/// A recorder that continues its bag drops what the world's snapshot covers by the samples'
/// writer sequence numbers, not by their stamps: a pickup at the matched driver's own node is
/// stamped with the snapshot's tick and published after it (its PICKED_UP and ON_TRIP), and
/// dropping it left the recorder one sample short of every later tick, for ever (found by
/// `KILL_LOOPS=recorder bench_soak.sh` with a capture: the recorder had every sample, acked,
/// and confirmed nothing past the snapshot's next HOLDS).
#[test]
fn a_resuming_recorder_drops_what_the_snapshot_covers_by_sequence_number_not_by_stamp() {
    const RECORDER: Participant = Participant([4; 12]);
    let mut rec = Recorder::new(recorder::Config {
        node: "/recorder".into(),
        participant: RECORDER,
        idle_timeout: Duration::from_secs(30),
    });
    let episode = rm::Episode {
        run_id: "resume".into(),
        nonce: 7,
        ..Default::default()
    };
    let now = Instant::now();
    rec.on_episode(Ok((episode, WORLD))).unwrap();
    assert!(matches!(
        &rec.take_output()[..],
        [recorder::Output::Open(_)]
    ));
    // The bag's earlier files hold ticks up to 5: it waits to be taken.
    rec.on_bag(Some(Some(5)), now, 0).unwrap();
    assert!(rec.resyncing());
    rec.take_output();
    let on_trip = |seq| {
        let d = rm::DriverState {
            stamp: ridematch::protocol::msgs::stamp(10),
            id: 3,
            status: rm::DriverState::ON_TRIP,
            ..Default::default()
        };
        (Ok((Sample::Drivers(d), WORLD)), Some(seq))
    };
    let picked_up = |seq| {
        let e = rm::RideEvent {
            stamp: ridematch::protocol::msgs::stamp(10),
            kind: rm::RideEvent::PICKED_UP,
            request: seq,
            ..Default::default()
        };
        (Ok((Sample::Events(e), WORLD)), Some(seq))
    };
    // Stamped 10 (the snapshot's tick), numbered before and after the snapshot's 30 and 15.
    for (m, seq) in [on_trip(30), on_trip(31), picked_up(15), picked_up(16)] {
        rec.on_sample(m, seq, 0);
    }
    rec.on_snapshot(Ok((
        rm::WorldSnapshot {
            episode: 7,
            match_maker: MATCH_MAKER.0,
            recorder: RECORDER.0,
            tick: 10,
            requests_total: 20,
            driver_states_total: 30,
            events_total: 15,
            driver_states_seq: 30,
            events_seq: 15,
            ..Default::default()
        },
        WORLD,
    )));
    rec.step(now, 0).unwrap();
    let written: Vec<usize> = rec
        .take_output()
        .into_iter()
        .filter_map(|o| match o {
            recorder::Output::Write { channel, .. } => Some(channel),
            _ => None,
        })
        .collect();
    let channel = |t| ridematch::protocol::topics::recorded_channel(t).unwrap();
    assert_eq!(
        written,
        [
            channel(&ridematch::protocol::topics::DRIVER_STATES),
            channel(&ridematch::protocol::topics::EVENTS)
        ],
        "the samples numbered after the snapshot are written, the others dropped"
    );
    assert_eq!(rec.journal().counters.handled["gap_samples_dropped"], 2);
}

/// The matcher serves the episode a match_maker joined, whichever of the Episode and the JOINED
/// arrives first; only that episode's world ends it, `--once` at its last tick (or, for a paced
/// world, at its match_maker's DONE), a service at every episode's end.
#[test]
fn the_matcher_serves_the_episode_its_match_maker_joined_and_nothing_else_ends_it() {
    use ridematch::machine::matcher::{Served, Serving, MAX_CANDIDATE_EPISODES};
    use ridematch::machine::Journal;
    let episode = |nonce: u64, paced: bool| rm::Episode {
        nonce,
        run_id: format!("run-{nonce}"),
        clock_factor: if paced { 1.0 } else { 0.0 },
        ..Default::default()
    };
    let progress = |nonce: u64, kind: u8| rm::Progress {
        role: rm::Progress::ROLE_MATCH_MAKER,
        kind,
        episode: nonce,
        ..Default::default()
    };
    let tick = |t: u32, done: bool| rm::WorldTick {
        tick: t,
        done,
        ..Default::default()
    };
    let other_world = Participant([3; 12]);
    let mut j = Journal::default();

    // The Episode first, then the JOINED: served; a second world's episode is a candidate only.
    let mut s = Serving::default();
    s.on_episode(Ok((episode(7, false), other_world)), &mut j);
    s.on_episode(Ok((episode(5, false), WORLD)), &mut j);
    assert_eq!((s.episode(), s.unjoined()), (None, 2));
    assert_eq!(
        s.on_tick(Ok((tick(0, true), WORLD)), true, &mut j),
        Served::Going,
        "not served yet"
    );
    s.on_progress(
        Ok((progress(5, rm::Progress::JOINED), MATCH_MAKER)),
        true,
        &mut j,
    );
    assert_eq!((s.episode(), s.unjoined()), (Some(5), 0));
    // A stranger's `done` is refused and ends nothing; the world's own ticks count.
    assert_eq!(
        s.on_tick(Ok((tick(9, true), STRANGER)), true, &mut j),
        Served::Going
    );
    assert_eq!(j.counters.rejected_total(), 1);
    assert_eq!(
        s.on_tick(Ok((tick(3, false), WORLD)), true, &mut j),
        Served::Going
    );
    assert_eq!(s.last_tick(), Some(3));
    assert_eq!(
        s.on_tick(Ok((tick(4, true), WORLD)), true, &mut j),
        Served::Finished
    );

    // The JOINED first (DDS does not order across writers): served when the Episode comes.
    let mut s = Serving::default();
    s.on_progress(
        Ok((progress(8, rm::Progress::JOINED), MATCH_MAKER)),
        true,
        &mut j,
    );
    assert_eq!(s.episode(), None);
    s.on_episode(Ok((episode(8, true), WORLD)), &mut j);
    assert_eq!(s.episode(), Some(8));
    // A paced world's last tick does not end `--once`: its match_maker may still call.
    assert_eq!(
        s.on_tick(Ok((tick(600, true), WORLD)), true, &mut j),
        Served::Going
    );
    // A DONE from another match_maker ends nothing; the served one's does.
    assert_eq!(
        s.on_progress(
            Ok((progress(8, rm::Progress::DONE), STRANGER)),
            true,
            &mut j
        ),
        Served::Going
    );
    assert_eq!(
        s.on_progress(
            Ok((progress(8, rm::Progress::DONE), MATCH_MAKER)),
            true,
            &mut j
        ),
        Served::Finished
    );

    // A service serves on: at the episode's end it forgets it and serves the next one joined.
    let mut s = Serving::default();
    s.on_episode(Ok((episode(11, false), WORLD)), &mut j);
    s.on_progress(
        Ok((progress(11, rm::Progress::JOINED), MATCH_MAKER)),
        false,
        &mut j,
    );
    assert_eq!(
        s.on_tick(Ok((tick(599, true), WORLD)), false, &mut j),
        Served::EpisodeEnded { tick: 599 }
    );
    assert_eq!((s.episode(), s.last_tick()), (None, None));
    s.on_episode(Ok((episode(12, false), WORLD)), &mut j);
    s.on_progress(
        Ok((progress(12, rm::Progress::JOINED), MATCH_MAKER)),
        false,
        &mut j,
    );
    assert_eq!(s.episode(), Some(12));

    // A flood of episodes nobody joins is bounded and counted.
    let mut s = Serving::default();
    let mut flood = Journal::default();
    for n in 0..(MAX_CANDIDATE_EPISODES as u64 + 10) {
        s.on_episode(Ok((episode(1000 + n, false), STRANGER)), &mut flood);
    }
    assert_eq!(s.unjoined(), MAX_CANDIDATE_EPISODES);
    assert_eq!(flood.counters.rejected_total(), 10);
}
