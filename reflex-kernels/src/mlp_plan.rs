//! How the fused gated MLP (`kernels/mlp_tc.cu`) covers one problem: its work units, grid,
//! counters and buffers, from the two tensor-core GEMM plans it fuses. Pure bookkeeping, tested
//! without a GPU.

use crate::GluActivation;
use crate::tc_plan::{TcGemmPlan, TcTile};

/// Hidden units one gate/up unit covers: half the skinny tile's packed columns.
pub const MLP_HIDDEN_PER_UNIT: usize = TcTile::SKINNY.bn / 2;
/// Most u32 counters the kernel uses (ticket, CTAs gone, one per down split, one per down
/// column tile); each CTA's slot (thread 0's values for the CTA: 48 KiB of stages leave no
/// static shared memory) follows them.
pub const MLP_MAX_COUNTERS: usize = 256;
/// Most CTAs one launch runs: the slots after the counters.
pub const MLP_MAX_CTAS: usize = 1024;
/// u32s of the counter buffer: the counters, then the slots.
pub const MLP_COUNTER_WORDS: usize = MLP_MAX_COUNTERS + MLP_MAX_CTAS;
/// How the fused MLP asks L2 for its weights (a hint: the same bits in every mode); the
/// discriminant is the kernel's `PF`. Pi0 N=1's loop with the fused MLP, interleaved on one H100
/// (2026-12-22, bench/gpu/RESULTS.md §00000000000000), against the unfused loop's 9.12-9.18 ms:
/// `Off` 10.60 ms at 2 CTAs per SM, `Bulk` 12.27, `Lines` 11.18, `Whole` 10.94 (10.72 at 1 CTA
/// per SM), `Down` 10.69 (**10.40 at 1 CTA per SM**, the defaults).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MlpPrefetch {
    /// No request: the cp.async pipeline's own loads.
    Off = 0,
    /// Hopper's bulk L2 prefetch, one request per weight row segment (64-128 bytes).
    Bulk = 1,
    /// `prefetch.global.L2`, one per 32-byte sector, spread over the CTA's threads.
    Lines = 2,
    /// At the kernel's start, all of gate/up and down in 4 KiB bulk prefetches shared out over
    /// the grid (every byte requested before the first unit runs).
    Whole = 3,
    /// As [`MlpPrefetch::Whole`], down alone (it streams while gate/up runs). The default.
    Down = 4,
}

impl MlpPrefetch {
    /// The default mode (the best measured).
    pub const DEFAULT: Self = Self::Down;
    /// Every mode, in `PF` order.
    const ALL: [Self; 5] = [Self::Off, Self::Bulk, Self::Lines, Self::Whole, Self::Down];

    /// The kernel's `PF` value.
    pub const fn code(self) -> usize {
        self as usize
    }

    /// The mode of a `PF` value ([`MlpPrefetch::code`]); `Off` for any other.
    pub fn from_code(code: usize) -> Self {
        Self::ALL.get(code).copied().unwrap_or(Self::Off)
    }
}

impl Default for MlpPrefetch {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Fused-MLP CTAs per multiprocessor by default ([`crate::set_mlp_ctas_per_sm`] sets another).
/// One measured faster than two (10.40 vs 10.69 ms for Pi0 N=1's loop with [`MlpPrefetch::Down`],
/// H100, 2026-12-22): with two, gate/up units may share a multiprocessor.
pub const MLP_CTAS_PER_SM: usize = 1;

/// The fused `down(act(gate(x))·up(x))` of `m` rows as `mlp_tc.cu` runs it: every gate/up unit
/// is one skinny tile of the unsplit gate/up plan (GLU epilogue), every down unit one split of
/// one skinny tile of the down plan, so the output is bitwise those two launches and the reduce.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TcMlpPlan {
    /// Rows (at most one skinny tile).
    pub m: usize,
    /// Model width: the gate/up's K, the down's N.
    pub d: usize,
    /// Hidden width: the gate/up's N/2, the down's K.
    pub f: usize,
    /// Row stride of `x`, elements.
    pub ldx: usize,
    /// f16 operands (bf16 otherwise).
    pub f16: bool,
    /// The gate branch's activation.
    pub act: GluActivation,
    /// K per down split (the down plan's).
    pub down_ksplit: usize,
    /// Down splits (the down plan's).
    pub down_splits: usize,
    /// CTAs launched (at most one per unit).
    pub grid: usize,
    /// How each unit first asks L2 for its weights ([`crate::set_mlp_prefetch`]).
    pub prefetch: MlpPrefetch,
}

