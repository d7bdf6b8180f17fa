//! CA-CFAR per frame at the `paper` preset (166 x 94 x 177), 1 and 2 threads.

use criterion::{criterion_group, criterion_main, Criterion};
use semradiff_benches::synthetic_cube;
use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::radar::cfar::Cfar;
use semradiff_runtime::radar::select::Bin;
use semradiff_runtime::radar::PreprocessConfig;
use semradiff_runtime::Arena;

fn bench_cfar(c: &mut Criterion) {
    let cfg = PreprocessConfig::paper();
    let cube = synthetic_cube(&cfg, 7);
    let mut buf = vec![0u8; Cfar::plan(&cfg).bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut cfar = Cfar::new(&cfg, &mut arena).expect("cfar");
    let mut out = vec![Bin::default(); cfg.cfar.max_detections];
    let mut group = c.benchmark_group("cfar");
    group.sample_size(30);
    for threads in [1usize, 2] {
        let pool = ThreadPool::new(threads).expect("pool");
        group.bench_function(format!("paper_{threads}thread"), |b| {
            b.iter(|| cfar.detect(&cube, &mut out, &pool).expect("detect").kept)
        });
    }
    group.finish();
}

criterion_group!(benches, bench_cfar);
criterion_main!(benches);
