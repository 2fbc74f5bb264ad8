//! One particle-filter step (RK4 propagation over one 4 ms control period, then a
//! measurement update) at N = 100, 1000, 10000. Criterion's throughput is in
//! particle-updates per second ("elem/s").

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::hint::black_box;
use tern_estimate::{Observer, ParticleFilter, PfConfig};
use tern_model::{Measurement, VehicleParams};

fn pf_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("pf_step");
    for n in [100usize, 1000, 10_000] {
        let cfg = PfConfig {
            particles: n,
            ..Default::default()
        };
        let mut pf = ParticleFilter::new(VehicleParams::default(), cfg, 1).unwrap();
        let mut m = Measurement {
            time_us: 0,
            euler_rad: [0.1, -0.2, 0.3],
            rates_rad_s: [0.0; 3],
        };
        pf.update(&m);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("predict", n), &n, |b, _| {
            b.iter(|| pf.predict(black_box([1.3, 1.2, 1.25, 1.2]), 0.004))
        });
        g.bench_with_input(BenchmarkId::new("predict_update", n), &n, |b, _| {
            b.iter(|| {
                pf.predict(black_box([1.3, 1.2, 1.25, 1.2]), 0.004);
                m.time_us += 4000;
                pf.update(black_box(&m));
            })
        });
    }
    g.finish();
}

#[allow(missing_docs)]
mod group {
    use super::*;
    criterion_group!(benches, pf_step);
}
criterion_main!(group::benches);
