//! AMX bf16 product (`ops::amx`, one thread) against the f32 gemm the conv paths use (one
//! thread), on conv-shaped products: m = output channels, k = input channels x 9, n = pixels of
//! a band. Medians of 5 runs; packing of the weights (A) excluded, as at load time; packing of
//! the activations (B, vectorised where the CPU has AVX512-BF16) included.
use powerbev::bench::median_ms as med;
use powerbev::diag::rnd;
use powerbev::ops::amx;

fn main() {
    if !amx::available() {
        println!("AMX not available on this CPU/OS");
        return;
    }
    for &(m, n, k) in &[
        (96usize, 4096usize, 864usize),
        (48, 4096, 432),
        (192, 1024, 1728),
    ] {
        // Weights as A (channels x k, packed once, as at load time), activations as B
        // (k x pixels, packed per call, as per band): C = channels x pixels, NCHW.
        let (w, x) = (rnd(m * k, 2), rnd(k * n, 1));
        let mut c = vec![0f32; m * n];
        let f32_ms = med(|| unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                w.as_ptr(),
                1,
                k as isize,
                x.as_ptr(),
                1,
                n as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        });
        let pa = amx::pack_a(&w, m, k, k);
        let mut buf = Vec::new();
        let amx_ms = med(|| {
            let pb = amx::pack_b(&x, (k, n, n), None, &mut buf);
            amx::gemm(&pa, pb, &mut c, n).unwrap();
        });
        let pb = amx::pack_b(&x, (k, n, n), None, &mut buf);
        let core_ms = med(|| {
            amx::gemm(&pa, pb, &mut c, n).unwrap();
        });
        let gflop = 2.0 * (m * n * k) as f64 / 1e9;
        println!(
            "{m}x{n}x{k}: f32 {f32_ms:.2} ms ({:.0} GFLOP/s), amx bf16 {amx_ms:.2} ms incl. packing B \
             ({:.0} GFLOP/s), {core_ms:.2} ms without ({:.0} GFLOP/s)",
            gflop / f32_ms * 1e3,
            gflop / amx_ms * 1e3,
            gflop / core_ms * 1e3
        );
    }
}
