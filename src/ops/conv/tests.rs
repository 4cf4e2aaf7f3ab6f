//! The conv algorithms against candle's stock conv2d / conv_transpose2d (the oracle), and
//! Winograd against im2col.

use super::*;
use crate::diag::{max_abs_diff as max_diff, rnd};
use candle_core::Device;
#[test]
fn winograd_matches_im2col() {
    // Odd and even sizes (partial edge tiles), channel counts around the gemm blocking, and
    // the fused epilogue after it; the im2col path is the oracle.
    let d = Device::Cpu;
    // The tile chosen without and with the AVX2 product path (F(6x6) there on maps of 64 x 64
    // and more).
    let avx2 = pointwise::available();
    for &(n, cin, cout, h, w, tiles) in &[
        (
            1usize,
            64usize,
            64usize,
            100usize,
            100usize,
            [Tile::F4, Tile::F6],
        ),
        (2, 65, 70, 101, 103, [Tile::F4, Tile::F6]),
        (1, 210, 48, 100, 105, [Tile::F4, Tile::F6]),
        (1, 48, 50, 64, 130, [Tile::F4, Tile::F6]),
        (1, 50, 48, 63, 200, [Tile::F4, Tile::F4]),
        (1, 96, 100, 50, 50, [Tile::F4, Tile::F4]),
        (2, 97, 101, 51, 53, [Tile::F4, Tile::F4]),
        (3, 100, 96, 50, 51, [Tile::F4, Tile::F4]),
        (1, 72, 72, 50, 50, [Tile::F4, Tile::F4]),
    ] {
        let tile = tiles[usize::from(avx2)];
        let x = Tensor::from_vec(rnd(n * cin * h * w, 5), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cout * 9 * cin, 6), (cout, cin, 3, 3), &d).unwrap();
        let r = Tensor::from_vec(rnd(n * cout * h * w, 7), (n, cout, h, w), &d).unwrap();
        let op = ConvOp::new(1, [1; 4])
            .act(Act::LeakyRelu(0.01))
            .bias(Some(Tensor::new(rnd(cout, 8), &d).unwrap()))
            .fast_paths(false);
        let g = Geometry::new(
            "t",
            (n, cin, h, w),
            (cout, cin, 3, 3),
            1,
            [1; 4],
            Kind::Forward,
        )
        .unwrap();
        assert_eq!(ConvAlgo::select(&op, &g), ConvAlgo::Im2col);
        let want = conv_residual(&x, &wt, &r, &op).unwrap();
        let op = op.fast_paths(true);
        assert_eq!(ConvAlgo::select(&op, &g), ConvAlgo::Winograd(tile));
        let got = conv_residual(&x, &wt, &r, &op).unwrap();
        let scale = want
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let md = max_diff(&got, &want);
        assert!(
            md < 2e-6 * scale.max(1.0) * (cin as f32).sqrt(),
            "{:?}: {md}",
            (n, cin, cout, h, w)
        );
    }
}

#[test]
fn matches_candle_conv() {
    let d = Device::Cpu;
    for &(n, cin, cout, h, w, k, s, p) in &[
        (
            2usize, 5usize, 7usize, 9usize, 11usize, 3usize, 1usize, 1usize,
        ),
        (1, 4, 6, 10, 7, 3, 2, 1),
        (3, 8, 5, 6, 6, 1, 1, 0),
        (4, 8, 5, 1, 1, 1, 1, 0),
        (1, 3, 4, 13, 12, 5, 2, 2),
        (5, 6, 4, 7, 9, 3, 1, 1),
        (8, 6, 4, 7, 9, 1, 1, 0),
        // Rows wide enough for the stride-2 unfold's vector deinterleave, and its tail;
        // stride 3 (one value at a time).
        (1, 3, 6, 9, 45, 3, 2, 1),
        (2, 2, 3, 11, 40, 3, 3, 1),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 1), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cout * cin * k * k, 2), (cout, cin, k, k), &d).unwrap();
        let want = x.conv2d(&wt, p, s, 1, 1).unwrap();
        let op = ConvOp::new(s, [p; 4]);
        let got = conv(&x, &wt, &op).unwrap();
        assert_eq!(got.dims(), want.dims());
        assert!(
            max_diff(&got, &want) < 1e-4,
            "{:?}",
            (n, cin, cout, h, w, k, s, p)
        );
    }
    // Transposed (stride 2 or 3, kernel 3 or 4, padding 0-2, output_padding 0 or 1) against
    // candle's, then a fused bias, activation and residual.
    for &(n, cin, cout, h, w, k, s, p, op_) in &[
        (
            2usize, 6usize, 3usize, 5usize, 4usize, 3usize, 2usize, 1usize, 1usize,
        ),
        (1, 5, 4, 7, 9, 3, 2, 1, 0),
        (1, 4, 5, 1, 1, 3, 2, 1, 1),
        (2, 3, 2, 6, 5, 4, 2, 1, 0),
        (1, 4, 3, 5, 6, 3, 3, 0, 1),
        (1, 3, 3, 4, 4, 3, 2, 2, 1),
        (1, 40, 24, 13, 11, 3, 2, 1, 1),
        // The f32 upsampling in several row bands (a partial last one), two images.
        (2, 200, 24, 13, 60, 3, 2, 1, 1),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 3), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cin * cout * k * k, 4), (cin, cout, k, k), &d).unwrap();
        let want = x.conv_transpose2d(&wt, p, op_, s, 1).unwrap();
        {
            let op = ConvOp::new(s, [p; 4]).transposed(op_);
            let got = conv(&x, &wt, &op).unwrap();
            assert_eq!(got.dims(), want.dims());
            let md = max_diff(&got, &want);
            assert!(md < 1e-4, "{:?}: {md}", (n, cin, cout, h, w, k, s, p, op_));
        }
    }
    let x = Tensor::from_vec(rnd(2 * 6 * 5 * 4, 3), (2, 6, 5, 4), &d).unwrap();
    let wt = Tensor::from_vec(rnd(6 * 3 * 9, 4), (6, 3, 3, 3), &d).unwrap();
    let (oh, ow) = (10, 8);
    let r = Tensor::from_vec(rnd(2 * 3 * oh * ow, 5), (2, 3, oh, ow), &d).unwrap();
    let bias = vec![0.3f32, -0.1, 0.2];
    let want = (x
        .conv_transpose2d(&wt, 1, 1, 2, 1)
        .unwrap()
        .broadcast_add(&Tensor::from_vec(bias.clone(), (1, 3, 1, 1), &d).unwrap())
        .unwrap()
        .relu()
        .unwrap()
        + &r)
        .unwrap();
    let op = ConvOp::new(2, [1; 4])
        .transposed(1)
        .act(Act::Relu)
        .bias(Some(Tensor::new(bias.as_slice(), &d).unwrap()));
    let got = conv_residual(&x, &wt, &r, &op).unwrap();
    assert!(max_diff(&got, &want) < 1e-4);
}

