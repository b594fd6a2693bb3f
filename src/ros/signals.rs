//! The process's catchable stop signals, taken by one thread and nobody else.
//!
//! Each node blocks SIGHUP, SIGINT, SIGTERM, SIGUSR1 and SIGUSR2 before it starts a thread, so
//! every thread it starts — RustDDS's event loops among them — inherits the mask, and no signal
//! ever lands in (and interrupts) a DDS wait. One thread takes them with `sigwait` and hands
//! SIGHUP, SIGINT and SIGTERM to whoever [`subscribe`]d (a node's loop, which stops cleanly:
//! the recorder finishes its bag); with no subscriber they end the process as their default
//! action would (exit status 128 + signal number). SIGUSR1 and SIGUSR2 mean nothing to a node:
//! they are logged and ignored instead of killing it. Stop/continue (SIGSTOP, SIGTSTP, SIGCONT)
//! cannot be blocked; [`super::poll_guard`] covers what they do to a wait.

use std::sync::{Mutex, Once};

/// A stop signal a node's loop is told about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Signal(pub libc::c_int);

impl std::fmt::Display for Signal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(name(self.0))
    }
}

/// Signals that stop a node (cleanly, when it listens).
const STOPPING: [libc::c_int; 3] = [libc::SIGHUP, libc::SIGINT, libc::SIGTERM];
/// Signals that are logged and ignored.
const IGNORED: [libc::c_int; 2] = [libc::SIGUSR1, libc::SIGUSR2];

fn name(sig: libc::c_int) -> &'static str {
    match sig {
        libc::SIGHUP => "SIGHUP",
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        libc::SIGUSR1 => "SIGUSR1",
        libc::SIGUSR2 => "SIGUSR2",
        _ => "a signal",
    }
}

fn set() -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset initialise and fill a local set.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in STOPPING.iter().chain(&IGNORED) {
            libc::sigaddset(&mut set, *s);
        }
        set
    }
}

static SUBSCRIBERS: Mutex<Vec<smol::channel::Sender<Signal>>> = Mutex::new(Vec::new());
static WAITER: Once = Once::new();

/// Blocks the handled signals in the calling thread (and so in every thread it starts from now
/// on) and starts the thread that takes them, once. Call it before a node starts any thread.
pub fn block_in_this_thread() {
    let set = set();
    // SAFETY: changes only the calling thread's signal mask.
    unsafe {
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
    }
    WAITER.call_once(|| {
        let spawned = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || loop {
                let mut sig: libc::c_int = 0;
                // SAFETY: sigwait on a set this thread blocks (inherited from its creator).
                if unsafe { libc::sigwait(&set, &mut sig) } == 0 {
                    deliver(Signal(sig));
                }
            });
        if let Err(e) = spawned {
            // Without the thread the signals stay blocked: better unblocked than unkillable.
            eprintln!("cannot start the signal thread ({e}): signals keep their default action");
            // SAFETY: as above.
            unsafe {
                libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
            }
        }
    });
}

fn deliver(sig: Signal) {
    if IGNORED.contains(&sig.0) {
        eprintln!("[ridematch] ignoring {sig}");
        return;
    }
    let mut subscribers = SUBSCRIBERS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    subscribers.retain(|s| s.try_send(sig).is_ok() || !s.is_closed());
    if subscribers.is_empty() {
        eprintln!("[ridematch] stopping on {sig}");
        std::process::exit(128 + sig.0);
    }
}

/// The stop signals (SIGHUP, SIGINT, SIGTERM) this process receives from now on, as a stream.
pub fn subscribe() -> smol::channel::Receiver<Signal> {
    block_in_this_thread();
    let (tx, rx) = smol::channel::bounded(8);
    SUBSCRIBERS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .push(tx);
    rx
}
