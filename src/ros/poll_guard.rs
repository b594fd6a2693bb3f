//! Keeps RustDDS's event loops alive across a stop/continue of the process.
//!
//! RustDDS 0.15 runs each participant on two threads (its event loop and discovery), each around
//! a mio 1.x `Poll::poll`, and both end for good on any error the poll returns. mio 1.x hands
//! `EINTR` back to its caller (mio 0.6 retried it), and Linux returns `EINTR` from
//! `epoll_wait` whenever the process was stopped and continued — SIGSTOP/SIGCONT, a debugger, a
//! cgroup freeze, Ctrl-Z and `fg` — even with no signal handler installed (signal(7): epoll_wait
//! is never restarted). So a 3-second pause of any node used to leave it deaf and dumb for the
//! rest of its life.
//!
//! The fix lives at the one call all of them share: this crate defines the C symbol
//! `epoll_wait`, which the linker binds mio's calls to in place of the C library's (a
//! definition in the program wins over a shared library's). It calls `epoll_pwait` with no
//! signal mask — the same system call — and reports an interrupted wait as a wait that timed
//! out with no events. Every event loop already treats "no events" as a normal wake-up and
//! computes its next deadline again, so the loop goes on; nothing is lost, because readiness is
//! level-triggered state kept by the kernel, not an event the interrupted call consumed.
//! smol's reactor (the `polling` crate) makes its system calls itself and is not affected.
//!
//! `RIDEMATCH_POLL_GUARD=off` lets the interruption through, as RustDDS alone would see it: the
//! fault tests use it to kill a participant's loops on purpose ([`super::watchdog`] then says
//! so and the node heals or stops, never goes silent).

use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};

/// Interrupted waits turned into empty ones, in this process.
static INTERRUPTS: AtomicU64 = AtomicU64::new(0);

/// 0: not yet read from the environment; 1: on; 2: off.
static MODE: AtomicU8 = AtomicU8::new(0);

/// Waits of RustDDS's event loops (and anything else calling `epoll_wait`) that a stop/continue
/// or a signal interrupted and the guard kept going.
pub fn interrupts() -> u64 {
    INTERRUPTS.load(Ordering::Relaxed)
}

/// Whether the guard is on (it is unless `RIDEMATCH_POLL_GUARD=off`).
pub fn enabled() -> bool {
    match MODE.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let on = !std::env::var("RIDEMATCH_POLL_GUARD").is_ok_and(|v| v == "off");
            MODE.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
    }
}

/// The C library's `epoll_wait`, with `EINTR` reported as "no events" (see the module docs).
///
/// # Safety
/// The contract of epoll_wait(2): `events` points to room for `maxevents` entries.
#[no_mangle]
pub unsafe extern "C" fn epoll_wait(
    epfd: libc::c_int,
    events: *mut libc::epoll_event,
    maxevents: libc::c_int,
    timeout: libc::c_int,
) -> libc::c_int {
    // SAFETY: the caller's pointers go unchanged to the same system call; a null signal mask
    // makes epoll_pwait exactly epoll_wait (epoll_wait(2)).
    let n = unsafe { libc::epoll_pwait(epfd, events, maxevents, timeout, std::ptr::null()) };
    if n < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) && enabled() {
        INTERRUPTS.fetch_add(1, Ordering::Relaxed);
        return 0;
    }
    n
}

/// Makes sure the linker keeps the definition above (it sits in this crate's archive and is
/// taken only with an object something else of ours uses); every participant is built after a
/// call to this.
pub fn install() {
    std::hint::black_box(epoll_wait as *const () as usize);
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    /// A wait interrupted by a signal with a handler comes back as an empty wait, not EINTR, and
    /// is counted.
    #[test]
    fn an_interrupted_wait_returns_no_events_and_is_counted() {
        super::install();
        extern "C" fn nothing(_: libc::c_int) {}
        // SAFETY: plain libc calls on a fresh epoll instance and a do-nothing handler.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = nothing as *const () as usize;
            assert_eq!(
                libc::sigaction(libc::SIGUSR2, &action, std::ptr::null_mut()),
                0
            );
            let ep = libc::epoll_create1(0);
            assert!(ep >= 0);
            let target = libc::pthread_self();
            let waker = std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(100));
                libc::pthread_kill(target, libc::SIGUSR2);
            });
            let before = super::interrupts();
            let mut events = [libc::epoll_event { events: 0, u64: 0 }; 4];
            let started = std::time::Instant::now();
            // Through the C symbol, as mio calls it: the link binds it to the guard.
            let n = libc::epoll_wait(ep, events.as_mut_ptr(), 4, 5_000);
            waker.join().unwrap();
            assert_eq!(n, 0);
            assert!(
                started.elapsed() < Duration::from_secs(4),
                "the wait was interrupted"
            );
            assert_eq!(super::interrupts(), before + 1);
            libc::close(ep);
        }
    }
}
