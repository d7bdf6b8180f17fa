//! FFT front end per frame: raw ADC (256 samples x 16 x 16 virtual array) ->
//! the `paper` cube (166 x 94 x 177), range FFT 512, angle FFTs 128 x 256.

use criterion::{criterion_group, criterion_main, Criterion};
use semradiff_runtime::radar::fft::{add_point_target, FftFrontEnd, FrontEndConfig, Window};
use semradiff_runtime::radar::SensorGeometry;

fn bench_fft(c: &mut Criterion) {
    let sensor = SensorGeometry::paper();
    let cfg = FrontEndConfig {
        samples: 256,
        rows: 16,
        cols: 16,
        range_fft: 512,
        angle_fft_el: 128,
        angle_fft_az: 256,
        range_bin_m: 0.1,
        spacing_el_wavelengths: 0.5,
        spacing_az_wavelengths: 0.5,
        window: Window::Hann,
    };
    let mut adc = vec![0.0f32; cfg.adc_len()];
    for i in 0..20 {
        let t = i as f64;
        add_point_target(&cfg, 5.0 + 1.7 * t, 0.03 * t - 0.3, 0.02 * t - 0.2, 1.0, &mut adc).expect("target");
    }
    let mut fe = FftFrontEnd::new(cfg, &sensor).expect("front end");
    let mut cube = vec![0.0f32; sensor.bins()];
    c.bench_function("fft/paper_frame", |b| b.iter(|| fe.process(&adc, &mut cube).expect("process")));
}

criterion_group!(benches, bench_fft);
criterion_main!(benches);
