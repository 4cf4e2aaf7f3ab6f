//! Subnormal floats: the engine computes with them flushed to zero on its own workers (so speed
//! does not depend on the weights' values), and leaves the caller's FP mode as it found it.

mod common;
use candle_core::{Device, Tensor};
use common::case;
use powerbev::parity;
use powerbev::runtime::mxcsr;
use powerbev::tensors::TensorFile;
use powerbev::{Engine, EngineOptions, Inputs};

fn engine(opts: &EngineOptions) -> Engine {
    Engine::open(
        &case("small_b0.weights.safetensors"),
        None,
        &Device::Cpu,
        opts,
    )
    .unwrap()
}

fn inputs() -> Inputs {
    parity::case_inputs(&TensorFile::read(&case("small_b0.case.safetensors")).unwrap()).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[cfg(target_arch = "x86_64")]
#[test]
fn an_engine_call_leaves_the_callers_mxcsr_as_it_was() {
    let e = engine(&EngineOptions::default().threads(2));
    let x = inputs();
    let original = mxcsr::get();
    // The caller's own modes, flushing or not, with round-toward-zero (bits 13-14) for good measure.
    for mode in [original, original | mxcsr::FLUSH, original | (3 << 13)] {
        mxcsr::set(mode);
        let p = e.predict(&x);
        let frames = powerbev::engine::split_frames(&x).unwrap();
        let mut st = powerbev::engine::StreamState::new();
        for f in &frames {
            e.push_frame(&mut st, f).unwrap();
        }
        let after = mxcsr::get();
        mxcsr::set(original);
        p.unwrap();
        // Status flags (bits 0-5) record exceptions and may be raised by the caller's own
        // work; the control bits are what must be unchanged.
        assert_eq!(after & !0x3f, mode & !0x3f, "caller's MXCSR changed");
    }
    // The workers do flush.
    assert_eq!(e.run(mxcsr::get) & mxcsr::FLUSH, mxcsr::FLUSH);
    let ieee = engine(&EngineOptions::default().flush_denormals(false));
    assert_eq!(ieee.run(mxcsr::get) & mxcsr::FLUSH, 0);
}

/// Every kind of kernel the engine runs (1x1 and 3x3 gemm convs, Winograd-sized 3x3 convs,
/// transposed conv, depthwise, bilinear upsampling, the affine warp, the channel softmax, the
/// splat) on inputs that are all subnormal: flushed, they give exactly the outputs of zero
/// inputs; with IEEE arithmetic they do not (so this test can tell the modes apart).
#[test]
fn every_kernel_flushes_on_the_engines_workers() {
    use powerbev::model::layers::{Conv, ConvSpec};
    use powerbev::runtime::Runtime;
    let dev = Device::Cpu;
    let rnd = |shape: &[usize], scale: f64| {
        (Tensor::randn(0f32, 1.0, shape, &dev).unwrap() * scale).unwrap()
    };
    let conv = |o: usize, i: usize, k: usize, pad: usize| {
        Conv::new(rnd(&[o, i, k, k], 1.0), None, ConvSpec::k1().pad([pad; 4]))
    };
    let transposed = Conv::new(
        rnd(&[8, 6, 3, 3], 1.0),
        None,
        ConvSpec::k3().stride(2).transposed(),
    );
    let index = {
        // 2 cameras x 3 depths x 4 pixels onto a 3x3 grid, several points per cell.
        let cells: Vec<i32> = (0..24).map(|i| i * 5 % 9).collect();
        powerbev::ops::splat::SplatIndex {
            cells: std::sync::Arc::new(cells),
            samples: 1,
            cameras: 2,
            depth: 3,
            pixels: 4,
            grid: (3, 3),
            device_csr: None,
        }
    };
    type Op<'a> = (
        &'a str,
        Vec<usize>,
        Box<dyn Fn(&Tensor) -> Tensor + Sync + 'a>,
    );
    let c1 = conv(16, 8, 1, 0);
    let c3 = conv(12, 8, 3, 1);
    let wino = conv(48, 48, 3, 1);
    let dw = rnd(&[8, 1, 3, 3], 1.0);
    let ctx = rnd(&[2, 5, 2, 2], 1.0);
    let ops: Vec<Op> = vec![
        (
            "conv 1x1",
            vec![1, 8, 9, 9],
            Box::new(|x| c1.forward(x).unwrap()),
        ),
        (
            "conv 3x3",
            vec![1, 8, 9, 9],
            Box::new(|x| c3.forward(x).unwrap()),
        ),
        (
            "conv 3x3 Winograd",
            vec![1, 48, 100, 100],
            Box::new(|x| wino.forward(x).unwrap()),
        ),
        (
            "transposed conv",
            vec![1, 8, 7, 7],
            Box::new(|x| transposed.forward(x).unwrap()),
        ),
        (
            "depthwise 3x3 stride 2",
            vec![1, 8, 11, 11],
            Box::new(|x| {
                powerbev::ops::conv::depthwise::depthwise_conv2d(x, &dw, 2, [1; 4]).unwrap()
            }),
        ),
        (
            "bilinear upsampling",
            vec![1, 4, 5, 5],
            Box::new(|x| {
                powerbev::ops::upsample::upsample_bilinear(x, (10, 10), false, None).unwrap()
            }),
        ),
        (
            "affine warp",
            vec![1, 4, 9, 9],
            Box::new(|x| {
                powerbev::ops::affine_warp::affine_warp(x, vec![[0.9, 0.1, 0.05, -0.1, 0.9, 0.02]])
                    .unwrap()
            }),
        ),
        (
            "splat (depth subnormal)",
            vec![2, 3, 2, 2],
            Box::new(|x| powerbev::ops::splat::splat(x, &ctx, &index).unwrap()),
        ),
    ];
    let flush = Runtime::new(&EngineOptions::default()).unwrap();
    let ieee = Runtime::new(&EngineOptions::default().flush_denormals(false)).unwrap();
    for (name, shape, f) in &ops {
        let sub = rnd(shape, 1e-39);
        let zero = Tensor::zeros(shape.as_slice(), candle_core::DType::F32, &dev).unwrap();
        let (a, b) = flush.install(|| (values(&f(&sub)), values(&f(&zero))));
        assert_eq!(
            a, b,
            "{name}: flushed output on subnormal inputs differs from zeros"
        );
        let c = ieee.install(|| values(&f(&sub)));
        assert_ne!(
            c, b,
            "{name}: IEEE arithmetic should keep the subnormal products"
        );
    }
    // Softmax: logits whose exponentials are subnormal (IEEE) come out as exactly zero.
    let logits = Tensor::from_vec(
        (0..2 * 16)
            .map(|i| if i < 16 { 0.0 } else { -80.0 - (i % 7) as f32 })
            .collect::<Vec<f32>>(),
        (1, 2, 4, 4),
        &dev,
    )
    .unwrap();
    // Sums of 1 + e^-80 and a division: the -80..-86 probabilities are normal or subnormal.
    let p = flush.install(|| values(&powerbev::ops::softmax::softmax_channels(&logits).unwrap()));
    assert!(
        p.iter().all(|v| !v.is_subnormal()),
        "flushed softmax has subnormals"
    );
}
