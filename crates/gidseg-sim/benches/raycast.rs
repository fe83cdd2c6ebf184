//! Casting one HDL-64E scan (64 x 2048 rays) of the default street on one core: the target is at
//! most 0.5 s a scan.

use criterion::{Criterion, criterion_group, criterion_main};
use gidseg_sim::{SensorConfig, Simulation};
use std::hint::black_box;
use std::time::Duration;

fn one_scan_on_one_core(c: &mut Criterion) {
    let sim = Simulation::new(7, 10, SensorConfig::hdl64e()).expect("valid options");
    let one_core = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a thread pool");
    let mut group = c.benchmark_group("raycast");
    group.sample_size(20).measurement_time(Duration::from_secs(15));
    group.bench_function("hdl64e_scan_1_thread", |b| {
        let mut scan = 0;
        b.iter(|| {
            // Cycle through the drive so moving objects and the pose change as in a real run.
            scan = (scan + 1) % sim.scans();
            one_core.install(|| black_box(sim.scan(scan)))
        })
    });
    group.finish();
}

criterion_group!(benches, one_scan_on_one_core);
criterion_main!(benches);
