//! Tooling around the engine, not on its data path: the parity check against upstream's
//! exported tensors, the benchmark, the device self-check, and the helpers they and the tests
//! share (deterministic random data, error statistics).

pub mod bench;
pub mod device_check;
pub mod parity;

use candle_core::{DType, Device, Tensor};

/// Deterministic values in [-1, 1) (xorshift64), the same on every machine.
pub fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// A CPU tensor of [`rnd`] values.
pub fn rnd_tensor(shape: &[usize], seed: u64) -> crate::Result<Tensor> {
    let n = shape.iter().product();
    Ok(Tensor::from_vec(rnd(n, seed), shape, &Device::Cpu)?)
}

/// How far `ours` is from `reference`: relative L2 (infinite when `ours` has a non-finite
/// value), largest absolute difference, largest reference magnitude.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Stat {
    /// Relative L2: ||ours - reference|| / ||reference||.
    pub rel_l2: f64,
    /// Largest absolute difference.
    pub max_abs: f64,
    /// Largest reference magnitude.
    pub max_ref: f64,
}

/// [`Stat`] of `ours` against `reference` (same length).
pub fn stat(ours: &[f32], reference: &[f32]) -> Stat {
    let (mut num, mut den, mut max_abs, mut max_ref) = (0f64, 0f64, 0f64, 0f64);
    for (&x, &y) in ours.iter().zip(reference) {
        let d = (x as f64 - y as f64).abs();
        num += d * d;
        den += (y as f64) * (y as f64);
        max_abs = max_abs.max(d);
        max_ref = max_ref.max((y as f64).abs());
    }
    let rel_l2 = if den > 0.0 {
        num.sqrt() / den.sqrt()
    } else {
        num.sqrt()
    };
    let finite = ours.len() == reference.len() && ours.iter().all(|v| v.is_finite());
    Stat {
        rel_l2: if finite { rel_l2 } else { f64::INFINITY },
        max_abs: if finite { max_abs } else { f64::INFINITY },
        max_ref,
    }
}

/// Largest absolute difference of two tensors of one shape (any device, any float dtype).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    let v = |t: &Tensor| -> Vec<f32> {
        t.to_device(&Device::Cpu)
            .and_then(|t| t.to_dtype(DType::F32))
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .unwrap_or_default()
    };
    let (x, y) = (v(a), v(b));
    if x.len() != a.elem_count() || y.len() != b.elem_count() || x.len() != y.len() {
        return f32::INFINITY;
    }
    x.iter()
        .zip(&y)
        .map(|(p, q)| (p - q).abs())
        .fold(
            0.0,
            |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
        )
}