#[test]
fn asymmetric_padding_and_fused_epilogue() {
    let d = Device::Cpu;
    let x = Tensor::from_vec(rnd(2 * 3 * 8 * 8, 5), (2, 3, 8, 8), &d).unwrap();
    let wt = Tensor::from_vec(rnd(4 * 3 * 9, 6), (4, 3, 3, 3), &d).unwrap();
    let bias = vec![0.1f32, -0.2, 0.3, 0.0];
    let xp = x
        .pad_with_zeros(2, 0, 1)
        .unwrap()
        .pad_with_zeros(3, 0, 1)
        .unwrap();
    let want = xp
        .conv2d(&wt, 0, 2, 1, 1)
        .unwrap()
        .broadcast_add(&Tensor::from_vec(bias.clone(), (1, 4, 1, 1), &d).unwrap())
        .unwrap()
        .silu()
        .unwrap();
    let op = ConvOp::new(2, [0, 1, 0, 1])
        .act(Act::Swish)
        .bias(Some(Tensor::new(bias.as_slice(), &d).unwrap()));
    let got = conv(&x, &wt, &op).unwrap();
    assert!(max_diff(&got, &want) < 1e-5);
    // Residual fused after the activation.
    let r = Tensor::from_vec(rnd(2 * 4 * 4 * 4, 7), (2, 4, 4, 4), &d).unwrap();
    let got = conv_residual(&x, &wt, &r, &op).unwrap();
    assert!(max_diff(&got, &(want + &r).unwrap()) < 1e-5);
    // A residual of the wrong shape is an error, not a panic.
    let bad = Tensor::zeros((2, 4, 3, 4), candle_core::DType::F32, &d).unwrap();
    assert!(conv_residual(&x, &wt, &bad, &op).is_err());
}

