//! The merge gather: ring rows into the merged buffer in logical order, keys rotated.

use core::ops::Range;

use burn::prelude::*;
use burn::tensor::{Int, TensorData};

use crate::error::{check_device, check_float};
use crate::rope::check_cos_sin;
use crate::{KernelError, reference};

/// A run of consecutive ring rows and where it lands in the plan.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GatherRun {
    /// Ring rows.
    pub src: Range<usize>,
    /// Index of the run's first row among the plan's rows.
    pub offset: usize,
}

/// What one merge gathers, shared by every layer: for plan row `r`, ring row `src_rows[r]` goes
/// to merged row `dst_start + r`, its key rotated with `cos[r]`, `sin[r]` (the row's position in
/// the merged sequence). Built once per merge on the host (the cache knows the ring's slot order
/// and the positions); the row indices are uploaded once for the kernel.
#[derive(Debug, Clone)]
pub struct GatherPlan {
    src_rows: Vec<usize>,
    runs: Vec<GatherRun>,
    dst_start: usize,
    cos: Tensor<2>,
    sin: Tensor<2>,
    rows: Tensor<1, Int>,
    zeroed: Range<usize>,
}

impl GatherPlan {
    /// A plan for `src_rows.len()` rows written from `dst_start` on, with their RoPE rows
    /// `cos`, `sin` (`[rows, head_dim / 2]`, f32, from the same table the model rotates with).
    ///
    /// # Errors
    /// cos/sin not `[rows, half]` f32 on one device, or a row index beyond `i32`.
    pub fn new(
        src_rows: Vec<usize>,
        dst_start: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
    ) -> Result<Self, KernelError> {
        let device = cos.device();
        let half = cos.dims()[1];
        check_cos_sin(&cos, &sin, src_rows.len(), half, &device)?;
        let idx: Vec<i32> = src_rows
            .iter()
            .map(|&r| i32::try_from(r))
            .collect::<Result<_, _>>()
            .map_err(|_| KernelError::Argument("ring row index beyond i32"))?;
        let n = idx.len();
        let rows = Tensor::from_data(TensorData::new(idx, [n]), &device);
        let mut runs: Vec<GatherRun> = Vec::new();
        for (i, &r) in src_rows.iter().enumerate() {
            match runs.last_mut() {
                Some(run) if run.src.end == r => run.src.end += 1,
                _ => runs.push(GatherRun {
                    src: r..r + 1,
                    offset: i,
                }),
            }
        }
        Ok(Self {
            src_rows,
            runs,
            dst_start,
            cos,
            sin,
            rows,
            zeroed: 0..0,
        })
    }

    /// The plan with merged rows `rows` also set to zero by the gather (the merge's `D` region:
    /// in the same launch on CUDA). They must not overlap the gathered rows; the gather checks.
    pub fn with_zeroed(mut self, rows: Range<usize>) -> Self {
        self.zeroed = rows;
        self
    }

    /// Merged rows set to zero (empty: none).
    pub fn zeroed(&self) -> &Range<usize> {
        &self.zeroed
    }

    /// Rows gathered.
    pub fn len(&self) -> usize {
        self.src_rows.len()
    }

    /// Whether the plan gathers nothing.
    pub fn is_empty(&self) -> bool {
        self.src_rows.is_empty()
    }

    /// The ring row of each plan row.
    pub fn src_rows(&self) -> &[usize] {
        &self.src_rows
    }

    /// The maximal runs of consecutive ring rows (what the reference slices).
    pub fn runs(&self) -> &[GatherRun] {
        &self.runs
    }

    /// First merged row written.
    pub fn dst_start(&self) -> usize {
        self.dst_start
    }

    /// cos rows, `[rows, head_dim / 2]`.
    pub fn cos(&self) -> &Tensor<2> {
        &self.cos
    }

    /// sin rows, `[rows, head_dim / 2]`.
    pub fn sin(&self) -> &Tensor<2> {
        &self.sin
    }

    /// The ring rows as a device tensor (what the kernel reads).
    pub fn row_tensor(&self) -> &Tensor<1, Int> {
        &self.rows
    }
}