impl TcMlpPlan {
    /// The fusion of `gate_up` (`[M, 2F] = x·[gate | up]`, no split, no bias) and `down`
    /// (`[M, D] = g·Wd`, its splits summed by the reduce kernel or none, no bias) over `slots`
    /// resident CTAs, or `None` when the two do not chain (shapes), either is not on the skinny
    /// tile, or the counters would not fit.
    pub fn new(
        gate_up: &TcGemmPlan,
        down: &TcGemmPlan,
        act: GluActivation,
        slots: usize,
    ) -> Option<Self> {
        let skinny = TcTile::SKINNY;
        let (m, d, f) = (gate_up.m, gate_up.k, gate_up.n / 2);
        let chains = down.m == m
            && down.k == f
            && down.n == d
            && gate_up.n == 2 * f
            && down.lda == f
            && down.ldb == d
            && gate_up.ldb == 2 * f;
        let plain = gate_up.splits == 1
            && !gate_up.has_bias
            && !down.has_bias
            && !down.cluster
            && gate_up.glu.is_none()
            && down.glu.is_none()
            && gate_up.f16 == down.f16;
        let fits = gate_up.tile == skinny
            && down.tile == skinny
            && m <= skinny.bm
            && d.is_multiple_of(8)
            && f.is_multiple_of(16)
            && down.ksplit.is_multiple_of(skinny.bk);
        if !(chains && plain && fits) {
            return None;
        }
        let mut plan = Self {
            m,
            d,
            f,
            ldx: gate_up.lda,
            f16: gate_up.f16,
            act,
            down_ksplit: down.ksplit,
            down_splits: down.splits,
            grid: 0,
            prefetch: MlpPrefetch::default(),
        };
        if plan.counters() > MLP_MAX_COUNTERS {
            return None;
        }
        plan.grid = plan.units().min(slots.max(1)).min(MLP_MAX_CTAS);
        Some(plan)
    }

    /// The same plan with each unit's L2 requests for its weights made as `prefetch` says.
    pub fn with_prefetch(self, prefetch: MlpPrefetch) -> Self {
        Self { prefetch, ..self }
    }

    /// Gate/up units (hidden units in groups of [`MLP_HIDDEN_PER_UNIT`]).
    pub fn gate_up_units(&self) -> usize {
        self.f.div_ceil(MLP_HIDDEN_PER_UNIT)
    }

    /// Down column tiles.
    pub fn down_tiles(&self) -> usize {
        self.d.div_ceil(TcTile::SKINNY.bn)
    }

    /// Work units: the gate/up units, then every (split, column tile) of the down GEMM.
    pub fn units(&self) -> usize {
        self.gate_up_units() + self.down_splits * self.down_tiles()
    }

    /// u32 counters the kernel reads and leaves zero.
    pub fn counters(&self) -> usize {
        2 + self.down_splits + self.down_tiles()
    }

    /// 16-bit elements of the scratch `act(gate)·up` `[M, F]`.
    pub fn scratch_len(&self) -> usize {
        self.m * self.f
    }

    /// f32 elements of the down splits' partials `[splits, M, D]`; 0 with one split.
    pub fn workspace_len(&self) -> usize {
        if self.down_splits > 1 {
            self.down_splits * self.m * self.d
        } else {
            0
        }
    }

    /// The `#define`s the kernel text is compiled with.
    pub fn defines(&self) -> String {
        let glu = match self.act {
            GluActivation::GeluTanh => 1,
            GluActivation::Silu => 2,
        };
        [
            ("M", self.m),
            ("D", self.d),
            ("F", self.f),
            ("LDX", self.ldx),
            ("F16", self.f16 as usize),
            ("GLU", glu),
            ("DKS", self.down_ksplit),
            ("DSPLITS", self.down_splits),
            ("PF", self.prefetch.code()),
            ("SLOTS", MLP_MAX_COUNTERS),
        ]
        .iter()
        .map(|(k, v)| format!("#define {k} {v}\n"))
        .collect()
    }