/// The bf16 paths (AMX) against the f32 im2col path fed the same bf16-rounded operands: only
/// the summation order differs, so the bound is tight. Pointwise (with and without the SE input
/// scale, which the bf16 path applies to the activations before rounding), 3x3 stride 1 and 2
/// (asymmetric padding), 5x5, several bands, bias + activation + residual fused on the tile
/// stores. Without AMX, `Precision::Bf16` must select the f32 algorithms.
#[test]
fn bf16_matches_f32_on_rounded_operands() {
    use crate::ops::amx::{self, round_bf16};
    let d = Device::Cpu;
    let t = |v: Vec<f32>, s: (usize, usize, usize, usize)| Tensor::from_vec(v, s, &d).unwrap();
    let rounded = |x: &Tensor| x.to_dtype(candle_core::DType::BF16).unwrap();
    for &(n, cin, cout, h, w, k, s, pad, scaled) in &[
        (
            2usize,
            37usize,
            50usize,
            9usize,
            13usize,
            1usize,
            1usize,
            [0usize; 4],
            false,
        ),
        (3, 40, 33, 7, 11, 1, 1, [0; 4], true),
        (1, 40, 33, 21, 19, 3, 1, [1; 4], false),
        (2, 40, 70, 17, 16, 3, 2, [0, 1, 0, 1], false),
        (1, 33, 18, 15, 14, 5, 2, [2; 4], false),
        (1, 64, 48, 60, 70, 3, 1, [1; 4], false),
        (6, 144, 24, 20, 30, 1, 1, [0; 4], true),
        (1, 32, 20, 10, 32, 5, 1, [2; 4], false),
        (1, 130, 7, 5, 3, 3, 1, [1; 4], false),
        (2, 36, 17, 6, 48, 3, 1, [0, 1, 0, 1], false),
        (1, 48, 20, 9, 5, 3, 2, [1; 4], false),
        (2, 64, 33, 40, 47, 3, 2, [0, 1, 0, 1], false),
        // Small maps in channel chunks (a partial last chunk; 1x1 with the SE scale).
        (2, 40, 70, 7, 8, 1, 1, [0; 4], true),
        (1, 72, 100, 7, 7, 3, 1, [1; 4], false),
        // In place, rings of rows: 1x1 stride 2 (a one-row ring, rows skipped); 5x5 over
        // bands shorter than the kernel; many images of few rows.
        (1, 40, 24, 19, 23, 1, 2, [0; 4], false),
        (1, 34, 20, 24, 18, 5, 1, [2; 4], false),
        (5, 64, 40, 6, 20, 3, 1, [1; 4], false),
    ] {
        let x = t(rnd(n * cin * h * w, 21), (n, cin, h, w));
        let wt = t(rnd(cout * cin * k * k, 22), (cout, cin, k, k));
        let sc = Tensor::new(rnd(n * cin, 23), &d).unwrap();
        let bias = Tensor::new(rnd(cout, 24), &d).unwrap();
        let op = ConvOp::new(s, pad)
            .act(Act::LeakyRelu(0.1))
            .bias(Some(bias))
            .in_scale(scaled.then(|| sc.clone()));
        let g = Geometry::new(
            "t",
            (n, cin, h, w),
            (cout, cin, k, k),
            s,
            pad,
            Kind::Forward,
        )
        .unwrap();
        let bf = op.clone().precision(Precision::Bf16);
        let algo = ConvAlgo::select(&bf, &g);
        // Few input channels: a k x k conv stays f32 (its tiles would be mostly padding).
        let few = Geometry { cin: 16, ..g };
        if k > 1 {
            assert_eq!(ConvAlgo::select(&bf, &few), ConvAlgo::select(&op, &few));
        }
        if amx::kernel().is_none() {
            assert_eq!(algo, ConvAlgo::select(&op, &g), "no AMX: the f32 algorithm");
            continue;
        }
        // 1x1 on AMX straight from the input; k x k of stride 1 and 2 read in place, except
        // on small maps (unfolded, in channel chunks).
        let want_algo = if k == 1 && s == 1 {
            ConvAlgo::PointwiseAmx
        } else if g.oh * g.ow <= im2col::AMX_SMALL_MAP_PIXELS {
            ConvAlgo::Im2colAmx
        } else {
            ConvAlgo::InPlaceAmx
        };
        assert_eq!(algo, want_algo);
        // The oracle's input: x (times the scale, in f32) rounded to bf16, as the packing does.
        let xin = if scaled {
            x.broadcast_mul(&sc.reshape((n, cin, 1, 1)).unwrap())
                .unwrap()
        } else {
            x.clone()
        };
        let xr = rounded(&xin).to_dtype(candle_core::DType::F32).unwrap();
        let wr = rounded(&wt).to_dtype(candle_core::DType::F32).unwrap();
        assert_eq!(
            round_bf16(xin.flatten_all().unwrap().to_vec1::<f32>().unwrap()[1]),
            xr.flatten_all().unwrap().to_vec1::<f32>().unwrap()[1]
        );
        let oracle_op = op.clone().in_scale(None).fast_paths(false);
        let (oh, ow) = (g.oh, g.ow);
        let r = t(rnd(n * cout * oh * ow, 25), (n, cout, oh, ow));
        let want = conv_residual(&xr, &wr, &r, &oracle_op).unwrap();
        let got = conv_residual(&x, &wt, &r, &bf).unwrap();
        let exact = conv_residual(&xin, &wt, &r, &oracle_op).unwrap();
        let kk = (cin * k * k) as f32;
        let scale = want
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let tol = 4.0 * f32::EPSILON * kk.sqrt() * scale.max(1.0);
        let (md, off) = (max_diff(&got, &want), max_diff(&got, &exact));
        let case = (n, cin, cout, h, w, k, s, scaled);
        assert!(md <= tol, "{case:?}: {md} > {tol}");
        // And the rounding happened: the unrounded f32 result is much further away.
        assert!(off > 20.0 * tol, "{case:?}: bf16 result equals f32 ({off})");
    }
}

/// The transposed conv's bf16 product (AMX) against the f32 path on bf16-rounded operands.
#[test]
fn transposed_bf16_matches_f32_on_rounded_operands() {
    use crate::ops::amx;
    let d = Device::Cpu;
    let bf = |t: &Tensor| {
        t.to_dtype(candle_core::DType::BF16)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap()
    };
    for &(n, cin, cout, h, w) in &[
        (1usize, 40usize, 24usize, 13usize, 11usize),
        (2, 64, 16, 30, 40),
        (1, 96, 40, 9, 50),
        // Bands spanning several images of few rows.
        (3, 36, 20, 3, 17),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 31), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cin * cout * 9, 32), (cin, cout, 3, 3), &d).unwrap();
        let op = ConvOp::new(2, [1; 4])
            .transposed(1)
            .act(Act::Relu)
            .bias(Some(Tensor::new(rnd(cout, 33), &d).unwrap()));
        let g = Geometry::new("t", (n, cin, h, w), (cin, cout, 3, 3), 2, [1; 4], op.kind).unwrap();
        let b16 = op.clone().precision(Precision::Bf16);
        if amx::kernel().is_none() {
            assert_eq!(ConvAlgo::select(&b16, &g), ConvAlgo::Transposed);
            continue;
        }
        assert_eq!(ConvAlgo::select(&b16, &g), ConvAlgo::TransposedAmx);
        // With a residual, added after the activation as the decoder's skip is.
        let r =
            Tensor::from_vec(rnd(n * cout * 4 * h * w, 34), (n, cout, 2 * h, 2 * w), &d).unwrap();
        let want = conv_residual(&bf(&x), &bf(&wt), &r, &op).unwrap();
        let got = conv_residual(&x, &wt, &r, &b16).unwrap();
        let exact = conv_residual(&x, &wt, &r, &op).unwrap();
        let scale = want
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let tol = 4.0 * f32::EPSILON * (cin as f32 * 4.0).sqrt() * scale.max(1.0);
        let (md, off) = (max_diff(&got, &want), max_diff(&got, &exact));
        assert!(md <= tol, "{:?}: {md} > {tol}", (n, cin, cout, h, w));
        assert!(off > 20.0 * tol, "bf16 result equals f32 ({off})");
    }
}

