//! Seeded random weights for an architecture without a checkpoint: full-size benchmarks
//! (latency does not depend on the values) and CPU-vs-GPU comparisons of one model.
//!
//! Every element is a pure function of (seed, tensor key, element index): SplitMix64's mixer
//! over a per-key stream, so the same seed gives bitwise the same tensors on every backend, in
//! any construction order, on any number of threads. Values are uniform with mean 0 and the
//! configured standard deviation (0.02 by default, the usual initialiser scale: activations stay
//! O(1) through the full-size stacks in bf16).

/// How to fill a model with random weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomWeights {
    /// The seed every tensor's stream derives from.
    pub seed: u64,
    /// Standard deviation of every element.
    pub std: f32,
}

/// Elements per thread task: small tensors stay on the calling thread.
const CHUNK: usize = 1 << 20;

impl RandomWeights {
    /// Weights from `seed` with standard deviation 0.02.
    pub fn new(seed: u64) -> Self {
        Self { seed, std: 0.02 }
    }

    /// The `n` values of tensor `key`, generated on all available cores.
    pub fn values(&self, key: &str, n: usize) -> Vec<f32> {
        let stream = self.stream(key);
        let half_width = self.std * 3f32.sqrt();
        let mut out = vec![0f32; n];
        let fill = |start: usize, chunk: &mut [f32]| {
            for (i, v) in chunk.iter_mut().enumerate() {
                *v = uniform(stream, (start + i) as u64) * half_width;
            }
        };
        if n <= CHUNK {
            fill(0, &mut out);
            return out;
        }
        let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
        let per = n.div_ceil(threads).max(CHUNK);
        std::thread::scope(|s| {
            for (k, chunk) in out.chunks_mut(per).enumerate() {
                s.spawn(move || fill(k * per, chunk));
            }
        });
        out
    }

    /// The per-key stream id: FNV-1a of the key, mixed with the seed.
    fn stream(&self, key: &str) -> u64 {
        let mut h: u64 = 0xCBF2_9CE4_8422_2325;
        for b in key.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3);
        }
        mix(h ^ mix(self.seed))
    }
}

/// SplitMix64's output function.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Element `i` of `stream`, uniform in [-1, 1).
fn uniform(stream: u64, i: u64) -> f32 {
    let z = mix(stream.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
    // 24 bits: exactly representable in f32.
    ((z >> 40) as f32 / (1u64 << 23) as f32) - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_per_key_and_independent_of_threading() {
        let w = RandomWeights::new(3);
        let n = 3 * CHUNK + 17; // several thread tasks
        let a = w.values("a.weight", n);
        assert_eq!(a, w.values("a.weight", n));
        // The threaded fill equals the element-by-element definition.
        let s = w.stream("a.weight");
        let h = w.std * 3f32.sqrt();
        for i in [0, 1, CHUNK - 1, CHUNK, 2 * CHUNK + 5, n - 1] {
            assert_eq!(a[i], uniform(s, i as u64) * h);
        }
        // A prefix of a longer tensor of the same key is the shorter tensor.
        assert_eq!(&a[..100], &w.values("a.weight", 100)[..]);
        assert_ne!(a[..100], w.values("b.weight", 100)[..]);
        assert_ne!(a[..100], RandomWeights::new(4).values("a.weight", 100)[..]);
    }

    #[test]
    fn mean_zero_and_requested_std() {
        let w = RandomWeights { seed: 1, std: 0.5 };
        let v = w.values("x", 200_000);
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 5e-3, "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 5e-3, "std {}", var.sqrt());
        assert!(v.iter().all(|x| x.abs() <= 0.5 * 3f32.sqrt()));
    }
}
