//! f64 oracles and seeded inputs: what every kernel and reference is checked against (unit tests,
//! the GPU self-test, the benchmarks' input generation). Flat row-major buffers throughout.

use crate::GluActivation;

/// SplitMix64 with Box–Muller normals: deterministic per seed, no dependency.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// A uniform in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// `n` normals of standard deviation `scale`.
    pub fn normals(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let u1 = self.uniform().max(1e-300);
                let u2 = self.uniform();
                ((-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()) as f32 * scale
            })
            .collect()
    }

    /// `n` booleans, each true with probability `p`.
    pub fn bools(&mut self, n: usize, p: f64) -> Vec<bool> {
        (0..n).map(|_| self.uniform() < p).collect()
    }
}

/// f32 values widened to f64.
pub fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Errors of `got` against `want`: `(‖got − want‖₂ / ‖want‖₂, max |got − want|)`; a NaN or
/// infinity anywhere in `got` gives `(∞, ∞)`.
pub fn errors(got: &[f64], want: &[f64]) -> (f64, f64) {
    assert_eq!(got.len(), want.len(), "length mismatch");
    if got.iter().any(|v| !v.is_finite()) {
        return (f64::INFINITY, f64::INFINITY);
    }
    let (mut num, mut den, mut max) = (0.0f64, 0.0f64, 0.0f64);
    for (g, w) in got.iter().zip(want) {
        let d = g - w;
        num += d * d;
        den += w * w;
        max = max.max(d.abs());
    }
    ((num / den.max(f64::MIN_POSITIVE)).sqrt(), max)
}