#[test]
fn direct_matches_im2col() {
    // The heads' few-channel convs: every output-channel group (8, 4, 2, 1), column tails,
    // kernel sizes 1 / 3 / 5, asymmetric padding, and the fused epilogue with a residual;
    // the im2col path (tested against candle above) is the oracle.
    let d = Device::Cpu;
    for &(n, cin, cout, h, w, k, pad) in &[
        (
            2usize,
            16usize,
            8usize,
            13usize,
            37usize,
            3usize,
            [1usize; 4],
        ),
        (1, 8, 15, 9, 50, 3, [1; 4]),
        (3, 4, 2, 7, 20, 1, [0; 4]),
        (1, 3, 16, 10, 33, 5, [2; 4]),
        (1, 31, 3, 6, 17, 3, [1, 0, 2, 1]),
        (2, 8, 4, 5, 130, 3, [1; 4]),
        (1, 2, 1, 4, 3, 3, [1; 4]),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 31), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cout * cin * k * k, 32), (cout, cin, k, k), &d).unwrap();
        let g = Geometry::new(
            "t",
            (n, cin, h, w),
            (cout, cin, k, k),
            1,
            pad,
            Kind::Forward,
        )
        .unwrap();
        let r = Tensor::from_vec(rnd(n * cout * g.oh * g.ow, 33), g.out_dims(), &d).unwrap();
        let op = ConvOp::new(1, pad)
            .act(Act::LeakyRelu(0.01))
            .bias(Some(Tensor::new(rnd(cout, 34), &d).unwrap()));
        if !direct::runs_here() {
            continue;
        }
        assert_eq!(
            ConvAlgo::select(&op, &g),
            ConvAlgo::Direct,
            "{:?}",
            (cin, cout, k)
        );
        let got = conv_residual(&x, &wt, &r, &op).unwrap();
        let plain = op.clone().fast_paths(false);
        assert_ne!(ConvAlgo::select(&plain, &g), ConvAlgo::Direct);
        let want = conv_residual(&x, &wt, &r, &plain).unwrap();
        assert_eq!(got.dims(), want.dims());
        let md = max_diff(&got, &want);
        assert!(md < 1e-5, "{:?}: {md}", (n, cin, cout, h, w, k, pad));
        // Without a residual or epilogue too (the plain store).
        let bare = ConvOp::new(1, pad);
        let got = conv(&x, &wt, &bare).unwrap();
        let want = conv(&x, &wt, &bare.fast_paths(false)).unwrap();
        assert!(max_diff(&got, &want) < 1e-5);
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    // A sharded evaluation must equal a single run whatever threads each shard has: every
    // conv algorithm gives the same bits on 1, 3 and 8 threads (bands, tiles and products
    // split by a fixed plan, not by the pool).
    let d = Device::Cpu;
    let cases: Vec<(usize, usize, usize, usize, usize, ConvOp)> = vec![
        // (n, cin, cout, h, w, op): transposed upsampling, im2col, 1x1, Winograd F4 and F2.
        // The 25x25 and 13x13 maps differed between 1, 2 and 8 threads while the bands were
        // sized by the thread count.
        (1, 40, 24, 13, 11, ConvOp::new(2, [1; 4]).transposed(1)),
        (1, 144, 48, 25, 25, ConvOp::new(2, [1; 4]).transposed(1)),
        // The upsampling by F(7x7, 2x2) (AVX2 products), bands over two images.
        (2, 40, 24, 64, 70, ConvOp::new(2, [1; 4]).transposed(1)),
        (1, 96, 48, 25, 25, ConvOp::new(1, [1; 4])),
        (1, 128, 64, 13, 13, ConvOp::new(1, [1; 4])),
        (2, 24, 24, 30, 30, ConvOp::new(1, [1; 4])),
        (2, 40, 16, 20, 20, ConvOp::new(1, [0; 4])),
        (1, 48, 48, 100, 100, ConvOp::new(1, [1; 4])),
        (1, 96, 96, 50, 50, ConvOp::new(1, [1; 4])),
        // Winograd on a batch of the encoder head's map size.
        (3, 64, 48, 28, 40, ConvOp::new(1, [1; 4])),
        // Small maps, split by output channels (f32) or channel chunks (bf16).
        (1, 96, 80, 7, 7, ConvOp::new(1, [1; 4])),
        (2, 64, 72, 7, 7, ConvOp::new(1, [0; 4])),
        (1, 96, 48, 7, 7, ConvOp::new(2, [1; 4]).transposed(1)),
        // 1x1 on 1x1 maps (the squeeze-excitation's products): gemm's product of all the
        // images' rows at once gave one image alone other bits.
        (3, 960, 40, 1, 1, ConvOp::new(1, [0; 4])),
        (3, 40, 960, 1, 1, ConvOp::new(1, [0; 4])),
        (3, 144, 6, 1, 1, ConvOp::new(1, [0; 4])),
        (3, 6, 144, 1, 1, ConvOp::new(1, [0; 4])),
    ];
    for (n, cin, cout, h, w, op) in cases {
        let k = if op.pad == [0; 4] { 1 } else { 3 };
        let wdims = if matches!(op.kind, Kind::Transposed { .. }) {
            (cin, cout, k, k)
        } else {
            (cout, cin, k, k)
        };
        let x = Tensor::from_vec(rnd(n * cin * h * w, 61), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cin * cout * k * k, 62), wdims, &d).unwrap();
        for precision in [Precision::F32, Precision::Bf16] {
            let op = op.clone().precision(precision);
            let run = |threads: usize| -> Vec<u32> {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let y = pool.install(|| conv(&x, &wt, &op).unwrap());
                let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|v| v.to_bits()).collect()
            };
            let one = run(1);
            for threads in [2, 3, 8] {
                assert!(
                    run(threads) == one,
                    "{:?} {precision:?}: {threads} threads differ from 1",
                    (n, cin, cout, h, w, k)
                );
            }
            // Nor on the batch: the first image alone gives the same bits as in the batch.
            if n > 1 {
                let first = x.narrow(0, 0, 1).unwrap();
                let y = conv(&first, &wt, &op).unwrap();
                let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
                let bits: Vec<u32> = v.iter().map(|v| v.to_bits()).collect();
                assert!(
                    bits[..] == one[..bits.len()],
                    "{:?}: batch changes image 0",
                    (n, cin, cout)
                );
            }
        }
    }
}

