//! One particle-filter step (RK4 propagation over one 4 ms control period, then a
//! measurement update) at N = 100 ... 100000, on one thread and on all. Criterion's
//! throughput is in particle-updates per second ("elem/s").

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::hint::black_box;
use tern_estimate::{Observer, ParticleFilter, PfConfig};
use tern_model::{Dynamics, Measurement, VehicleParams};

fn pf_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("pf_step");
    // 1536 and 2048: either side of the split over threads (PARALLEL_MIN_PARTICLES).
    for n in [100usize, 1000, 1536, 2048, 10_000, 100_000] {
        for (label, threads) in [("1 thread", 1usize), ("all threads", 0)] {
            let cfg = PfConfig {
                particles: n,
                threads,
                ..Default::default()
            };
            let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 1).unwrap();
            pf.set_threads(&tern_crew::CREW);
            let mut m = Measurement {
                time_us: 0,
                euler_rad: [0.1, -0.2, 0.3],
                rates_rad_s: Some([0.0; 3]),
            };
            // Two samples that agree start it (a filter not started propagates nothing).
            pf.update(&m);
            pf.update(&m);
            assert!(pf.estimate().is_some());
            g.throughput(Throughput::Elements(n as u64));
            g.bench_with_input(
                BenchmarkId::new(format!("predict, {label}"), n),
                &n,
                |b, _| b.iter(|| pf.predict(black_box([1.3, 1.2, 1.25, 1.2]), 0.004)),
            );
            g.bench_with_input(
                BenchmarkId::new(format!("predict_update, {label}"), n),
                &n,
                |b, _| {
                    b.iter(|| {
                        pf.predict(black_box([1.3, 1.2, 1.25, 1.2]), 0.004);
                        m.time_us += 4000;
                        pf.update(black_box(&m));
                    })
                },
            );
        }
    }
    g.finish();
}

/// The RK4 step itself: the reference (four `sin_cos` pairs) against the fast one.
fn rk4(c: &mut Criterion) {
    let d = Dynamics::new(&VehicleParams::default());
    let x = [0.3, -0.2, 0.5, 0.4, -0.3, 0.2];
    let t = [0.01, -0.02, 0.001];
    let mut g = c.benchmark_group("rk4_step");
    g.throughput(Throughput::Elements(1));
    g.bench_function("reference", |b| {
        b.iter(|| d.rk4_step_array(black_box(&x), &t, 0.004))
    });
    g.bench_function("fast", |b| {
        b.iter(|| d.rk4_step_fast(black_box(&x), &t, 0.004))
    });
    g.finish();
}

#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, pf_step, rk4);
}
criterion_main!(group::benches);
