//! The one loop every node runs: it feeds a [`Machine`] the samples of its subscriptions (merged
//! into one stream), the time and the silence, carries out what the machine asks for, and stops
//! on a signal, a lost participant (the error that makes [`super::healing`] replace it), an error,
//! or when the machine is finished. A node's shell is then its topic wiring: the subscriptions as
//! [`input`]s, and what each output publishes.

use super::{after, signal_or_lost, signals::Signal, Stop, FOREVER};
use crate::machine::{LogLine, Machine};
use anyhow::{Context as _, Result};
use futures::stream::{FusedStream, LocalBoxStream};
use futures::{FutureExt, Stream, StreamExt};
use std::time::Instant;

/// Inputs taken at most before the machine sees the time and its outputs are carried out: a
/// flood on one topic must not hold back a node's decisions, deadlines or replies.
pub const MAX_INPUTS_PER_STEP: usize = 100_000;

/// What carrying out one output says about the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Go on.
    Go,
    /// The node's work is done: end the loop.
    Done,
}

/// How a [`drive`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The machine is finished, or an output said [`Flow::Done`].
    Done,
    /// SIGHUP, SIGINT or SIGTERM (or a lifecycle shutdown) stopped it.
    Stopped(Signal),
}

/// A node's subscriptions merged into one stream of machine inputs ([`inputs`]); it lives as long
/// as the node's participant, across episodes.
pub type Inputs<'a, I> = futures::stream::SelectAll<LocalBoxStream<'a, Option<I>>>;

/// The merged [`Inputs`] of the given [`input`]s.
pub fn inputs<'a, I>(each: Vec<LocalBoxStream<'a, Option<I>>>) -> Inputs<'a, I> {
    futures::stream::select_all(each)
}

/// One subscription's samples as machine inputs (`wrap` makes each sample an input). The stream
/// says `None` once when the subscription closes, which ends the loop with an error.
pub fn input<'a, T: 'a, I: 'a>(
    samples: impl Stream<Item = T> + 'a,
    wrap: impl Fn(T) -> I + 'a,
) -> LocalBoxStream<'a, Option<I>> {
    samples
        .map(move |m| Some(wrap(m)))
        .chain(futures::stream::once(async { None }))
        .boxed_local()
}

/// Runs `machine` on `inputs` until it is finished, an output says [`Flow::Done`], `stops` says
/// stop (a signal is returned, a lost participant is the error), or an error; `carry_out` does
/// what one output asks (publish, call, open a file) and may feed the machine an answer, and
/// `log` takes the machine's log lines (a node's [`super::NodeLog::lines`]).
pub async fn drive<'a, M: Machine>(
    machine: &mut M,
    inputs: &mut Inputs<'a, M::Input>,
    stops: &mut (impl FusedStream<Item = Stop> + Unpin),
    log: &impl Fn(Vec<LogLine>),
    carry_out: impl AsyncFnMut(&mut M, M::Output) -> Result<Flow>,
) -> Result<Ended> {
    match steps(machine, inputs, stops, log, carry_out).await {
        Err(e) => Err(the_loss_behind(stops, e)),
        ended => ended,
    }
}

/// An error met while the participant was being lost is that loss: a call that timed out because
/// the participant died meanwhile (the node waits in `carry_out` for a MatchBatch reply, say,
/// while its watch reports the loss) must heal the node, not end it. The error is kept in the
/// message.
fn the_loss_behind(
    stops: &mut (impl FusedStream<Item = Stop> + Unpin),
    e: anyhow::Error,
) -> anyhow::Error {
    match stops.next().now_or_never() {
        Some(Some(Stop::ParticipantLost(lost))) => {
            let why = format!("{lost} (what failed meanwhile: {e:#})");
            anyhow::Error::new(lost).context(why)
        }
        _ => e,
    }
}

async fn steps<'a, M: Machine>(
    machine: &mut M,
    inputs: &mut Inputs<'a, M::Input>,
    stops: &mut (impl FusedStream<Item = Stop> + Unpin),
    log: &impl Fn(Vec<LogLine>),
    mut carry_out: impl AsyncFnMut(&mut M, M::Output) -> Result<Flow>,
) -> Result<Ended> {
    let mut last_input = Instant::now();
    loop {
        if carry_out_all(machine, log, &mut carry_out).await? == Flow::Done || machine.is_finished()
        {
            return Ok(Ended::Done);
        }
        let now = Instant::now();
        let silent_until = machine.idle_limit().map(|l| last_input + l);
        let wake = [machine.wake_at(), silent_until]
            .into_iter()
            .flatten()
            .min();
        let wait = wake.map_or(FOREVER, |w| w.saturating_duration_since(now));
        futures::select! {
            i = inputs.next() => {
                let i = i.flatten().context("a subscription stream closed")?;
                last_input = Instant::now();
                machine.on_input(i, last_input)?;
                // Everything else at hand, up to a bound.
                for _ in 1..MAX_INPUTS_PER_STEP {
                    match inputs.next().now_or_never() {
                        Some(Some(Some(i))) => machine.on_input(i, Instant::now())?,
                        Some(_) => anyhow::bail!("a subscription stream closed"),
                        None => break,
                    }
                }
            },
            stop = stops.next() => return Ok(Ended::Stopped(signal_or_lost(stop)?)),
            _ = after(wait).fuse() => {
                let silent = last_input.elapsed();
                if machine.idle_limit().is_some_and(|l| silent >= l) {
                    return Err(machine.on_silence(silent));
                }
            },
        }
        machine.on_time(Instant::now())?;
    }
}

