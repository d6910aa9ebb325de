//! The tensor-core GEMM's A/B flags, shared by `reflex bench` and `reflex selftest`: each sets
//! its `reflex_kernels` switch only when given, so the library's default stands otherwise.

/// `--gemm-reduce`, `--gemm-glu`, `--gemm-ctas-per-sm`, `--l2-prefetch`, `--fused-mlp`,
/// `--mlp-ctas-per-sm`, `--mlp-prefetch`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GemmArgs {
    /// How the tensor-core GEMM sums its K splits (the expert's few rows split K): `kernel`, a
    /// second reduce kernel over an f32 workspace, or `cluster`, the splits of one tile as a
    /// thread-block cluster summing through distributed shared memory (sm_90), the same bits.
    /// Default: the library's (`reflex_kernels::gemm_cluster_reduce`). An A/B knob.
    #[arg(long, value_enum)]
    pub gemm_reduce: Option<GemmReduce>,
    /// The gated MLP's activation: `fused` into the packed gate/up GEMM's epilogue where its
    /// plan allows (no split, or splits summed in a cluster), or a `separate` GLU kernel.
    /// Default: the library's (`reflex_kernels::gemm_glu`). An A/B knob.
    #[arg(long, value_enum)]
    pub gemm_glu: Option<GemmGlu>,
    /// CTAs per multiprocessor the tensor-core GEMM's split planner aims at (default 1): more
    /// splits, more weight bytes in flight. An A/B knob.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=8))]
    pub gemm_ctas_per_sm: Option<u16>,
    /// What the denoising loop warms in L2 after each layer's QKV projection: `layer` (the
    /// output projection, gate/up, down and the next layer's QKV), `attention` (the output
    /// projection and gate/up), `layer-kv` (`layer` and the next layer's merged keys and values)
    /// or `off`. Default: the library's (`reflex_kernels::l2_prefetch`, off).
    /// An A/B knob; results do not depend on it.
    #[arg(long, value_enum)]
    pub l2_prefetch: Option<L2PrefetchArg>,
    /// The expert's gated MLP (gate/up, GLU, down and its split sum) in one launch where it fits
    /// (`on`: at most 64 rows, packed weights, bf16/f16 on CUDA; the tensor-core GEMM's bits,
    /// not cuBLASLt's) or as separate projections (`off`). Default: the library's
    /// (`reflex_kernels::fused_mlp`, off: Pi0 N=1's loop measured 1.14× slower with it on an
    /// H100). An A/B knob.
    #[arg(long, value_enum)]
    pub fused_mlp: Option<crate::commands::bench::OnOff>,
    /// The fused MLP's CTAs per multiprocessor (default 1): how many of its work units run at
    /// once. The same bits at any count. An A/B knob.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=8))]
    pub mlp_ctas_per_sm: Option<u16>,
    /// How the fused MLP asks L2 for its weights: `off`; per unit for its own slice, `bulk`
    /// (Hopper's bulk prefetch, one request per weight row) or `lines` (`prefetch.global.L2`,
    /// one per 32-byte sector); at the start, all of gate/up and down (`whole`) or down alone
    /// (`down`, the default). The same bits in every mode. An A/B knob.
    #[arg(long, value_enum)]
    pub mlp_prefetch: Option<MlpPrefetchArg>,
}

/// `--l2-prefetch`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum L2PrefetchArg {
    /// No prefetch.
    Off,
    /// The output projection and gate/up.
    Attention,
    /// The rest of the layer and the next layer's QKV.
    Layer,
    /// `layer`, and the next layer's merged keys and values.
    LayerKv,
}

impl From<L2PrefetchArg> for reflex_kernels::L2Prefetch {
    fn from(a: L2PrefetchArg) -> Self {
        match a {
            L2PrefetchArg::Off => Self::Off,
            L2PrefetchArg::Attention => Self::Attention,
            L2PrefetchArg::Layer => Self::Layer,
            L2PrefetchArg::LayerKv => Self::LayerKv,
        }
    }
}

/// `--mlp-prefetch`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MlpPrefetchArg {
    /// No request.
    Off,
    /// One bulk prefetch per weight row.
    Bulk,
    /// One `prefetch.global.L2` per 32-byte sector.
    Lines,
    /// All of both weights, at the start.
    Whole,
    /// All of down, at the start.
    Down,
}

impl From<MlpPrefetchArg> for reflex_kernels::mlp_plan::MlpPrefetch {
    fn from(a: MlpPrefetchArg) -> Self {
        match a {
            MlpPrefetchArg::Off => Self::Off,
            MlpPrefetchArg::Bulk => Self::Bulk,
            MlpPrefetchArg::Lines => Self::Lines,
            MlpPrefetchArg::Whole => Self::Whole,
            MlpPrefetchArg::Down => Self::Down,
        }
    }
}

/// `--gemm-reduce`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GemmReduce {
    /// `reflex_gemm_reduce` after the GEMM.
    Kernel,
    /// A thread-block cluster per output tile.
    Cluster,
}

/// `--gemm-glu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GemmGlu {
    /// `act(gate)·up` in the GEMM's epilogue.
    Fused,
    /// The GEMM writes gate and up; a GLU kernel follows.
    Separate,
}

impl GemmArgs {
    /// Sets the switches that were given.
    pub fn apply(&self) {
        if let Some(r) = self.gemm_reduce {
            reflex_kernels::set_gemm_cluster_reduce(r == GemmReduce::Cluster);
        }
        if let Some(g) = self.gemm_glu {
            reflex_kernels::set_gemm_glu(g == GemmGlu::Fused);
        }
        if let Some(n) = self.gemm_ctas_per_sm {
            reflex_kernels::set_gemm_ctas_per_sm(n.into());
        }
        if let Some(p) = self.l2_prefetch {
            reflex_kernels::set_l2_prefetch(p.into());
        }
        use crate::commands::bench::OnOff;
        if let Some(p) = self.fused_mlp {
            reflex_kernels::set_fused_mlp(p == OnOff::On);
        }
        if let Some(n) = self.mlp_ctas_per_sm {
            reflex_kernels::set_mlp_ctas_per_sm(n.into());
        }
        if let Some(p) = self.mlp_prefetch {
            reflex_kernels::set_mlp_prefetch(p.into());
        }
    }
}
