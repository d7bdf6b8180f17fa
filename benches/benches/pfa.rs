//! Parallel frame accumulation per frame at the `paper` preset (K = 5):
//! the incremental ring (filter only the newest cube) on 1 and 2 threads,
//! against the naive reference that re-filters all K cubes every frame, and
//! the memory floor of the one pass over the cold cube (a plain vectorised
//! sum of the same cycled cubes). CFAR is excluded (on the real sensor it runs
//! on the radar's processor); each frame's detections are precomputed and
//! passed in. See benches/README.md.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use semradiff_benches::{flight_pose, synthetic_cube};
use semradiff_runtime::kernels::{Serial, ThreadPool};
use semradiff_runtime::radar::cfar::Cfar;
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::radar::select::Bin;
use semradiff_runtime::radar::PreprocessConfig;
use semradiff_runtime::Arena;

const FRAMES: usize = 8;

fn bench_pfa(c: &mut Criterion) {
    let cfg = PreprocessConfig::paper();
    let cubes: Vec<Vec<f32>> = (0..FRAMES).map(|i| synthetic_cube(&cfg, i as u64 + 1)).collect();
    let poses: Vec<_> = (0..FRAMES).map(flight_pose).collect();
    let detections: Vec<Vec<u32>> = {
        let mut buf = vec![0u8; Cfar::plan(&cfg).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut cfar = Cfar::new(&cfg, &mut arena).expect("cfar");
        let mut out = vec![Bin::default(); cfg.cfar.max_detections];
        cubes
            .iter()
            .map(|cube| {
                let s = cfar.detect(cube, &mut out, &Serial).expect("detect");
                out[..s.kept].iter().map(|b| b.flat).collect()
            })
            .collect()
    };
    let plan = Pfa::plan(&cfg).expect("plan");
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&cfg, &mut arena).expect("pfa");
    println!("pfa arena: {} bytes ({:.1} MiB)", plan.bytes(), plan.bytes() as f64 / 1048576.0);

    let mut group = c.benchmark_group("pfa");
    group.sample_size(30);
    for threads in [1usize, 2] {
        let pool = ThreadPool::new(threads).expect("pool");
        pfa.reset();
        for i in 0..cfg.frames - 1 {
            pfa.push_frame_with_detections_on(&cubes[i], &poses[i], &detections[i], &pool).expect("push");
        }
        let mut i = 0usize;
        group.bench_function(format!("incremental_{threads}thread"), |b| {
            b.iter(|| {
                let f = i % FRAMES;
                i += 1;
                pfa.push_frame_with_detections_on(&cubes[f], &poses[f], &detections[f], &pool).expect("push");
                pfa.accumulate_on(&pool).expect("accumulate").stats.voxels
            })
        });
    }
    let mut i = 0usize;
    group.bench_function("cube_read_floor", |b| {
        b.iter(|| {
            let cube = &cubes[i % FRAMES];
            i += 1;
            // 16 independent lanes so the sum vectorises; memory-bound.
            let mut lanes = [0.0f32; 16];
            for c in cube.chunks_exact(16) {
                for (l, &v) in lanes.iter_mut().zip(c) {
                    *l += v;
                }
            }
            lanes.iter().sum::<f32>()
        })
    });
    let mut i = 0usize;
    group.bench_function("naive_recompute_1thread", |b| {
        b.iter_batched(
            || {
                i += 1;
                i
            },
            |start| {
                pfa.reset();
                for j in 0..cfg.frames {
                    let f = (start + j) % FRAMES;
                    pfa.push_frame_with_detections(&cubes[f], &poses[f], &detections[f]).expect("push");
                }
                pfa.accumulate().expect("accumulate").stats.voxels
            },
            BatchSize::SmallInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench_pfa);
criterion_main!(benches);
