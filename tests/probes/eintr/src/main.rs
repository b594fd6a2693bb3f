// Does a RustDDS participant keep hearing after its process was stopped and continued?
// (launch_scripts/bench_eintr.sh builds and runs it.)
// `probe pub` writes a counter every 10 ms; `probe sub` prints how many it took each second.
use rustdds::no_key::{DataReader, DataWriter};
use rustdds::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

#[derive(Serialize, Deserialize, Clone, Debug)]
struct Count {
    n: u64,
}

fn main() {
    #[cfg(feature = "guard")]
    std::hint::black_box(epoll_wait as *const () as usize);
    let role = std::env::args().nth(1).unwrap_or_default();
    let dp = DomainParticipant::new(0).expect("participant");
    let qos = QosPolicyBuilder::new()
        .reliability(policy::Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        })
        .history(policy::History::KeepLast { depth: 1000 })
        .build();
    let topic = dp
        .create_topic("probe".to_string(), "Count".to_string(), &qos, TopicKind::NoKey)
        .expect("topic");
    if role == "pub" {
        let publisher = dp.create_publisher(&qos).expect("publisher");
        let writer: DataWriter<Count> = publisher
            .create_datawriter_no_key_cdr(&topic, None)
            .expect("writer");
        let mut n = 0;
        loop {
            let _ = writer.write(Count { n }, None);
            n += 1;
            std::thread::sleep(Duration::from_millis(10));
        }
    } else {
        let subscriber = dp.create_subscriber(&qos).expect("subscriber");
        let mut reader: DataReader<Count> = subscriber
            .create_datareader_no_key_cdr(&topic, None)
            .expect("reader");
        let mut since = Instant::now();
        let mut got = 0u64;
        loop {
            while let Ok(Some(_)) = reader.take_next_sample() {
                got += 1;
            }
            if since.elapsed() >= Duration::from_secs(1) {
                println!("{got}");
                got = 0;
                since = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The same guard as ridematch's `ros::poll_guard` (feature `guard`): EINTR as an empty wait. A
/// copy on purpose: the probe builds against other RustDDS versions than ridematch pins, so it
/// cannot depend on ridematch.
#[cfg(feature = "guard")]
#[no_mangle]
pub unsafe extern "C" fn epoll_wait(
    epfd: libc::c_int,
    events: *mut libc::epoll_event,
    maxevents: libc::c_int,
    timeout: libc::c_int,
) -> libc::c_int {
    let n = unsafe { libc::epoll_pwait(epfd, events, maxevents, timeout, std::ptr::null()) };
    if n < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) {
        return 0;
    }
    n
}