#[test]
fn channel_chunks_and_row_bands_match_candle() {
    // f32 maps of <= SMALL_MAP_PIXELS output pixels are split by output channels, larger ones
    // by rows: both against candle's conv of the scaled input, with bias, activation and
    // residual fused (chunk tails: cout not a multiple of 16, one chunk, several images).
    let d = Device::Cpu;
    for &(n, cin, cout, h, w, k, s, scaled) in &[
        (
            1usize, 40usize, 72usize, 7usize, 7usize, 3usize, 1usize, false,
        ),
        (2, 24, 40, 13, 13, 3, 1, false),
        (1, 36, 10, 9, 8, 3, 2, false),
        (2, 40, 36, 9, 9, 1, 1, true),
        (1, 20, 130, 16, 16, 1, 1, false),
        (1, 48, 20, 17, 17, 3, 1, false),
        (1, 33, 50, 20, 20, 1, 1, true),
    ] {
        let p = k / 2;
        let x = Tensor::from_vec(rnd(n * cin * h * w, 71), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cout * cin * k * k, 72), (cout, cin, k, k), &d).unwrap();
        let bias = Tensor::from_vec(rnd(cout, 73), cout, &d).unwrap();
        let sc = Tensor::from_vec(rnd(n * cin, 74), (n, cin, 1, 1), &d).unwrap();
        let xs = if scaled {
            x.broadcast_mul(&sc).unwrap()
        } else {
            x.clone()
        };
        let y = xs
            .conv2d(&wt, p, s, 1, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, cout, 1, 1)).unwrap())
            .unwrap()
            .silu()
            .unwrap();
        let r = Tensor::from_vec(rnd(y.elem_count(), 75), y.shape(), &d).unwrap();
        let want = (&y + &r).unwrap();
        let op = ConvOp::new(s, [p; 4])
            .act(Act::Swish)
            .bias(Some(bias))
            .in_scale(scaled.then(|| sc.flatten_all().unwrap()));
        let got = conv_residual(&x, &wt, &r, &op).unwrap();
        let md = max_diff(&got, &want);
        assert!(md < 1e-4, "{:?}: {md}", (n, cin, cout, h, w, k, s));
    }
}

