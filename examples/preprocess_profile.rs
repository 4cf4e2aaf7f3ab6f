//! Times the raw-frame preprocessing (PIL-exact resize, crop, normalisation) of one 1600x900
//! camera frame and of six in parallel, as `Engine::push_raw` does.
use powerbev::io::images::{preprocess, resize_bilinear, ResizeCrop, Rgb8};
use powerbev::Config;

fn main() {
    let cfg = Config::long();
    let (w, h) = (cfg.image.original_width, cfg.image.original_height);
    let img = Rgb8 {
        width: w,
        height: h,
        data: (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect(),
    };
    let rc = ResizeCrop::for_frame(&cfg, w, h).unwrap();
    let one = powerbev::bench::median_ms(|| {
        std::hint::black_box(preprocess(&img, &rc).unwrap());
    });
    let whole = powerbev::bench::median_ms(|| {
        std::hint::black_box(resize_bilinear(&img, rc.resize.0, rc.resize.1));
    });
    let six = powerbev::bench::median_ms(|| {
        use rayon::prelude::*;
        let v: Vec<Vec<f32>> = (0..6)
            .into_par_iter()
            .map(|_| preprocess(&img, &rc).unwrap())
            .collect();
        std::hint::black_box(v);
    });
    println!(
        "preprocess {w}x{h}: one camera {one:.2} ms, six in parallel {six:.1} ms; \
         the plain whole-image resize alone {whole:.2} ms"
    );
}
