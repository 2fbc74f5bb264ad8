//! `tern sim` speed: one 20 s flight of paper-1 (PF, 1000 particles, 250 Hz control,
//! 10 Hz sensor). Throughput is set to the simulated seconds, so criterion's "elem/s" is
//! simulated seconds per wall second (the real-time factor).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::path::PathBuf;
use tern_sim::{run, Scenario};

fn sim(c: &mut Criterion) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../sitl/scenarios/paper-1.toml");
    let scn = Scenario::load(&path).unwrap();
    let mut g = c.benchmark_group("sim");
    g.sample_size(10);
    g.throughput(Throughput::Elements(scn.duration_s as u64));
    for particles in [100usize, 1000] {
        let mut s = scn.clone();
        s.autopilot.pf.particles = particles;
        g.bench_function(format!("paper-1/pf{particles}"), |b| {
            b.iter(|| run(&s, 1, false).unwrap())
        });
    }
    g.finish();
}

#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, sim);
}
criterion_main!(group::benches);