#[test]
fn expand_depthwise_matches_the_composition() {
    // The fused expansion + depthwise against the two ops one after the other (the 1x1 conv,
    // then the depthwise conv with its plane means): f32 and bf16, strides 1 and 2, 3x3 and
    // 5x5, asymmetric padding, channel chunks with a tail, a map large enough for 16-channel
    // chunks, several images.
    use super::depthwise::depthwise_conv2d_pooled;
    use super::expand_dw::{expand_depthwise, DwSpec};
    let d = Device::Cpu;
    for &(n, cin, ce, h, w, k, s, pad) in &[
        (
            2usize,
            24usize,
            144usize,
            20usize,
            30usize,
            3usize,
            1usize,
            [1usize; 4],
        ),
        (1, 40, 240, 17, 23, 5, 2, [1, 2, 1, 2]),
        (3, 16, 96, 9, 7, 3, 2, [0, 1, 0, 1]),
        (1, 33, 50, 30, 40, 5, 1, [2; 4]),
        (1, 8, 32, 130, 131, 3, 1, [1; 4]),
        // More channels than the `gemm` path's largest chunk (512): a chunk and a tail.
        (2, 16, 600, 6, 7, 3, 1, [1; 4]),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 81), (n, cin, h, w), &d).unwrap();
        let we = Tensor::from_vec(rnd(ce * cin, 82), (ce, cin, 1, 1), &d).unwrap();
        let wd = Tensor::from_vec(rnd(ce * k * k, 83), (ce, 1, k, k), &d).unwrap();
        let be = Tensor::from_vec(rnd(ce, 84), ce, &d).unwrap();
        let bd = Tensor::from_vec(rnd(ce, 85), ce, &d).unwrap();
        for precision in [Precision::F32, Precision::Bf16] {
            let op = ConvOp::new(1, [0; 4])
                .act(Act::Swish)
                .bias(Some(be.clone()))
                .precision(precision)
                .cache(Some(Default::default()));
            let e = conv(&x, &we, &op).unwrap();
            let (want, want_pool) =
                depthwise_conv2d_pooled(&e, &wd, s, pad, Some(&bd), Act::Swish).unwrap();
            let spec = DwSpec {
                stride: s,
                pad,
                bias: Some(&bd),
                act: Act::Swish,
            };
            let (got, pool) = expand_depthwise(&x, &we, &op, &wd, spec).unwrap();
            let case = (n, cin, ce, h, w, k, s, precision);
            assert_eq!(got.dims(), want.dims(), "{case:?}");
            let md = max_diff(&got, &want);
            assert!(md < 1e-5, "{case:?}: {md}");
            let mp = max_diff(&pool, &want_pool.unwrap());
            assert!(mp < 1e-6, "{case:?}: pool {mp}");
        }
    }
    // Nor does the fused pass depend on the thread count (chunks come from the geometry).
    let x = Tensor::from_vec(rnd(2 * 24 * 30 * 34, 86), (2, 24, 30, 34), &d).unwrap();
    let we = Tensor::from_vec(rnd(144 * 24, 87), (144, 24, 1, 1), &d).unwrap();
    let wd = Tensor::from_vec(rnd(144 * 9, 88), (144, 1, 3, 3), &d).unwrap();
    for precision in [Precision::F32, Precision::Bf16] {
        let op = ConvOp::new(1, [0; 4]).act(Act::Swish).precision(precision);
        let run = |threads: usize| -> (Vec<u32>, Vec<u32>) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let spec = DwSpec {
                stride: 2,
                pad: [0, 1, 0, 1],
                bias: None,
                act: Act::Swish,
            };
            let (y, m) = pool.install(|| expand_depthwise(&x, &we, &op, &wd, spec).unwrap());
            let bits = |t: &Tensor| -> Vec<u32> {
                let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|v| v.to_bits()).collect()
            };
            (bits(&y), bits(&m))
        };
        let one = run(1);
        for threads in [2, 3, 8] {
            assert!(
                run(threads) == one,
                "{precision:?}: {threads} threads differ from 1"
            );
        }
    }
    // Mismatched weights are an error, not a panic.
    let x = Tensor::zeros((1, 8, 5, 5), candle_core::DType::F32, &d).unwrap();
    let we = Tensor::zeros((16, 7, 1, 1), candle_core::DType::F32, &d).unwrap();
    let wd = Tensor::zeros((16, 1, 3, 3), candle_core::DType::F32, &d).unwrap();
    let spec = DwSpec {
        stride: 1,
        pad: [1; 4],
        bias: None,
        act: Act::None,
    };
    assert!(expand_depthwise(&x, &we, &ConvOp::new(1, [0; 4]), &wd, spec).is_err());
}

