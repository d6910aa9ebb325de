#![cfg_attr(not(feature = "cuda"), allow(dead_code))]

//! A row-major `out[M, N] = x[M, K]·w[K, N]` as the column-major problem cuBLASLt solves: the
//! same memory read as `outᵀ[N, M] = wᵀ[N, K]·xᵀ[K, M]`, so neither operand is transposed and
//! the bias (one per output column) is cuBLASLt's per-row bias of `outᵀ`. Pure bookkeeping.

/// One column-major matrix: rows, columns, leading dimension (elements).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct ColMajor {
    pub rows: u64,
    pub cols: u64,
    pub ld: i64,
}

/// The three layouts of one GEMM, cuBLASLt's `A·B = D`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct LtProblem {
    /// `w` read as `[N, K]` column-major, leading dimension its row stride.
    pub a: ColMajor,
    /// `x` read as `[K, M]` column-major, leading dimension its row stride.
    pub b: ColMajor,
    /// `out` (contiguous `[M, N]`) read as `[N, M]` column-major.
    pub d: ColMajor,
    /// Whether a bias of `N` is added (cuBLASLt's `BIAS` epilogue).
    pub bias: bool,
    /// f16 operands (bf16 otherwise).
    pub f16: bool,
}

impl LtProblem {
    /// The problem for `x` `[M, K]` with row stride `lda`, `w` `[K, N]` with row stride `ldb`,
    /// `out` contiguous.
    pub fn row_major([m, n, k]: [usize; 3], lda: usize, ldb: usize, bias: bool, f16: bool) -> Self {
        let cm = |rows: usize, cols: usize, ld: usize| ColMajor {
            rows: rows as u64,
            cols: cols as u64,
            ld: ld as i64,
        };
        Self {
            a: cm(n, k, ldb),
            b: cm(k, m, lda),
            d: cm(n, m, n),
            bias,
            f16,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Column-major `A·B` over the layouts, evaluated on the row-major buffers: it must be the
    /// row-major product `x·w`.
    #[test]
    fn column_major_view_of_row_major_buffers_is_x_times_w() {
        let (m, n, k, lda, ldb) = (3, 5, 4, 6, 7);
        let x: Vec<f64> = (0..m * lda).map(|i| (i as f64 * 0.37).sin()).collect();
        let w: Vec<f64> = (0..k * ldb).map(|i| (i as f64 * 0.11).cos()).collect();
        let p = LtProblem::row_major([m, n, k], lda, ldb, false, false);
        assert_eq!(
            (p.a.rows, p.a.cols, p.b.rows, p.b.cols),
            (n as u64, k as u64, k as u64, m as u64)
        );
        assert_eq!((p.d.rows, p.d.cols), (n as u64, m as u64));
        let at = |buf: &[f64], l: ColMajor, r: usize, c: usize| buf[r + c * l.ld as usize];
        let mut d = vec![0.0; m * n];
        for c in 0..p.d.cols as usize {
            for r in 0..p.d.rows as usize {
                d[r + c * p.d.ld as usize] =
                    (0..k).map(|i| at(&w, p.a, r, i) * at(&x, p.b, i, c)).sum();
            }
        }
        for i in 0..m {
            for j in 0..n {
                let want: f64 = (0..k).map(|t| x[i * lda + t] * w[t * ldb + j]).sum();
                assert!((d[i * n + j] - want).abs() < 1e-12, "({i}, {j})");
            }
        }
    }
}
