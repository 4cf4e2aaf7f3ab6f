//! AMX bf16 product (`ops::amx`, one thread) against the f32 gemm the conv paths use (one
//! thread), on conv-shaped products: m = output channels, k = input channels x 9, n = pixels of
//! a band. Medians of 5 runs; packing of the weights (B) excluded, as at load time; packing of
//! the activations (A) included.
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
        // Activations as A (pixels x k), weights as B (k x channels): C = pixels x channels.
        let (a, b) = (rnd(n * k, 1), rnd(k * m, 2));
        let mut c = vec![0f32; n * m];
        let f32_ms = med(|| unsafe {
            gemm::gemm(
                n,
                m,
                k,
                c.as_mut_ptr(),
                1,
                m as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                m as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        });
        let pb = amx::pack_b(&b, k, m, m);
        let amx_ms = med(|| {
            let pa = amx::pack_a(&a, n, k, k);
            amx::gemm(&pa, &pb, &mut c, m).unwrap();
        });
        let pa = amx::pack_a(&a, n, k, k);
        let core_ms = med(|| {
            amx::gemm(&pa, &pb, &mut c, m).unwrap();
        });
        let gflop = 2.0 * (m * n * k) as f64 / 1e9;
        println!(
            "{n}x{m}x{k}: f32 {f32_ms:.2} ms ({:.0} GFLOP/s), amx bf16 {amx_ms:.2} ms incl. packing A \
             ({:.0} GFLOP/s), {core_ms:.2} ms without ({:.0} GFLOP/s)",
            gflop / f32_ms * 1e3,
            gflop / amx_ms * 1e3,
            gflop / core_ms * 1e3
        );
    }
}