#[test]
fn projection_from_panels_matches_the_nchw_path() {
    // The depthwise output left as the AVX2 kernel's panels, then the block's projection
    // from them (the squeeze-excitation folded into each image's weights), against the NCHW
    // output and the 1x1 conv with its input scaled: expanded channels past one K chunk,
    // pixel counts that are not whole blocks, strides 1 and 2, with and without residual.
    // Then the same bits for an image alone as in its batch, and on any thread count.
    use super::expand_dw::{expand_depthwise, expand_depthwise_panels, project_panels, DwSpec};
    let d = Device::Cpu;
    for &(n, cin, ce, cout, h, w, k, s, pad, with_res) in &[
        (
            2usize,
            24usize,
            300usize,
            40usize,
            9usize,
            13usize,
            3usize,
            1usize,
            [1usize; 4],
            true,
        ),
        (1, 16, 96, 24, 20, 30, 5, 2, [1, 2, 1, 2], false),
        (3, 8, 48, 8, 17, 23, 3, 2, [0, 1, 0, 1], false),
        (1, 32, 64, 32, 14, 30, 5, 1, [2; 4], true),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 91), (n, cin, h, w), &d).unwrap();
        let we = Tensor::from_vec(rnd(ce * cin, 92), (ce, cin, 1, 1), &d).unwrap();
        let wd = Tensor::from_vec(rnd(ce * k * k, 93), (ce, 1, k, k), &d).unwrap();
        let be = Tensor::from_vec(rnd(ce, 94), ce, &d).unwrap();
        let bd = Tensor::from_vec(rnd(ce, 95), ce, &d).unwrap();
        let wp = Tensor::from_vec(rnd(cout * ce, 96), (cout, ce, 1, 1), &d).unwrap();
        let bp = Tensor::from_vec(rnd(cout, 97), cout, &d).unwrap();
        let sc: Vec<f32> = rnd(n * ce, 98).iter().map(|v| v + 1.0).collect();
        let sc = Tensor::from_vec(sc, (n, ce), &d).unwrap();
        let expand = ConvOp::new(1, [0; 4])
            .act(Act::Swish)
            .bias(Some(be))
            .cache(Some(Default::default()));
        let spec = || DwSpec {
            stride: s,
            pad,
            bias: Some(&bd),
            act: Act::Swish,
        };
        let case = (n, cin, ce, cout, h, w, k, s);
        let Some((panels, pooled)) =
            expand_depthwise_panels(&x, &we, &expand, &wd, spec()).unwrap()
        else {
            assert!(
                !pointwise::available(),
                "{case:?}: no panels where the kernel runs"
            );
            return;
        };
        let (y, want_pool) = expand_depthwise(&x, &we, &expand, &wd, spec()).unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|v| v.to_bits()).collect()
        };
        // The means summed in another order (as the values are written into the panels).
        let mp = max_diff(&pooled, &want_pool);
        assert!(mp < 1e-6, "{case:?}: plane means {mp}");
        let (_, _, oh, ow) = y.dims4().unwrap();
        let res = with_res
            .then(|| Tensor::from_vec(rnd(n * cout * oh * ow, 99), (n, cout, oh, ow), &d).unwrap());
        let project = ConvOp::new(1, [0; 4])
            .bias(Some(bp))
            .cache(Some(Default::default()));
        let got = project_panels(&panels, &wp, &project, &sc, res.as_ref()).unwrap();
        let scaled = project.clone().in_scale(Some(sc.flatten_all().unwrap()));
        let want = match &res {
            Some(r) => conv_residual(&y, &wp, r, &scaled).unwrap(),
            None => conv(&y, &wp, &scaled).unwrap(),
        };
        assert_eq!(got.dims(), want.dims(), "{case:?}");
        let md = max_diff(&got, &want);
        assert!(md < 1e-4, "{case:?}: {md}");
        // The last image alone: the same bits as in the batch; and on 1 or 3 threads.
        let last = |t: &Tensor| t.narrow(0, n - 1, 1).unwrap().contiguous().unwrap();
        let run = |threads: usize, xs: &Tensor, sc: &Tensor, r: Option<&Tensor>| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (p, _) = expand_depthwise_panels(xs, &we, &expand, &wd, spec())
                    .unwrap()
                    .unwrap();
                bits(&project_panels(&p, &wp, &project, sc, r).unwrap())
            })
        };
        let alone = run(1, &last(&x), &last(&sc), res.as_ref().map(last).as_ref());
        assert!(
            alone == bits(&last(&got)),
            "{case:?}: alone differs from its batch"
        );
        assert!(
            run(3, &x, &sc, res.as_ref()) == bits(&got),
            "{case:?}: 3 threads differ"
        );
    }
    // Weights that do not fit are an error, not a panic.
    let x = Tensor::from_vec(rnd(8 * 25, 1), (1, 8, 5, 5), &d).unwrap();
    let we = Tensor::from_vec(rnd(16 * 8, 2), (16, 8, 1, 1), &d).unwrap();
    let wd = Tensor::from_vec(rnd(16 * 9, 3), (16, 1, 3, 3), &d).unwrap();
    let spec = DwSpec {
        stride: 1,
        pad: [1; 4],
        bias: None,
        act: Act::None,
    };
    if let Some((p, _)) =
        expand_depthwise_panels(&x, &we, &ConvOp::new(1, [0; 4]), &wd, spec).unwrap()
    {
        let op = ConvOp::new(1, [0; 4]);
        let sc = Tensor::ones((1, 16), candle_core::DType::F32, &d).unwrap();
        let bad_w = Tensor::zeros((4, 15, 1, 1), candle_core::DType::F32, &d).unwrap();
        assert!(project_panels(&p, &bad_w, &op, &sc, None).is_err());
        let bad_sc = Tensor::ones((1, 15), candle_core::DType::F32, &d).unwrap();
        let w4 = Tensor::zeros((4, 16, 1, 1), candle_core::DType::F32, &d).unwrap();
        assert!(project_panels(&p, &w4, &op, &bad_sc, None).is_err());
        let bad_r = Tensor::zeros((1, 4, 5, 4), candle_core::DType::F32, &d).unwrap();
        assert!(project_panels(&p, &w4, &op, &sc, Some(&bad_r)).is_err());
    }
}

#[test]
fn short_copies_and_fills_touch_exactly_their_range() {
    // Every length through three 8-float moves and a tail, inside a longer buffer whose
    // elements either side must stay as they were.
    for n in 0..40usize {
        for at in [0usize, 1, 3] {
            let src: Vec<f32> = (0..n).map(|i| i as f32 + 0.5).collect();
            let mut buf = vec![-7.0f32; n + at + 9];
            copy_short(&mut buf[at..at + n], &src);
            assert!(buf[..at].iter().all(|&v| v == -7.0), "n {n} at {at}");
            assert_eq!(&buf[at..at + n], &src[..], "n {n} at {at}");
            assert!(buf[at + n..].iter().all(|&v| v == -7.0), "n {n} at {at}");
            zero_short(&mut buf[at..at + n]);
            assert!(buf[..at].iter().all(|&v| v == -7.0), "n {n} at {at}");
            assert!(buf[at..at + n].iter().all(|&v| v == 0.0), "n {n} at {at}");
            assert!(buf[at + n..].iter().all(|&v| v == -7.0), "n {n} at {at}");
        }
    }
}

