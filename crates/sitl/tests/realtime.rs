//! The real-time latency measurement against the real `tern-autopilot`: every sample is
//! answered, and each answer is one that arrived after its sample was sent.

use std::path::PathBuf;
use tern_sitl::orchestrate::Daemons;

#[test]
fn every_real_time_sample_is_answered_after_it_was_sent() {
    let daemons = Daemons {
        plant: PathBuf::from(env!("CARGO_BIN_EXE_tern-plant")),
        autopilot: PathBuf::from(env!("CARGO_BIN_EXE_tern-autopilot")),
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    // 250 samples at 50 Hz (5 s), the last 50 measured.
    let l = rt
        .block_on(tern_sitl::bench::realtime_latency(&daemons, 250))
        .unwrap();
    assert_eq!((l.samples, l.unanswered), (50, 0), "{l:?}");
    // An answer is never taken from before its sample: it arrives after the send, and
    // the plant's thread sees it no earlier than the kernel received it.
    assert!(
        l.arrival_p50_us > 0.0 && l.arrival_p50_us <= l.p50_us,
        "{l:?}"
    );
    assert!(
        l.arrival_p99_us <= l.p99_us && l.echo_arrival_p99_us <= l.echo_p99_us,
        "{l:?}"
    );
}
