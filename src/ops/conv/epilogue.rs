//! What follows every product: per-channel bias (batch norm folded in), the activation, and
//! a residual added after it, applied to each band while it is still in cache. The CPU
//! kernels' epilogue, and the activation codes the CUDA kernels take.

use super::Act;
use crate::error::Result;
use candle_core::Tensor;
use rayon::prelude::*;

/// p = f(p + b) (+ r): one monomorphised, vectorisable loop per activation.
#[inline(always)]
fn map_plane<F: Fn(f32) -> f32>(p: &mut [f32], b: f32, r: Option<&[f32]>, f: F) {
    match r {
        Some(r) => {
            for (v, &rv) in p.iter_mut().zip(r) {
                *v = f(*v + b) + rv;
            }
        }
        None => {
            for v in p.iter_mut() {
                *v = f(*v + b);
            }
        }
    }
}

/// act(p + b) (+ r) over one plane, the activation chosen outside the loop. Swish (exp and a
/// division per element) runs 16 lanes wide where the CPU has AVX-512 (the build targets
/// AVX2); the lanes do the same IEEE operations, so the result is the same bits.
#[inline]
pub(crate) fn activate_plane(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    #[cfg(target_arch = "x86_64")]
    if act == Act::Swish && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        unsafe { activate_plane_avx512(p, b, act, r) };
        return;
    }
    activate_plane_portable(p, b, act, r)
}

/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activate_plane_avx512(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    activate_plane_portable(p, b, act, r)
}

#[inline(always)]
fn activate_plane_portable(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    match act {
        Act::None => map_plane(p, b, r, |v| v),
        Act::Relu => map_plane(p, b, r, |v| v.max(0.0)),
        Act::LeakyRelu(s) => map_plane(p, b, r, |v| if v >= 0.0 { v } else { v * s }),
        Act::Swish => map_plane(p, b, r, |v| v / (1.0 + crate::ops::exp_f32(-v))),
    }
}

/// What follows a product: per output channel bias, then the activation.
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub act: Act,
}

impl Epilogue<'_> {
    /// act(row + bias[co]) (+ residual row) in place.
    #[inline]
    pub(crate) fn apply(&self, row: &mut [f32], co: usize, residual: Option<&[f32]>) {
        if self.bias.is_none() && self.act == Act::None && residual.is_none() {
            return;
        }
        activate_plane(row, self.bias.map_or(0.0, |b| b[co]), self.act, residual);
    }

    pub(crate) fn is_identity(&self) -> bool {
        self.bias.is_none() && self.act == Act::None
    }

    /// The whole output (N x Cout planes of `plane` elements) in one parallel pass.
    pub(crate) fn apply_planes(&self, out: &mut [f32], plane: usize, residual: Option<&[f32]>) {
        if self.is_identity() && residual.is_none() {
            return;
        }
        let cout = self.bias.map_or(1, |b| b.len().max(1));
        out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
            let b = self.bias.map_or(0.0, |b| b[i % cout]);
            activate_plane(
                p,
                b,
                self.act,
                residual.map(|r| &r[i * plane..(i + 1) * plane]),
            );
        });
    }
}

/// The activation as the CUDA kernels encode it: (code, leaky slope).
pub fn act_code(act: Act) -> (i32, f32) {
    match act {
        Act::None => (0, 0.0),
        Act::Relu => (1, 0.0),
        Act::LeakyRelu(s) => (2, s),
        Act::Swish => (3, 0.0),
    }
}

/// The activation with candle's stock ops (the oracle path).
pub fn apply_act(y: &Tensor, act: Act) -> Result<Tensor> {
    Ok(match act {
        Act::None => y.clone(),
        Act::Relu => y.relu()?,
        Act::LeakyRelu(s) => y.maximum(&(y * s as f64)?)?,
        Act::Swish => y.silu()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn swish_dispatch_gives_the_portable_bits() {
        // Whatever path `activate_plane` takes on this CPU, it equals the portable loop bit
        // for bit (odd length: vector remainder; values across exp's clamping range).
        let xs: Vec<f32> = (0..1001).map(|i| (i as f32 - 500.0) * 0.37).collect();
        let res: Vec<f32> = (0..1001).map(|i| (i % 7) as f32 * 0.5).collect();
        for r in [None, Some(&res[..])] {
            let mut a = xs.clone();
            let mut b = xs.clone();
            activate_plane(&mut a, 0.25, Act::Swish, r);
            activate_plane_portable(&mut b, 0.25, Act::Swish, r);
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
}