/// The merge gather of one layer: `merged_k[dst + r] = rotate(ring_k[src[r]])`,
/// `merged_v[dst + r] = ring_v[src[r]]` for every plan row, and the plan's
/// [`zeroed`](GatherPlan::zeroed) rows of both set to zero, written into the merged buffers (in
/// place when they are uniquely owned) and returned.
///
/// CUDA: one kernel for K and V (RoPE fused into the copy, the zeroed rows in the same launch).
/// Elsewhere: [`reference::merge_gather`], bitwise reflex-cache's merge of the window.
///
/// # Shapes
/// - `merged_k`, `merged_v`: `[M, KV, hd]`; `ring_k`, `ring_v`: `[R, KV, hd]`; same dtype
///
/// # Errors
/// Mismatched shapes, dtypes or devices; a ring row `≥ R`; `dst_start + rows > M`; zeroed rows
/// beyond `M` or over the gathered rows; cos/sin not `hd/2` wide.
pub fn merge_gather(
    merged_k: Tensor<3>,
    merged_v: Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    plan: &GatherPlan,
) -> Result<(Tensor<3>, Tensor<3>), KernelError> {
    check_gather(&merged_k, &merged_v, ring_k, ring_v, plan)?;
    if plan.is_empty() && plan.zeroed().is_empty() {
        return Ok((merged_k, merged_v));
    }
    #[cfg(feature = "cuda")]
    if !plan.is_empty() && crate::switch::use_kernel(&merged_k) {
        return Ok(crate::cube::merge_gather(
            merged_k, merged_v, ring_k, ring_v, plan,
        ));
    }
    Ok(reference::merge_gather(
        merged_k, merged_v, ring_k, ring_v, plan,
    ))
}

/// [`merge_gather`] plus RoPE of the same rows' queries: `q`'s row `r` is rotated at the plan
/// row's `cos[r]`, `sin[r]` (the denoising loop's `D` write, whose plan rows are the step's
/// suffix rows) → (merged K, merged V, rotated `q`, contiguous).
///
/// CUDA: one kernel for the write and both rotations (the loop's RoPE of Q is then no launch of
/// its own); K and V are [`merge_gather`]'s bits, Q the RoPE kernel's values to one bf16
/// rounding (NVRTC's FMA contraction differs between the kernels). Elsewhere:
/// [`reference::merge_gather`] then [`reference::rotate_half`], bitwise [`merge_gather`] then
/// [`crate::rope`].
///
/// # Shapes
/// - as [`merge_gather`]; `q`: `[rows, H, hd]` (views allowed), same dtype → `[rows, H, hd]`
///
/// # Errors
/// [`merge_gather`]'s; `q` not `[rows, H, hd]` in the merged buffers' dtype and device; a plan
/// that zeroes rows (the loop's `D` writes zero none).
pub fn merge_gather_query(
    merged_k: Tensor<3>,
    merged_v: Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    q: Tensor<3>,
    plan: &GatherPlan,
) -> Result<(Tensor<3>, Tensor<3>, Tensor<3>), KernelError> {
    check_gather(&merged_k, &merged_v, ring_k, ring_v, plan)?;
    if !plan.zeroed().is_empty() {
        return Err(KernelError::Argument(
            "a plan that zeroes rows cannot rotate queries",
        ));
    }
    check_float("q", &q)?;
    check_device("q", &q, &merged_k.device())?;
    let [qr, qh, qd] = q.dims();
    let hd = merged_k.dims()[2];
    if qr != plan.len() || qd != hd {
        return Err(KernelError::Shape {
            what: "q",
            expected: vec![plan.len(), qh, hd],
            got: q.dims().to_vec(),
        });
    }
    if q.dtype() != merged_k.dtype() {
        return Err(KernelError::DType {
            what: "q",
            expected: merged_k.dtype(),
            got: q.dtype(),
        });
    }
    #[cfg(feature = "cuda")]
    if !plan.is_empty() && crate::switch::use_kernel(&merged_k) {
        return Ok(crate::cube::merge_gather_query(
            merged_k, merged_v, ring_k, ring_v, q, plan,
        ));
    }
    let (k, v) = reference::merge_gather(merged_k, merged_v, ring_k, ring_v, plan);
    Ok((k, v, reference::rotate_half(q, plan.cos(), plan.sin())))
}

