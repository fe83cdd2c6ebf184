//! Criterion benchmarks of the network's hot kernels at the paper's size (N_v = 4096).

use criterion::{Criterion, criterion_group, criterion_main};
use gidseg_model::knn_graph::{KnnKernel, knn_graph, knn_graph_with};
use rand::{Rng, SeedableRng};

fn features(n: usize, c: usize) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    (0..n * c).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn bench_knn(c: &mut Criterion) {
    let n = 4096;
    let inputs: Vec<(usize, Vec<f32>)> = [4usize, 64, 64, 128].iter().map(|&ch| (ch, features(n, ch))).collect();
    let mut g = c.benchmark_group("knn_graph");
    g.sample_size(10);
    for (layer, (ch, x)) in inputs.iter().enumerate() {
        g.bench_function(format!("layer{layer}_n4096_c{ch}_m20"), |b| b.iter(|| knn_graph(x, 1, n, *ch, 20)));
    }
    // Every kernel this CPU runs on the same four graphs (the first, three features, by the
    // kernel too rather than the spatial path), so that their ratios come from one sitting.
    for k in KnnKernel::ALL.into_iter().filter(|k| k.supported()) {
        g.bench_function(format!("four_layers_{}_n4096_m20", k.name()), |b| {
            b.iter(|| {
                for (ch, x) in &inputs {
                    std::hint::black_box(knn_graph_with(k, x, 1, n, *ch, 20, None));
                }
            })
        });
    }
    g.bench_function("four_layers_n4096_m20", |b| {
        b.iter(|| {
            for (ch, x) in &inputs {
                std::hint::black_box(knn_graph(x, 1, n, *ch, 20));
            }
        })
    });
    g.finish();
}

fn bench_network(c: &mut Criterion) {
    use candle_core::{DType, Device};
    use gidseg_model::{
        config::ModelConfig, model::Network, network::random_input, optim::AdamConfig, params::Params, step::Trainer,
    };
    use rand::SeedableRng;
    let cfg = ModelConfig::default();
    let mut params = Params::new(1, &Device::Cpu, DType::F32);
    let net = Network::new(&cfg, 6, &[400.0, 100.0, 25.0, 6.25], &mut params).unwrap();
    let adam = AdamConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 };
    let mut trainer = Trainer::new(net, params, adam, 0.1).unwrap();
    let input = random_input(1, 4096, 64, 16, 2, &Device::Cpu).unwrap();
    let targets: Vec<u16> = (0..4096).map(|i| if i % 20 == 0 { (i % 6) as u16 } else { u16::MAX }).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut g = c.benchmark_group("network");
    g.sample_size(10);
    g.bench_function("infer_n4096_b1", |b| b.iter(|| trainer.net.forward(&input, None).unwrap()));
    g.bench_function("train_step_n4096_b1", |b| {
        b.iter(|| trainer.step(&input, &targets, None, 1e-3, &mut rng).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_knn, bench_network);
criterion_main!(benches);