/// The upsampling by F(7x7, 2x2) (the AVX2 product path) against candle's transposed conv in
/// f64, with bias, activation and residual through the interleaving epilogue: maps smaller than
/// a tile, partial tiles, whole images and row bands, two images; and the engine choosing it
/// from 64 x 64 inputs on.
#[test]
fn upsampling_by_winograd_matches_candle() {
    if !pointwise::available() {
        return;
    }
    let d = Device::Cpu;
    let f64_ = |t: &Tensor| t.to_dtype(candle_core::DType::F64).unwrap();
    let max_abs = |t: &Tensor| {
        let m = t.abs().unwrap().max_all().unwrap();
        m.to_scalar::<f64>().unwrap()
    };
    for &(n, cin, cout, h, w) in &[
        (2usize, 5usize, 3usize, 1usize, 2usize),
        (1, 6, 4, 7, 9),
        (2, 24, 8, 15, 22),
        (1, 40, 24, 50, 50),
        (2, 16, 12, 64, 70),
        (1, 48, 16, 100, 100),
    ] {
        let x = Tensor::from_vec(rnd(n * cin * h * w, 3), (n, cin, h, w), &d).unwrap();
        let wt = Tensor::from_vec(rnd(cin * cout * 9, 4), (cin, cout, 3, 3), &d).unwrap();
        let (oh, ow) = (2 * h, 2 * w);
        let r = Tensor::from_vec(rnd(n * cout * oh * ow, 5), (n, cout, oh, ow), &d).unwrap();
        let bias = rnd(cout, 6);
        let b = Tensor::from_vec(bias.clone(), (1, cout, 1, 1), &d).unwrap();
        let y = f64_(&x).conv_transpose2d(&f64_(&wt), 1, 1, 2, 1).unwrap();
        let y = y.broadcast_add(&f64_(&b)).unwrap();
        let want = (y.maximum(&(&y * 0.01).unwrap()).unwrap() + f64_(&r)).unwrap();
        let op = ConvOp::new(2, [1; 4])
            .transposed(1)
            .act(Act::LeakyRelu(0.01));
        let g = Geometry::new(
            "test",
            (n, cin, h, w),
            (cin, cout, 3, 3),
            2,
            [1; 4],
            op.kind,
        )
        .unwrap();
        let wv = wt.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let rv = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let epi = Epilogue {
            bias: Some(&bias),
            act: Act::LeakyRelu(0.01),
        };
        let pk = transposed::winograd_phases(&wv, cin, cout);
        let got = transposed::phases_winograd(&xv, &g, &pk, &epi, Some(&rv));
        let got = Tensor::from_vec(got, (n, cout, oh, ow), &d).unwrap();
        // Rounding relative to the map's largest value (F(6x6)'s points: worst here 1.9e-5
        // of it; a wrong phase, tap or tile would be off by 1e-2 or more).
        let scale = max_abs(&want);
        let md = max_abs(&(f64_(&got) - &want).unwrap());
        assert!(
            md <= 5e-5 * scale,
            "{:?}: {md} of {scale}",
            (n, cin, cout, h, w)
        );
        // Through the op: chosen from 64 x 64 inputs on, the same values.
        let big = h.min(w) >= 64;
        let algo = ConvAlgo::select(&op, &g);
        assert_eq!(
            algo == ConvAlgo::TransposedWinograd,
            big,
            "{algo:?} at {h}x{w}"
        );
        let op = op.bias(Some(Tensor::new(bias.as_slice(), &d).unwrap()));
        let via_op = conv_residual(&x, &wt, &r, &op).unwrap();
        let md = max_abs(&(f64_(&via_op) - &want).unwrap());
        let tol = if big { 5e-5 } else { 1e-6 };
        assert!(
            md <= tol * scale,
            "{:?} via the op: {md} of {scale}",
            (n, cin, cout, h, w)
        );
    }
}

/// The bf16 tests above once more on the portable kernel, in a child process of this test
/// binary (the kernel is chosen once per process): the bf16 conv paths (their packings, tile
/// layouts, tails and algorithm choices) then run on every CPU, not only where AMX is.
#[test]
fn bf16_paths_on_the_portable_kernel() {
    use crate::ops::amx::{self, Kernel, DISABLE_ENV, ENABLE_DP_ENV, PORTABLE_ENV};
    const ME: &str = "ops::conv::tests::bf16_paths_on_the_portable_kernel";
    if std::env::var_os(PORTABLE_ENV).is_some() {
        // In the child: the products really are the portable kernel's.
        assert_eq!(amx::kernel(), Some(Kernel::Portable));
        assert_eq!(Precision::Bf16.effective(), Precision::Bf16);
        return;
    }
    let tests = [
        ME,
        "ops::conv::tests::bf16_matches_f32_on_rounded_operands",
        "ops::conv::tests::transposed_bf16_matches_f32_on_rounded_operands",
        "ops::conv::tests::results_do_not_depend_on_the_thread_count",
        "ops::conv::tests::expand_depthwise_matches_the_composition",
    ];
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "--test-threads", "2"])
        .args(tests)
        .env(DISABLE_ENV, "1")
        .env(PORTABLE_ENV, "1")
        .env_remove(ENABLE_DP_ENV)
        .output()
        .unwrap();
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{so}\n{se}");
    // Every one ran (a renamed test would otherwise drop out silently).
    assert!(
        so.contains(&format!("{} passed", tests.len())),
        "{so}\n{se}"
    );
}
