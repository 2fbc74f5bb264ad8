//! The real-time latency measurement against the real `tern-autopilot`: every sample is
//! answered, and the round trips contain the autopilot's own report of its share.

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
        .block_on(tern_bench::realtime_latency(&daemons, 250))
        .unwrap();
    assert_eq!((l.samples, l.unanswered), (50, 0), "{l:?}");
    // The autopilot reports its own share, measured on its clock; it must lie inside the
    // round trip measured on ours. An answer taken from before its sample (a control
    // step's output queued ahead of it) would arrive sooner than the autopilot takes to
    // handle a sample.
    let (Some(w50), Some(w99)) = (l.work_p50_us, l.work_p99_us) else {
        panic!("no WORK_P50 / WORK_P99 from the autopilot: {l:?}");
    };
    assert!(0.0 < w50 && w50 <= w99, "{l:?}");
    assert!(w50 < l.arrival_p50_us, "{l:?}");
}