/// Carries out the machine's outputs, and those they lead to, until none are left (its log lines
/// go out as they come); [`Flow::Done`] if any said so.
async fn carry_out_all<M: Machine>(
    machine: &mut M,
    log: &impl Fn(Vec<LogLine>),
    carry_out: &mut impl AsyncFnMut(&mut M, M::Output) -> Result<Flow>,
) -> Result<Flow> {
    let mut flow = Flow::Go;
    loop {
        let todo = machine.take_output();
        log(machine.journal().take_lines());
        if todo.is_empty() {
            return Ok(flow);
        }
        for o in todo {
            if carry_out(machine, o).await? == Flow::Done {
                flow = Flow::Done;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::machine::Journal;
    use std::time::Duration;

    /// A toy machine: counts inputs per step, says `Echo` for each input, finishes at `finish_at`
    /// inputs, may be silent for `idle`, wants the time at `wake`.
    #[derive(Default)]
    struct Toy {
        journal: Journal,
        inputs: u32,
        steps: Vec<u32>,
        out: Vec<u32>,
        finish_at: Option<u32>,
        idle: Option<Duration>,
        wake: Option<Instant>,
        woken: u32,
    }

    impl Machine for Toy {
        type Input = u32;
        type Output = u32;
        fn on_input(&mut self, i: u32, _: Instant) -> Result<()> {
            anyhow::ensure!(i != 666, "bad input");
            self.inputs += 1;
            self.out.push(i);
            Ok(())
        }
        fn on_time(&mut self, now: Instant) -> Result<()> {
            self.steps.push(self.inputs);
            if self.wake.is_some_and(|w| now >= w) {
                self.wake = None;
                self.woken += 1;
                self.journal.info("woken");
            }
            Ok(())
        }
        fn wake_at(&self) -> Option<Instant> {
            self.wake
        }
        fn idle_limit(&self) -> Option<Duration> {
            self.idle
        }
        fn take_output(&mut self) -> Vec<u32> {
            std::mem::take(&mut self.out)
        }
        fn journal(&mut self) -> &mut Journal {
            &mut self.journal
        }
        fn is_finished(&self) -> bool {
            self.finish_at.is_some_and(|n| self.inputs >= n)
        }
    }

    type Run = (Result<Ended>, Toy, Vec<u32>, Vec<String>);

    /// Drives `toy` over `each` (one stream per subscription) and `stops`; what it carried out
    /// and logged.
    fn run(
        mut toy: Toy,
        each: Vec<Vec<u32>>,
        open: bool,
        stops: Vec<Stop>,
        done_at: Option<u32>,
    ) -> Run {
        let streams = each
            .into_iter()
            .map(|v| {
                let s = futures::stream::iter(v);
                // An open subscription never ends; a closed one does.
                if open {
                    input(s.chain(futures::stream::pending()), |i| i)
                } else {
                    input(s, |i| i)
                }
            })
            .collect();
        let mut inputs = inputs(streams);
        let mut stops = futures::stream::iter(stops)
            .chain(futures::stream::pending())
            .fuse();
        let mut done = Vec::new();
        let lines = std::cell::RefCell::new(Vec::new());
        let log = |l: Vec<LogLine>| lines.borrow_mut().extend(l.into_iter().map(|l| l.text));
        let ended = smol::block_on(drive(
            &mut toy,
            &mut inputs,
            &mut stops,
            &log,
            async |_: &mut Toy, o| {
                done.push(o);
                Ok(if Some(o) == done_at {
                    Flow::Done
                } else {
                    Flow::Go
                })
            },
        ));
        (ended, toy, done, lines.into_inner())
    }

    #[test]
    fn every_input_at_hand_is_taken_before_the_time_and_the_outputs() {
        let toy = Toy {
            finish_at: Some(6),
            ..Default::default()
        };
        let (ended, toy, done, _) =
            run(toy, vec![vec![1, 2, 3], vec![4, 5, 6]], true, vec![], None);
        assert_eq!(ended.unwrap(), Ended::Done, "finished");
        assert_eq!(toy.steps, vec![6], "one step for the six inputs at hand");
        let mut sorted = done.clone();
        sorted.sort();
        assert_eq!(sorted, vec![1, 2, 3, 4, 5, 6], "every output carried out");
    }

    #[test]
    fn an_output_that_says_done_ends_the_loop_after_the_outputs_at_hand() {
        let (ended, _, done, _) = run(Toy::default(), vec![vec![1, 2, 3]], true, vec![], Some(2));
        assert_eq!(ended.unwrap(), Ended::Done);
        assert_eq!(done, vec![1, 2, 3]);
    }

    /// A carry-out that fails after the participant was reported lost (a service call that timed
    /// out because the participant died under it) ends the loop with the loss, which heals.
    #[test]
    fn a_failure_while_the_participant_was_being_lost_is_the_loss() {
        let mut toy = Toy::default();
        let mut subscribed = inputs(vec![input(
            futures::stream::iter(vec![1]).chain(futures::stream::pending()),
            |i| i,
        )]);
        let (lost_tx, lost_rx) = smol::channel::unbounded();
        let mut stops = Box::pin(lost_rx).fuse();
        let ended = smol::block_on(drive(
            &mut toy,
            &mut subscribed,
            &mut stops,
            &|_| {},
            async |_: &mut Toy, _| {
                lost_tx
                    .try_send(Stop::ParticipantLost(super::super::ParticipantLost {
                        why: super::super::LostBecause::ThreadsEnded(vec!["RustDDS test".into()]),
                    }))
                    .unwrap();
                anyhow::bail!("no MatchBatch answer")
            },
        ));
        let e = ended.unwrap_err();
        assert!(
            e.downcast_ref::<super::super::ParticipantLost>().is_some(),
            "{e:#}"
        );
        assert!(
            format!("{e}").contains("what failed meanwhile: no MatchBatch answer"),
            "{e}"
        );
        // Without a loss, the failure is the error.
        let mut toy = Toy::default();
        let mut subscribed = inputs(vec![input(
            futures::stream::iter(vec![1]).chain(futures::stream::pending()),
            |i| i,
        )]);
        let mut stops = futures::stream::pending::<Stop>().fuse();
        let e = smol::block_on(drive(
            &mut toy,
            &mut subscribed,
            &mut stops,
            &|_| {},
            async |_: &mut Toy, _| -> Result<Flow> { anyhow::bail!("no MatchBatch answer") },
        ))
        .unwrap_err();
        assert!(e.downcast_ref::<super::super::ParticipantLost>().is_none());
    }

    #[test]
    fn a_signal_stops_it_and_a_lost_participant_is_the_error() {
        let (ended, ..) = run(
            Toy::default(),
            vec![vec![]],
            true,
            vec![Stop::Signal(Signal(libc::SIGTERM))],
            None,
        );
        assert_eq!(ended.unwrap(), Ended::Stopped(Signal(libc::SIGTERM)));
        let lost = Stop::ParticipantLost(super::super::ParticipantLost {
            why: super::super::LostBecause::ThreadsEnded(vec!["RustDDS discove".into()]),
        });
        let (ended, ..) = run(Toy::default(), vec![vec![]], true, vec![lost], None);
        let e = ended.unwrap_err();
        assert!(
            e.downcast_ref::<super::super::ParticipantLost>().is_some(),
            "{e}"
        );
    }

    #[test]
    fn a_closed_subscription_and_a_bad_input_are_errors() {
        let (ended, ..) = run(Toy::default(), vec![vec![1]], false, vec![], None);
        let e = ended.unwrap_err().to_string();
        assert!(e.contains("a subscription stream closed"), "{e}");
        let (ended, ..) = run(Toy::default(), vec![vec![1, 666]], true, vec![], None);
        assert_eq!(ended.unwrap_err().to_string(), "bad input");
    }

    #[test]
    fn silence_past_the_idle_limit_ends_it_with_the_machines_reason() {
        let toy = Toy {
            idle: Some(Duration::from_millis(50)),
            ..Default::default()
        };
        let started = Instant::now();
        let (ended, ..) = run(toy, vec![vec![1]], true, vec![], None);
        let e = ended.unwrap_err().to_string();
        assert!(e.starts_with("nothing arrived for"), "{e}");
        assert!(started.elapsed() >= Duration::from_millis(50));
    }

    #[test]
    fn the_machine_gets_the_time_it_asked_for_without_any_input() {
        let toy = Toy {
            wake: Some(Instant::now() + Duration::from_millis(30)),
            // After the wake-up: silence ends the run.
            idle: Some(Duration::from_millis(200)),
            ..Default::default()
        };
        let (ended, toy, _, lines) = run(toy, vec![vec![]], true, vec![], None);
        assert!(ended.is_err());
        assert_eq!(toy.woken, 1);
        assert_eq!(lines, vec!["woken".to_string()], "its log lines go out");
    }
}