/// What both gathers check before any work.
fn check_gather(
    merged_k: &Tensor<3>,
    merged_v: &Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    plan: &GatherPlan,
) -> Result<(), KernelError> {
    let device = merged_k.device();
    let [m, kvh, hd] = merged_k.dims();
    let [r, _, _] = ring_k.dims();
    let dtype = merged_k.dtype();
    for (what, t, rows) in [
        ("merged_k", merged_k, m),
        ("merged_v", merged_v, m),
        ("ring_k", ring_k, r),
        ("ring_v", ring_v, r),
    ] {
        check_float(what, t)?;
        check_device(what, t, &device)?;
        if t.dims() != [rows, kvh, hd] {
            return Err(KernelError::Shape {
                what,
                expected: vec![rows, kvh, hd],
                got: t.dims().to_vec(),
            });
        }
        if t.dtype() != dtype {
            return Err(KernelError::DType {
                what,
                expected: dtype,
                got: t.dtype(),
            });
        }
    }
    check_cos_sin(plan.cos(), plan.sin(), plan.len(), hd / 2, &device)?;
    if !hd.is_multiple_of(2) {
        return Err(KernelError::Argument("head_dim must be even"));
    }
    if plan.src_rows().iter().any(|&s| s >= r) {
        return Err(KernelError::Argument("plan reads a row beyond the ring"));
    }
    if plan.dst_start() + plan.len() > m {
        return Err(KernelError::Argument(
            "plan writes beyond the merged buffer",
        ));
    }
    let z = plan.zeroed();
    if !z.is_empty()
        && (z.end > m || (z.start < plan.dst_start() + plan.len() && plan.dst_start() < z.end))
    {
        return Err(KernelError::Argument(
            "plan zeroes rows beyond the merged buffer or over the gathered rows",
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use burn::tensor::TensorData;

    use super::*;
    use crate::oracle::{self, Rng};
    use crate::test_util::{bits, devices, host};

    const KVH: usize = 2;
    const HD: usize = 8;

    fn buf(rows: usize, rng: &mut Rng, device: &Device) -> Tensor<3> {
        Tensor::from_data(
            TensorData::new(rng.normals(rows * KVH * HD, 1.0), [rows, KVH, HD]),
            device,
        )
    }

    #[test]
    fn plan_runs_follow_the_ring_order() {
        let device = Device::flex();
        let table = reflex_cache::RopeTable::new(HD, 10000.0, 32);
        let src = vec![6, 7, 8, 0, 1, 2, 4];
        let (cos, sin) = table.cos_sin(&[1, 2, 3, 4, 5, 6, 7], &device);
        let plan = GatherPlan::new(src, 2, cos, sin).unwrap();
        let runs: Vec<_> = plan
            .runs()
            .iter()
            .map(|r| (r.src.clone(), r.offset))
            .collect();
        assert_eq!(runs, vec![(6..9, 0), (0..3, 3), (4..5, 6)]);
        let (cos, sin) = table.cos_sin(&[1, 2], &device);
        assert!(GatherPlan::new(vec![0, 1, 2], 0, cos, sin).is_err());
    }

    #[test]
    fn gather_is_bitwise_the_caches_rotate_and_assign_and_matches_f64() {
        let (ring_rows, merged_rows, f) = (12, 16, 4);
        let table = reflex_cache::RopeTable::new(HD, 10000.0, 64);
        let mut rng = Rng::new(6);
        for device in devices() {
            let ring_k = buf(ring_rows, &mut rng, &device);
            let ring_v = buf(ring_rows, &mut rng, &device);
            let merged_k = buf(merged_rows, &mut rng, &device);
            let merged_v = buf(merged_rows, &mut rng, &device);
            // Window of 3 frames of 4 rows, oldest in slot 2 (wrapped), after a 3-row prefix.
            let src: Vec<usize> = [2usize, 0, 1]
                .iter()
                .flat_map(|s| s * f..(s + 1) * f)
                .collect();
            let positions: Vec<usize> = (3..3 + src.len()).collect();
            let (cos, sin) = table.cos_sin(&positions, &device);
            let plan = GatherPlan::new(src.clone(), 3, cos.clone(), sin.clone()).unwrap();
            let (gk, gv) =
                merge_gather(merged_k.clone(), merged_v.clone(), &ring_k, &ring_v, &plan).unwrap();
            // What reflex-cache's merge does: per run, slice, rotate, slice_assign.
            let (mut wk, mut wv) = (merged_k.clone(), merged_v.clone());
            for (i, s) in [2usize, 0, 1].iter().enumerate() {
                let rows = s * f..(s + 1) * f;
                let dst = 3 + i * f..3 + (i + 1) * f;
                let c = cos.clone().narrow(0, i * f, f);
                let sn = sin.clone().narrow(0, i * f, f);
                let k =
                    reflex_cache::apply_rotate_half(ring_k.clone().slice([rows.clone()]), &c, &sn);
                wk = wk.slice_assign([dst.clone()], k);
                wv = wv.slice_assign([dst], ring_v.clone().slice([rows]));
            }
            assert_eq!(bits(gk.clone()), bits(wk));
            assert_eq!(bits(gv.clone()), bits(wv));
            // f64: rows outside the plan untouched, rows inside rotated.
            let (c64, s64) = oracle::rope_table(&positions, HD, 10000.0);
            let rk = host(ring_k.clone());
            let gathered: Vec<f64> = src
                .iter()
                .flat_map(|&r| rk[r * KVH * HD..(r + 1) * KVH * HD].to_vec())
                .collect();
            let want = oracle::rope(&gathered, &c64, &s64, src.len(), KVH, HD);
            let got = host(gk.clone().narrow(0, 3, src.len()));
            let (rel, _) = oracle::errors(&got, &want);
            assert!(rel < 2e-6, "rel {rel}");
            assert_eq!(bits(gk.narrow(0, 0, 3)), bits(merged_k.narrow(0, 0, 3)));
            assert_eq!(bits(gv.narrow(0, 15, 1)), bits(merged_v.narrow(0, 15, 1)));
        }
    }

    #[test]
    fn zeroed_rows_are_zero_and_checked() {
        let (ring_rows, merged_rows) = (6, 12);
        let table = reflex_cache::RopeTable::new(HD, 10000.0, 64);
        let mut rng = Rng::new(9);
        for device in devices() {
            let (ring_k, ring_v) = (
                buf(ring_rows, &mut rng, &device),
                buf(ring_rows, &mut rng, &device),
            );
            let (mk, mv) = (
                buf(merged_rows, &mut rng, &device),
                buf(merged_rows, &mut rng, &device),
            );
            let (cos, sin) = table.cos_sin(&[2, 3, 4, 5], &device);
            // The window at rows 2..6, `D` at 6..9 zeroed; rows 9.. untouched.
            let plan = GatherPlan::new(vec![4, 5, 0, 1], 2, cos.clone(), sin.clone()).unwrap();
            let (wk, wv) = merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &plan).unwrap();
            let d = 6..9;
            let zeroed = plan.clone().with_zeroed(d.clone());
            let (gk, gv) = merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &zeroed).unwrap();
            let fill = |t: Tensor<3>| t.slice_fill([d.clone()], 0.0);
            assert_eq!(bits(gk), bits(fill(wk)));
            assert_eq!(bits(gv), bits(fill(wv)));
            for bad in [5..8, 0..3, 10..13] {
                let p = plan.clone().with_zeroed(bad.clone());
                assert!(
                    merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &p).is_err(),
                    "{bad:?}"
                );
            }
            let q = Tensor::<3>::zeros([4, 2, HD], &device);
            assert!(matches!(
                merge_gather_query(mk, mv, &ring_k, &ring_v, q, &zeroed),
                Err(KernelError::Argument(_))
            ));
        }
    }

    #[test]
    fn gather_with_queries_is_bitwise_the_gather_then_rope() {
        let (rows, merged_rows, qh) = (5, 9, 3);
        let table = reflex_cache::RopeTable::new(HD, 10000.0, 64);
        let mut rng = Rng::new(8);
        for device in devices() {
            let (ring_k, ring_v) = (buf(rows, &mut rng, &device), buf(rows, &mut rng, &device));
            let (mk, mv) = (
                buf(merged_rows, &mut rng, &device),
                buf(merged_rows, &mut rng, &device),
            );
            // The queries as a strided view: heads 1..=qh of a packed [rows, qh + 2, HD].
            let packed = Tensor::<3>::from_data(
                TensorData::new(rng.normals(rows * (qh + 2) * HD, 1.0), [rows, qh + 2, HD]),
                &device,
            );
            let q = packed.narrow(1, 1, qh);
            let positions: Vec<usize> = (4..4 + rows).collect();
            let (cos, sin) = table.cos_sin(&positions, &device);
            let plan = GatherPlan::new((0..rows).collect(), 4, cos.clone(), sin.clone()).unwrap();
            let (gk, gv, gq) =
                merge_gather_query(mk.clone(), mv.clone(), &ring_k, &ring_v, q.clone(), &plan)
                    .unwrap();
            let (wk, wv) = merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &plan).unwrap();
            assert_eq!(bits(gk), bits(wk));
            assert_eq!(bits(gv), bits(wv));
            assert_eq!(gq.dims(), [rows, qh, HD]);
            assert_eq!(
                bits(gq.clone()),
                bits(crate::rope(q.clone(), &cos, &sin).unwrap())
            );
            let (c64, s64) = oracle::rope_table(&positions, HD, 10000.0);
            let want = oracle::rope(&host(q.clone()), &c64, &s64, rows, qh, HD);
            let (rel, _) = oracle::errors(&host(gq), &want);
            assert!(rel < 2e-6, "rel {rel}");
            // Queries of other rows, widths or dtypes: typed errors, before any work.
            let short = q.clone().narrow(0, 0, rows - 1);
            assert!(matches!(
                merge_gather_query(mk.clone(), mv.clone(), &ring_k, &ring_v, short, &plan),
                Err(KernelError::Shape { what: "q", .. })
            ));
            let half = q.clone().narrow(2, 0, HD / 2);
            assert!(matches!(
                merge_gather_query(mk.clone(), mv.clone(), &ring_k, &ring_v, half, &plan),
                Err(KernelError::Shape { what: "q", .. })
            ));
            let wide = q.cast(burn::tensor::DType::F64);
            assert!(matches!(
                merge_gather_query(mk, mv, &ring_k, &ring_v, wide, &plan),
                Err(KernelError::DType { what: "q", .. })
            ));
        }
    }

    #[test]
    fn out_of_range_plans_are_typed_errors() {
        let device = Device::flex();
        let mut rng = Rng::new(7);
        let table = reflex_cache::RopeTable::new(HD, 10000.0, 64);
        let (ring_k, ring_v) = (buf(4, &mut rng, &device), buf(4, &mut rng, &device));
        let (mk, mv) = (buf(6, &mut rng, &device), buf(6, &mut rng, &device));
        let (cos, sin) = table.cos_sin(&[0, 1, 2], &device);
        let beyond_ring = GatherPlan::new(vec![2, 3, 4], 0, cos.clone(), sin.clone()).unwrap();
        assert!(merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &beyond_ring).is_err());
        let beyond_merged = GatherPlan::new(vec![0, 1, 2], 4, cos, sin).unwrap();
        assert!(merge_gather(mk.clone(), mv.clone(), &ring_k, &ring_v, &beyond_merged).is_err());
        let narrow = buf(4, &mut rng, &device).narrow(2, 0, 4);
        let (cos, sin) = table.cos_sin(&[0], &device);
        let plan = GatherPlan::new(vec![0], 0, cos, sin).unwrap();
        assert!(matches!(
            merge_gather(mk, mv, &narrow, &ring_v, &plan),
            Err(KernelError::Shape { what: "ring_k", .. })
        ));
    }
}
