//! Notices when a participant's DDS threads end.
//!
//! RustDDS gives no handle on its threads: a participant's event loop and discovery stop on an
//! error they only log, and the participant then neither sends nor hears anything while every
//! call on it still succeeds. So the threads are watched from outside: the ones a participant's
//! `build` starts are found by name in `/proc/self/task` (RustDDS names them "RustDDS
//! Participant … event loop" and "RustDDS discovery thread"), and [`DdsThreads::ended`] says
//! which of them no longer exist.

use std::collections::BTreeMap;
use std::sync::Mutex;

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

#[cfg(test)]
mod tests {
    use super::*;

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