    /// Pi0's expert MLP (bf16, 51 rows, width 1024, hidden 4096) on `sms` multiprocessors with
    /// the default GEMM planner, `ctas_per_sm` fused CTAs each.
    pub fn pi0_expert(sms: usize, ctas_per_sm: usize) -> Self {
        let gate_up = TcGemmPlan::new([51, 8192, 1024], 1024, 8192, false, false, sms)
            .expect("Pi0's gate/up fits the GEMM");
        let down = TcGemmPlan::new([51, 1024, 4096], 4096, 1024, false, false, sms)
            .expect("Pi0's down fits the GEMM");
        Self::new(&gate_up, &down, GluActivation::GeluTanh, sms * ctas_per_sm)
            .expect("Pi0's expert MLP fits the fused kernel")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plans(m: usize, d: usize, f: usize) -> (TcGemmPlan, TcGemmPlan) {
        (
            TcGemmPlan::new([m, 2 * f, d], d, 2 * f, false, false, 132).unwrap(),
            TcGemmPlan::new([m, d, f], f, d, false, false, 132).unwrap(),
        )
    }

    #[test]
    fn pi0s_expert_mlp_is_128_gate_up_units_then_8_splits_of_16_tiles() {
        let p = TcMlpPlan::pi0_expert(132, 2);
        assert_eq!(p.prefetch, MlpPrefetch::Down);
        assert_eq!((p.m, p.d, p.f, p.ldx), (51, 1024, 4096, 1024));
        assert_eq!(p.gate_up_units(), 128);
        assert_eq!((p.down_splits, p.down_ksplit, p.down_tiles()), (8, 512, 16));
        assert_eq!(p.units(), 256);
        assert_eq!(p.grid, 256, "one unit per CTA at two CTAs per SM");
        assert_eq!(TcMlpPlan::pi0_expert(132, 1).grid, 132);
        assert_eq!(p.counters(), 2 + 8 + 16);
        assert_eq!(p.workspace_len(), 8 * 51 * 1024);
        assert_eq!(p.scratch_len(), 51 * 4096);
        let defs = p.defines();
        for want in [
            "#define DKS 512\n",
            "#define DSPLITS 8\n",
            "#define GLU 1\n",
            "#define PF 4\n",
        ] {
            assert!(defs.contains(want), "{want:?} in {defs}");
        }
        for pf in MlpPrefetch::ALL {
            assert_eq!(MlpPrefetch::from_code(pf.code()), pf);
        }
        for (pf, code) in [
            (MlpPrefetch::Off, 0),
            (MlpPrefetch::Bulk, 1),
            (MlpPrefetch::Lines, 2),
            (MlpPrefetch::Whole, 3),
            (MlpPrefetch::Down, 4),
        ] {
            assert!(
                p.with_prefetch(pf)
                    .defines()
                    .contains(&format!("#define PF {code}\n"))
            );
        }
    }

    #[test]
    fn the_down_splits_are_the_down_plans() {
        // A wider model: the down GEMM covers the device without splits.
        let (gu, down) = plans(50, 8192, 4096);
        assert_eq!(down.splits, 1);
        let p = TcMlpPlan::new(&gu, &down, GluActivation::Silu, 264).unwrap();
        assert_eq!((p.down_splits, p.down_ksplit), (1, 4096));
        assert_eq!(p.workspace_len(), 0);
        assert!(p.defines().contains("#define GLU 2\n"));
    }

    #[test]
    fn plans_that_do_not_chain_or_split_the_gate_up_are_refused() {
        let (gu, down) = plans(51, 1024, 4096);
        let act = GluActivation::GeluTanh;
        assert!(TcMlpPlan::new(&gu, &down, act, 264).is_some());
        // Down's K is not the hidden width.
        let (_, other) = plans(51, 1024, 2048);
        assert!(TcMlpPlan::new(&gu, &other, act, 264).is_none());
        // A split gate/up (SmolVLA-like: few packed tiles) is not one GLU tile per unit.
        let (gu_split, down_s) = plans(50, 720, 2048);
        assert!(gu_split.splits > 1);
        assert!(TcMlpPlan::new(&gu_split, &down_s, act, 264).is_none());
        // Cluster-summed down splits, biases and the wide tile are other kernels.
        assert!(TcMlpPlan::new(&gu, &down.with_cluster(true), act, 264).is_none());
        let biased = TcGemmPlan {
            has_bias: true,
            ..down
        };
        assert!(TcMlpPlan::new(&gu, &biased, act, 264).is_none());
        let (gu_wide, down_wide) = plans(65, 1024, 4096);
        assert!(TcMlpPlan::new(&gu_wide, &down_wide, act, 264).is_none());
    }
}