/// RMSNorm rows `[rows, d]`: Gemma `x·r·(1 + w)` or Llama `x·r·w`.
pub fn rms_norm(x: &[f64], w: &[f64], d: usize, eps: f64, unit_offset: bool) -> Vec<f64> {
    x.chunks(d)
        .flat_map(|row| {
            let r = 1.0 / (row.iter().map(|v| v * v).sum::<f64>() / d as f64 + eps).sqrt();
            row.iter()
                .zip(w)
                .map(move |(v, g)| v * r * if unit_offset { 1.0 + g } else { *g })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// LayerNorm rows `[rows, d]`: `(x − mean)/sqrt(var + eps)·gamma + beta`, the biased variance.
pub fn layer_norm(x: &[f64], gamma: &[f64], beta: Option<&[f64]>, d: usize, eps: f64) -> Vec<f64> {
    x.chunks(d)
        .flat_map(|row| {
            let mean = row.iter().sum::<f64>() / d as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
            let r = 1.0 / (var + eps).sqrt();
            row.iter()
                .enumerate()
                .map(move |(j, v)| (v - mean) * r * gamma[j] + beta.map_or(0.0, |b| b[j]))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Adaptive norm of `x` `[b·t, d]` with `scale`, `shift` `[cb, d]` (`cb` 1 or `b`).
pub fn adaptive_norm(
    x: &[f64],
    scale: &[f64],
    shift: &[f64],
    t: usize,
    d: usize,
    eps: f64,
) -> Vec<f64> {
    let ones = vec![0.0; d];
    let n = rms_norm(x, &ones, d, eps, true);
    let cb = scale.len() / d;
    n.chunks(d)
        .enumerate()
        .flat_map(|(row, nr)| {
            let m = if cb == 1 { 0 } else { row / t };
            nr.iter()
                .enumerate()
                .map(|(j, v)| v * (1.0 + scale[m * d + j]) + shift[m * d + j])
                .collect::<Vec<_>>()
        })
        .collect()
}

/// `cond·W + b`: `cond` `[rows, k]`, `w` `[k, n]`, `bias` `[n]`.
pub fn linear(cond: &[f64], w: &[f64], bias: Option<&[f64]>, k: usize, n: usize) -> Vec<f64> {
    cond.chunks(k)
        .flat_map(|row| {
            (0..n).map(move |o| {
                bias.map_or(0.0, |b| b[o])
                    + row
                        .iter()
                        .enumerate()
                        .map(|(i, c)| c * w[i * n + o])
                        .sum::<f64>()
            })
        })
        .collect()
}

/// `act(g)` of one value: tanh GELU or SiLU.
fn act1(g: f64, act: GluActivation) -> f64 {
    match act {
        GluActivation::GeluTanh => {
            0.5 * g
                * (1.0 + ((2.0 / core::f64::consts::PI).sqrt() * (g + 0.044715 * g.powi(3))).tanh())
        }
        GluActivation::Silu => g / (1.0 + (-g).exp()),
    }
}

/// `act(x)` elementwise.
pub fn activation(x: &[f64], act: GluActivation) -> Vec<f64> {
    x.iter().map(|&g| act1(g, act)).collect()
}

/// `act(gate)·up`.
pub fn glu(gate: &[f64], up: &[f64], act: GluActivation) -> Vec<f64> {
    gate.iter()
        .zip(up)
        .map(|(&g, &u)| act1(g, act) * u)
        .collect()
}

/// `x + y·gate` with `gate` `[g_rows, d]`, row `r` using gate row `r / (rows / g_rows)`.
pub fn gated_residual(x: &[f64], y: &[f64], gate: Option<&[f64]>, d: usize) -> Vec<f64> {
    let rows = x.len() / d;
    x.iter()
        .zip(y)
        .enumerate()
        .map(|(i, (a, b))| match gate {
            Some(g) => {
                let g_rows = g.len() / d;
                let gr = (i / d) / (rows / g_rows);
                a + b * g[gr * d + i % d]
            }
            None => a + b,
        })
        .collect()
}

/// Rotate-half RoPE of `x` `[lead, s, h, hd]` with `cos`/`sin` `[s, hd/2]`.
pub fn rope(x: &[f64], cos: &[f64], sin: &[f64], s: usize, h: usize, hd: usize) -> Vec<f64> {
    let half = hd / 2;
    let mut out = vec![0.0; x.len()];
    for (head_i, (xo, oo)) in x.chunks(hd).zip(out.chunks_mut(hd)).enumerate() {
        let si = (head_i / h) % s;
        for i in 0..half {
            let (c, sn) = (cos[si * half + i], sin[si * half + i]);
            oo[i] = xo[i] * c - xo[i + half] * sn;
            oo[i + half] = xo[i + half] * c + xo[i] * sn;
        }
    }
    out
}

/// RoPE angles for `positions` (`θ^(-2i/hd)`), as `(cos, sin)` `[positions, hd/2]` in f64.
pub fn rope_table(positions: &[usize], hd: usize, theta: f64) -> (Vec<f64>, Vec<f64>) {
    let half = hd / 2;
    let mut cos = Vec::with_capacity(positions.len() * half);
    let mut sin = Vec::with_capacity(positions.len() * half);
    for &p in positions {
        for i in 0..half {
            let a = p as f64 * theta.powf(-2.0 * i as f64 / hd as f64);
            cos.push(a.cos());
            sin.push(a.sin());
        }
    }
    (cos, sin)
}

/// Attention `q` `[b, tq, h, hd]` over `k`/`v` `[b, tk, kvh, hd]`, `allow` `[b or 1, tq, tk]`
/// (true = may attend); a row with no allowed key attends uniformly (the reference's finite mask).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    allow: Option<&[bool]>,
    [b, tq, tk, h, kvh, hd]: [usize; 6],
) -> Vec<f64> {
    let scale = (hd as f64).powf(-0.5);
    let mut out = vec![0.0; b * tq * h * hd];
    let ab = allow.map_or(1, |a| a.len() / (tq * tk));
    for bi in 0..b {
        for i in 0..tq {
            for head in 0..h {
                let kv = head / (h / kvh);
                let qo = ((bi * tq + i) * h + head) * hd;
                let ok = |j: usize| allow.is_none_or(|a| a[((bi % ab) * tq + i) * tk + j]);
                let any = (0..tk).any(ok);
                let scores: Vec<f64> = (0..tk)
                    .map(|j| {
                        let ko = ((bi * tk + j) * kvh + kv) * hd;
                        (0..hd).map(|d| q[qo + d] * k[ko + d]).sum::<f64>() * scale
                    })
                    .collect();
                let w: Vec<f64> = if any {
                    let m = (0..tk)
                        .filter(|&j| ok(j))
                        .map(|j| scores[j])
                        .fold(f64::MIN, f64::max);
                    (0..tk)
                        .map(|j| if ok(j) { (scores[j] - m).exp() } else { 0.0 })
                        .collect()
                } else {
                    vec![1.0; tk]
                };
                let z: f64 = w.iter().sum();
                for d in 0..hd {
                    out[qo + d] = (0..tk)
                        .map(|j| w[j] / z * v[((bi * tk + j) * kvh + kv) * hd + d])
                        .sum();
                }
            }
        }
    }
    out
}
