//! How the tensor-core kernels (`kernels/gemm_tc.cu`, `kernels/attention_tc.cu`) cover one
//! problem: tiles, splits, grids, the text of their `#define`s. Pure bookkeeping, tested without
//! a GPU.

/// A CTA tile and its warp tiling.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TcTile {
    /// Rows of the CTA tile.
    pub bm: usize,
    /// Columns of the CTA tile.
    pub bn: usize,
    /// K depth of one pipeline stage.
    pub bk: usize,
    /// Rows of one warp's tile.
    pub wm: usize,
    /// Columns of one warp's tile.
    pub wn: usize,
    /// cp.async pipeline stages (all of them in 48 KiB of static shared memory).
    pub stages: usize,
}

impl TcTile {
    /// Few rows (the expert's 50-51 action tokens): 4 warps, a 64-deep K stage so each copy
    /// round moves whole 128-byte weight rows.
    pub const SKINNY: Self = Self {
        bm: 64,
        bn: 64,
        bk: 64,
        wm: 32,
        wn: 32,
        stages: 3,
    };
    /// Many rows (prefix, vision tower): 8 warps of 64×32.
    pub const WIDE: Self = Self {
        bm: 128,
        bn: 128,
        bk: 32,
        wm: 64,
        wn: 32,
        stages: 3,
    };

    /// Threads of one CTA.
    pub fn threads(&self) -> usize {
        (self.bm / self.wm) * (self.bn / self.wn) * 32
    }

    /// Static shared memory of one CTA, bytes (16-bit operands).
    pub fn shared_bytes(&self) -> usize {
        self.stages * (self.bm * self.bk + self.bk * self.bn) * 2
    }
}

/// One problem `out[M, N] = x[M, K]·w[K, N] (+ bias[N])` as the kernel runs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TcGemmPlan {
    /// The tile.
    pub tile: TcTile,
    /// Rows of `x` and `out`.
    pub m: usize,
    /// Columns of `w` and `out`.
    pub n: usize,
    /// Inner dimension.
    pub k: usize,
    /// Row stride of `x`, elements.
    pub lda: usize,
    /// Row stride of `w`, elements.
    pub ldb: usize,
    /// K per split (a multiple of the tile's `bk`).
    pub ksplit: usize,
    /// K splits (`grid.z`); above 1 the kernel writes f32 partials and a reduce kernel sums them.
    pub splits: usize,
    /// Whether a bias is added.
    pub has_bias: bool,
    /// f16 operands (bf16 otherwise).
    pub f16: bool,
    /// The splits of one output tile sum in a thread-block cluster (no workspace, no reduce
    /// kernel); only with `splits` in `2..=`[`MAX_CLUSTER_SPLITS`].
    pub cluster: bool,
    /// The gated activation fused into the epilogue: `w` is a packed `[gate | up]` and the
    /// output `[M, N/2]` is `act(gate)·up`; only without splits or with `cluster`.
    pub glu: Option<crate::GluActivation>,
}

/// Most splits one cluster sums (the portable cluster size).
pub const MAX_CLUSTER_SPLITS: usize = 8;

/// Most K splits (each split's partials are `M·N` f32 written and read once more).
const MAX_SPLITS: usize = 16;
/// Fewest K tiles one split runs, so its pipeline fills.
const MIN_TILES_PER_SPLIT: usize = 4;

impl TcGemmPlan {
    /// The plan for a problem, or `None` when the kernel cannot take it: an empty dimension, or
    /// `K`, `N` or a row stride not a multiple of 8 (16-byte copies of 16-bit elements).
    /// `sms` is the device's streaming multiprocessor count: problems with fewer output tiles
    /// than half of it split K so the grid covers the device.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        [m, n, k]: [usize; 3],
        lda: usize,
        ldb: usize,
        has_bias: bool,
        f16: bool,
        sms: usize,
    ) -> Option<Self> {
        let aligned = [k, n, lda, ldb].iter().all(|v| v.is_multiple_of(8));
        if m == 0 || n == 0 || k == 0 || !aligned || lda < k || ldb < n {
            return None;
        }
        let tile = if m <= TcTile::SKINNY.bm {
            TcTile::SKINNY
        } else {
            TcTile::WIDE
        };
        let tiles = m.div_ceil(tile.bm) * n.div_ceil(tile.bn);
        let k_tiles = k.div_ceil(tile.bk);
        let mut per_split = k_tiles;
        if tiles * 2 <= sms {
            let want = sms.div_ceil(tiles).min(MAX_SPLITS);
            per_split = k_tiles.div_ceil(want).max(MIN_TILES_PER_SPLIT).min(k_tiles);
        }
        let splits = k_tiles.div_ceil(per_split);
        Some(Self {
            tile,
            m,
            n,
            k,
            lda,
            ldb,
            ksplit: per_split * tile.bk,
            splits,
            has_bias,
            f16,
            cluster: false,
            glu: None,
        })
    }

    /// The same problem with its splits summed in a cluster (`true`) or by the reduce kernel.
    /// A plan of more splits than a cluster holds is re-split into
    /// [`MAX_CLUSTER_SPLITS`]; one without splits, or whose tile's f32 partials do not fit in
    /// its A stages (the wide tile), is left as it is.
    pub fn with_cluster(mut self, cluster: bool) -> Self {
        let t = self.tile;
        let fits = t.bm * (t.bn + 8) * 4 <= t.stages * t.bm * t.bk * 2;
        if !cluster || self.splits == 1 || !fits {
            self.cluster = false;
            return self;
        }
        if self.splits > MAX_CLUSTER_SPLITS {
            let k_tiles = self.k.div_ceil(t.bk);
            let per_split = k_tiles.div_ceil(MAX_CLUSTER_SPLITS);
            self.ksplit = per_split * t.bk;
            self.splits = k_tiles.div_ceil(per_split);
        }
        self.cluster = self.splits > 1;
        self
    }

    /// The same problem with `act(gate)·up` fused into the epilogue (`w` packed `[gate | up]`),
    /// or `None` when the kernel cannot: `N` not a multiple of 16, or splits summed by the
    /// reduce kernel (see [`TcGemmPlan::with_cluster`]).
    pub fn with_glu(mut self, act: crate::GluActivation) -> Option<Self> {
        if !self.n.is_multiple_of(16) || (self.splits > 1 && !self.cluster) {
            return None;
        }
        self.glu = Some(act);
        Some(self)
    }

    /// Columns of the output: `N`, or `N/2` with a GLU.
    pub fn out_cols(&self) -> usize {
        if self.glu.is_some() {
            self.n / 2
        } else {
            self.n
        }
    }

    /// f32 elements of the split workspace the reduce kernel sums; 0 when there is none (no
    /// splits, or a cluster).
    pub fn workspace_len(&self) -> usize {
        if self.splits > 1 && !self.cluster {
            self.splits * self.m * self.n
        } else {
            0
        }
    }

    /// The GEMM kernel's grid: `(N tiles, M tiles, splits)`.
    pub fn grid(&self) -> [u32; 3] {
        [
            self.n.div_ceil(self.tile.bn) as u32,
            self.m.div_ceil(self.tile.bm) as u32,
            self.splits as u32,
        ]
    }

    /// The reduce kernel's grid (256 threads, four outputs each); only launched when
    /// `splits > 1`.
    pub fn reduce_grid(&self) -> u32 {
        (self.m * self.n / 4).div_ceil(256) as u32
    }

    /// The `#define`s the kernel text is compiled with (they also key its compilation cache).
    pub fn defines(&self) -> String {
        let t = &self.tile;
        let values = [
            ("BM", t.bm),
            ("BN", t.bn),
            ("BK", t.bk),
            ("WM", t.wm),
            ("WN", t.wn),
            ("STAGES", t.stages),
            ("M", self.m),
            ("N", self.n),
            ("K", self.k),
            ("LDA", self.lda),
            ("LDB", self.ldb),
            ("KSPLIT", self.ksplit),
            ("SPLITS", self.splits),
            ("HAS_BIAS", self.has_bias as usize),
            ("F16", self.f16 as usize),
            ("CLUSTER", self.cluster as usize),
            (
                "GLU",
                match self.glu {
                    None => 0,
                    Some(crate::GluActivation::GeluTanh) => 1,
                    Some(crate::GluActivation::Silu) => 2,
                },
            ),
        ];
        values
            .iter()
            .map(|(k, v)| format!("#define {k} {v}\n"))
            .collect()
    }
}

/// Whether the attention kernel takes `dtype` tensors of head dim `head_dim` (given heads that
/// KV heads divide, which the public function checks): 16-bit, and a head dim it pads (a
/// multiple of 8 up to 256). The callers also check the switch and the device.
pub fn attention_tensor_cores(dtype: burn::tensor::DType, head_dim: usize) -> bool {
    use burn::tensor::DType;
    matches!(dtype, DType::BF16 | DType::F16) && attention_head_dim(head_dim)
}

/// Head dims the attention kernel pads to its tile width.
fn attention_head_dim(head_dim: usize) -> bool {
    head_dim.is_multiple_of(8) && (8..=256).contains(&head_dim)
}

/// Rows (query token × group head pairs) of one attention CTA.
pub const ATTN_ROWS: usize = 64;
/// Keys of one attention tile.
pub const ATTN_KEYS: usize = 16;
/// Fewest keys one attention split takes, by default ([`crate::set_attention_min_keys`] sets
/// another for an A/B: fewer keys per split fill more multiprocessors at short contexts, for
/// more partials to combine).
pub const ATTN_MIN_KEYS_PER_SPLIT: usize = 64;
/// Attention CTAs resident per multiprocessor: the pipelined kernel's 219 registers × 128 threads
/// leave room for 2 (3 would need `__launch_bounds__(128, 3)`, which spills 200 bytes). The
/// split count fills one wave of these slots and never spills into a second one; half the
/// splits at Pi0 N=10 (1 per SM, or at least 320 keys each) made the loop 1.06-1.08× slower
/// (H100, 2026-12-22). The default of [`crate::attention_ctas_per_sm`], which the CUDA launch
/// passes on as `slots`.
pub const ATTN_CTAS_PER_SM: usize = 2;

/// One attention problem as `attention_tc.cu` runs it: `q` `[B, Tq, H, hd]`, `k`/`v`
/// `[B, Tk, KV, hd]` with element strides over (batch, token, head), an optional mask
/// `[B or 1, Tq, Tk]`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct TcAttentionPlan {
    /// Batch.
    pub batch: usize,
    /// Query tokens.
    pub tq: usize,
    /// Keys.
    pub tk: usize,
    /// Query heads.
    pub heads: usize,
    /// KV heads (they divide `heads`).
    pub kv_heads: usize,
    /// Head dim.
    pub head_dim: usize,
    /// `q`, `k`, `v` element strides over (batch, token, head).
    pub strides: [[usize; 3]; 3],
    /// The mask's element type (`"unsigned char"`, `"unsigned int"`) and batch stride (0: one
    /// mask for all), if any.
    pub mask: Option<(&'static str, usize)>,
    /// Keys per split (a multiple of [`ATTN_KEYS`]).
    pub per_split: usize,
    /// Key splits; above 1 a combine kernel merges the partials.
    pub splits: usize,
    /// f16 operands (bf16 otherwise).
    pub f16: bool,
    /// Split partials stored normalised in the operand type rather than f32: half the bytes
    /// the combine reads ([`crate::set_attention_partials_16bit`]).
    pub part16: bool,
    /// S = Q·Kᵀ accumulated in four independent mma chains rather than two
    /// ([`crate::set_attention_s_chains4`]).
    pub chains4: bool,
    /// The double-buffered kernel (`reflex_attn_tc_db`: half of Q in registers, two K/V slots,
    /// one barrier per tile; [`crate::set_attention_double_buffer`]); only for padded head dims
    /// of 128 and up.
    pub double_buffer: bool,
    /// Adjacent lanes of the combine kernel per output (1, 2, 4 or 8), each summing every
    /// `combine_lanes`-th split ([`crate::set_attention_combine_lanes`]).
    pub combine_lanes: usize,
    /// Each CTA first asks L2 for its share of the split's K and V past the first tile
    /// ([`crate::set_attention_kv_prefetch`]).
    pub kv_prefetch: bool,
    /// Each tile's mask bytes are loaded during the tile before
    /// ([`crate::set_attention_mask_lookahead`]).
    pub mask_lookahead: bool,
    /// The double-buffered kernel issues each next tile's copies before S rather than after it
    /// ([`crate::set_attention_kv_early`]); the single-buffered kernel ignores it.
    pub kv_early: bool,
    /// Each row block runs as two double-buffered CTAs, each with every score but half of V's
    /// columns and of the output (half the accumulators per thread, twice the CTAs;
    /// [`crate::set_attention_head_split`]). The same bits as one CTA per row block under the
    /// same key splits.
    pub head_split: bool,
}

/// Most lanes the combine spreads one output's splits over.
pub const ATTN_COMBINE_MAX_LANES: usize = 8;
/// Fewest splits each combine lane sums before another lane is worth its shuffles.
pub const ATTN_COMBINE_SPLITS_PER_LANE: usize = 4;
/// Fewest splits the combine spreads over lanes. Pi0 N=10's 36 splits over 8 lanes made its
/// loop 1.023× faster (H100, 2026-12-22); N=1's 8 over 2 lanes measured 1.025× slower in the
/// combine's first form and was not measured in this one, so it keeps one lane.
pub const ATTN_COMBINE_MIN_SPLITS: usize = 16;

impl TcAttentionPlan {
    /// The plan, or `None` when the kernel cannot take the problem: a head dim that is not a
    /// multiple of 8 up to 256 (the kernel pads it to a multiple of 64), heads that KV heads do
    /// not divide, no keys or queries, or a stride that breaks 16-byte head rows. `slots`: the
    /// CTAs the device holds at once (multiprocessors × [`crate::attention_ctas_per_sm`]); the
    /// key splits fill at most one wave of them, each of at least `min_keys` keys
    /// ([`crate::attention_min_keys`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        [batch, tq, tk, heads, kv_heads, head_dim]: [usize; 6],
        strides: [[usize; 3]; 3],
        mask: Option<(&'static str, usize)>,
        f16: bool,
        slots: usize,
        min_keys: usize,
    ) -> Option<Self> {
        let fits = attention_head_dim(head_dim)
            && kv_heads > 0
            && heads % kv_heads == 0
            && batch * tq * tk > 0
            && strides.iter().flatten().all(|s| s.is_multiple_of(8));
        if !fits {
            return None;
        }
        let group = heads / kv_heads;
        let base = (tq * group).div_ceil(ATTN_ROWS) * batch * kv_heads;
        // Whole waves only: a split past the resident slots would start a second, mostly idle wave.
        let want = slots / base;
        let splits = want.clamp(1, (tk / min_keys.max(1)).max(1));
        let per_split = tk.div_ceil(splits).next_multiple_of(ATTN_KEYS);
        Some(Self {
            batch,
            tq,
            tk,
            heads,
            kv_heads,
            head_dim,
            strides,
            mask,
            per_split,
            splits: tk.div_ceil(per_split),
            f16,
            part16: false,
            chains4: false,
            double_buffer: false,
            combine_lanes: 1,
            kv_prefetch: false,
            mask_lookahead: false,
            kv_early: false,
            head_split: false,
        })
    }

    /// The same plan on the double-buffered kernel (`true`, where the head dim pads to 128 or
    /// more; otherwise it stays on the single-buffered one) or the single-buffered one.
    pub fn with_double_buffer(self, double_buffer: bool) -> Self {
        let fits = self.head_dim.next_multiple_of(64) >= 128;
        let double_buffer = double_buffer && fits;
        Self {
            double_buffer,
            // Only the double-buffered kernel splits V's columns.
            head_split: self.head_split && double_buffer,
            ..self
        }
    }

    /// The partial kernel's entry point in `attention_tc.cu`.
    pub fn entry(&self) -> &'static str {
        if self.double_buffer {
            "reflex_attn_tc_db"
        } else {
            "reflex_attn_tc"
        }
    }

    /// The same plan with S in four mma chains (`true`) or two.
    pub fn with_chains4(self, chains4: bool) -> Self {
        Self { chains4, ..self }
    }

    /// The same plan with the combine's splits spread over several lanes per output (`true`,
    /// from [`ATTN_COMBINE_MIN_SPLITS`] splits: the largest power of two up to
    /// [`ATTN_COMBINE_MAX_LANES`] that leaves each lane at least
    /// [`ATTN_COMBINE_SPLITS_PER_LANE`] splits) or one lane per output.
    pub fn with_combine_lanes(self, spread: bool) -> Self {
        let mut lanes = 1;
        while spread
            && self.splits >= ATTN_COMBINE_MIN_SPLITS
            && lanes < ATTN_COMBINE_MAX_LANES
            && self.splits >= 2 * lanes * ATTN_COMBINE_SPLITS_PER_LANE
        {
            lanes *= 2;
        }
        Self {
            combine_lanes: lanes,
            ..self
        }
    }

    /// The same plan with the split's K and V prefetched into L2 at each CTA's start (`true`) or
    /// not. Only a hint: the arithmetic and its order are the same.
    pub fn with_kv_prefetch(self, kv_prefetch: bool) -> Self {
        Self {
            kv_prefetch,
            ..self
        }
    }

    /// The same plan with each tile's mask bytes loaded a tile ahead (`true`) or at the tile's
    /// start. The same bits either way.
    pub fn with_mask_lookahead(self, mask_lookahead: bool) -> Self {
        Self {
            mask_lookahead,
            ..self
        }
    }

    /// The same plan with the double-buffered kernel's next-tile copies issued before S
    /// (`true`) or after it. The same bits either way.
    pub fn with_kv_early(self, kv_early: bool) -> Self {
        Self { kv_early, ..self }
    }

    /// The same plan with each row block's V columns split over two CTAs (`true`, on the
    /// double-buffered kernel where the padded head dim is a multiple of 128; otherwise as it
    /// is), its key splits halved while the doubled row blocks would not fit one wave of
    /// `slots` resident CTAs (as [`TcAttentionPlan::new`] took them).
    pub fn with_head_split(self, head_split: bool, slots: usize) -> Self {
        let fits = self.double_buffer && self.head_dim.next_multiple_of(64).is_multiple_of(128);
        if !head_split || !fits {
            return Self {
                head_split: false,
                ..self
            };
        }
        let blocks = 2 * self.rows().div_ceil(ATTN_ROWS) * self.batch * self.kv_heads;
        let (mut per_split, mut splits) = (self.per_split, self.splits);
        while splits > 1 && splits * blocks > slots {
            per_split = self
                .tk
                .div_ceil(splits.div_ceil(2))
                .next_multiple_of(ATTN_KEYS);
            splits = self.tk.div_ceil(per_split);
        }
        Self {
            head_split: true,
            per_split,
            splits,
            ..self
        }
    }

    /// CTAs of one row block: 2 with [`TcAttentionPlan::head_split`], else 1.
    pub fn row_block_ctas(&self) -> usize {
        if self.head_split { 2 } else { 1 }
    }

    /// The same plan with its split partials in the operand type (`true`) or f32.
    pub fn with_part16(self, part16: bool) -> Self {
        Self { part16, ..self }
    }

    /// The plan of Pi0's expert attention in the loop (bf16): 51 query tokens × 8 heads over
    /// `tk` keys of one KV head of 256, q a view of the packed QKV output (rows of 2,560), a
    /// byte mask, the default split size, `slots` resident CTAs.
    pub fn pi0_expert(tk: usize, slots: usize) -> Self {
        let q = [51 * 2560, 2560, 256];
        let kv = [tk * 256, 256, 256];
        Self::new(
            [1, 51, tk, 8, 1, 256],
            [q, kv, kv],
            Some(("unsigned char", 0)),
            false,
            slots,
            ATTN_MIN_KEYS_PER_SPLIT,
        )
        .expect("Pi0's expert attention fits the kernel")
    }

    /// `(token, head)` rows of one KV head's group.
    pub fn rows(&self) -> usize {
        self.tq * (self.heads / self.kv_heads)
    }

    /// The partial kernel's grid: `(splits, row blocks × their CTAs, batch·KV heads)`.
    pub fn grid(&self) -> [u32; 3] {
        [
            self.splits as u32,
            (self.rows().div_ceil(ATTN_ROWS) * self.row_block_ctas()) as u32,
            (self.batch * self.kv_heads) as u32,
        ]
    }

    /// f32 elements of the split partials (accumulators, then max and sum per row); 0 without
    /// a split.
    pub fn partial_len(&self) -> usize {
        if self.splits == 1 {
            return 0;
        }
        // 16-bit partials: two per f32 element (head dims are multiples of 8).
        let acc = if self.part16 {
            self.head_dim / 2
        } else {
            self.head_dim
        };
        self.splits * self.batch * self.kv_heads * self.rows() * (acc + 2)
    }

    /// The combine kernel's grid (256 threads; `combine_lanes` of them per four head-dim
    /// elements).
    pub fn combine_grid(&self) -> u32 {
        let quads = self.batch * self.kv_heads * self.rows() * self.head_dim / 4;
        (quads * self.combine_lanes).div_ceil(256) as u32
    }

    /// The `#define`s the kernel text is compiled with.
    pub fn defines(&self) -> String {
        let [qs, ks, vs] = self.strides;
        let (mask_t, mask_bs) = self.mask.unwrap_or(("unsigned char", 0));
        let mut text = format!("#define MASK_T {mask_t}\n");
        let values = [
            ("HD", self.head_dim),
            ("HDP", self.head_dim.next_multiple_of(64)),
            ("G", self.heads / self.kv_heads),
            ("TQ", self.tq),
            ("TK", self.tk),
            ("KVH", self.kv_heads),
            ("BATCH", self.batch),
            ("QS0", qs[0]),
            ("QS1", qs[1]),
            ("QS2", qs[2]),
            ("KS0", ks[0]),
            ("KS1", ks[1]),
            ("KS2", ks[2]),
            ("VS0", vs[0]),
            ("VS1", vs[1]),
            ("VS2", vs[2]),
            ("HAS_MASK", self.mask.is_some() as usize),
            ("MASK_BS", mask_bs),
            ("PER", self.per_split),
            ("SPLITS", self.splits),
            ("F16", self.f16 as usize),
            ("PART16", self.part16 as usize),
            ("CHAINS4", self.chains4 as usize),
            ("CLANES", self.combine_lanes),
            ("KVPF", self.kv_prefetch as usize),
            ("MASKLA", self.mask_lookahead as usize),
            ("KVEARLY", self.kv_early as usize),
            ("VSPLIT", self.row_block_ctas()),
        ];
        for (k, v) in values {
            text += &format!("#define {k} {v}\n");
        }
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H100_SMS: usize = 132;

    /// Asserts that `defines` writes exactly the names `kernel`'s `#if !defined(…)` guard
    /// requires (in any order), and that the guard is there at all.
    fn assert_defines_match(kernel: &str, defines: &str) {
        let mut want: Vec<&str> = kernel
            .split("!defined(")
            .skip(1)
            .map(|rest| rest.split(')').next().unwrap())
            .collect();
        let mut got: Vec<&str> = defines
            .lines()
            .map(|l| l.split_whitespace().nth(1).unwrap())
            .collect();
        assert!(!want.is_empty(), "the kernel's guard is gone");
        want.sort();
        got.sort();
        assert_eq!(got, want);
    }

    /// Every split runs at least one K tile, and the splits cover K exactly once.
    fn check_cover(p: &TcGemmPlan) {
        assert_eq!(p.ksplit % p.tile.bk, 0);
        assert!(
            p.ksplit * (p.splits - 1) < p.k,
            "{p:?}: the last split is empty"
        );
        assert!(p.ksplit * p.splits >= p.k, "{p:?}: K is not covered");
    }

    #[test]
    fn tiles_fit_static_shared_memory_and_copy_rounds() {
        for t in [TcTile::SKINNY, TcTile::WIDE] {
            assert!(t.shared_bytes() <= 48 * 1024, "{t:?}");
            assert_eq!((t.bm * t.bk / 8) % t.threads(), 0, "{t:?}");
            assert_eq!((t.bk * t.bn / 8) % t.threads(), 0, "{t:?}");
            assert_eq!((t.wn / 8) % 2, 0, "{t:?}");
        }
    }

    #[test]
    fn the_expert_shapes_split_k_to_cover_the_device() {
        // Pi0's expert at 51 rows: o_proj 2048 → 1024 and down 4096 → 1024 have 16 output tiles.
        for k in [2048, 4096] {
            let p = TcGemmPlan::new([51, 1024, k], k, 1024, false, false, H100_SMS).unwrap();
            assert_eq!(p.tile, TcTile::SKINNY);
            assert_eq!(p.splits, 8, "{p:?}");
            check_cover(&p);
            let [x, y, z] = p.grid();
            assert!((x * y * z) as usize >= H100_SMS / 2);
        }
        // gate/up 1024 → 8192: 128 tiles already, no split.
        let p = TcGemmPlan::new([51, 8192, 1024], 1024, 8192, false, false, H100_SMS).unwrap();
        assert_eq!((p.splits, p.grid()), (1, [128, 1, 1]));
    }

    #[test]
    fn wide_problems_do_not_split() {
        let p = TcGemmPlan::new([560, 32768, 2048], 2048, 32768, false, false, H100_SMS).unwrap();
        assert_eq!(p.tile, TcTile::WIDE);
        assert_eq!((p.splits, p.ksplit, p.grid()), (1, 2048, [256, 5, 1]));
    }

    #[test]
    fn ragged_k_splits_cover_every_tile_once() {
        // SigLIP's fc2 (K = 4304 = 134.5 tiles of 32) with few output tiles.
        for (m, n, k) in [(51, 1152, 4304), (8, 64, 4304), (3, 8, 8), (64, 8, 72)] {
            let p = TcGemmPlan::new([m, n, k], k, n, true, false, H100_SMS).unwrap();
            check_cover(&p);
        }
    }

    #[test]
    fn unaligned_or_empty_problems_have_no_plan() {
        let ok = |m, n, k, lda, ldb| TcGemmPlan::new([m, n, k], lda, ldb, false, true, 132);
        assert!(ok(4, 16, 16, 16, 16).is_some());
        assert!(ok(4, 12, 16, 16, 12).is_none(), "N % 8");
        assert!(ok(4, 16, 12, 12, 16).is_none(), "K % 8");
        assert!(ok(4, 16, 16, 20, 16).is_none(), "row stride % 8");
        assert!(ok(4, 16, 16, 8, 16).is_none(), "row stride below K");
        assert!(ok(0, 16, 16, 16, 16).is_none(), "no rows");
    }

    #[test]
    fn defines_are_exactly_what_the_gemm_kernel_requires() {
        let p = TcGemmPlan::new([51, 1024, 4096], 4096, 1024, true, false, H100_SMS).unwrap();
        let text = p.defines();
        assert_defines_match(include_str!("kernels/gemm_tc.cu"), &text);
        assert!(text.contains("#define SPLITS 8\n") && text.contains("#define HAS_BIAS 1\n"));
    }

    #[test]
    fn cluster_plans_sum_their_splits_without_a_workspace() {
        use crate::GluActivation::{GeluTanh, Silu};
        let plan = |[m, n, k]: [usize; 3], slots| {
            TcGemmPlan::new([m, n, k], k, n, false, false, slots).unwrap()
        };
        // o_proj: 8 splits, a workspace for the reduce kernel; in a cluster, none.
        let p = plan([51, 1024, 2048], H100_SMS);
        assert_eq!((p.splits, p.workspace_len()), (8, 8 * 51 * 1024));
        let c = p.with_cluster(true);
        assert!(c.cluster);
        assert_eq!((c.splits, c.ksplit, c.workspace_len()), (8, p.ksplit, 0));
        assert!(c.defines().contains("#define CLUSTER 1\n"));
        assert_eq!(c.with_cluster(false), p);
        // More splits than a cluster holds are re-split into 8, still covering K once.
        let wide_k = plan([8, 64, 8192], 4 * H100_SMS);
        assert_eq!(wide_k.splits, MAX_SPLITS);
        let c = wide_k.with_cluster(true);
        assert_eq!(c.splits, MAX_CLUSTER_SPLITS);
        check_cover(&c);
        // No split, or the wide tile (its f32 tile does not fit in its A stages): no cluster.
        assert!(!plan([51, 8192, 1024], H100_SMS).with_cluster(true).cluster);
        let wide = plan([100, 64, 4096], H100_SMS);
        assert!(wide.splits > 1 && wide.tile == TcTile::WIDE);
        assert!(!wide.with_cluster(true).cluster);
        // The GLU: without splits, or with a cluster; never with the reduce kernel.
        let gate_up = plan([51, 8192, 1024], H100_SMS).with_glu(GeluTanh).unwrap();
        assert_eq!(gate_up.out_cols(), 4096);
        assert!(gate_up.defines().contains("#define GLU 1\n"));
        let split = plan([51, 8192, 1024], 2 * H100_SMS);
        assert_eq!(split.splits, 3);
        assert!(split.with_glu(Silu).is_none());
        let glu = split.with_cluster(true).with_glu(Silu).unwrap();
        assert!(glu.defines().contains("#define GLU 2\n"));
        assert_eq!(glu.workspace_len(), 0);
        assert!(
            plan([51, 8200, 1024], H100_SMS).with_glu(Silu).is_none(),
            "N % 16"
        );
    }

    fn pi0_attention(tk: usize) -> TcAttentionPlan {
        TcAttentionPlan::pi0_expert(tk, H100_SMS * ATTN_CTAS_PER_SM)
    }

    #[test]
    fn attention_splits_cover_the_keys_and_fill_the_device() {
        for tk in [611, 5651, 17, 64, 65] {
            let p = pi0_attention(tk);
            assert_eq!(p.per_split % ATTN_KEYS, 0);
            assert!(p.per_split * (p.splits - 1) < tk, "{p:?}: an empty split");
            assert!(p.per_split * p.splits >= tk, "{p:?}: keys not covered");
            assert!(
                p.per_split >= ATTN_MIN_KEYS_PER_SPLIT || p.splits == 1,
                "{p:?}"
            );
        }
        // 408 rows in 7 blocks; 5651 keys split until one wave of the resident slots is full,
        // and no further (a 1.35-wave plan is what a planner set for 3 per SM gave).
        let p = pi0_attention(5651);
        assert_eq!(p.grid()[1..], [7, 1]);
        let ctas = p.grid().iter().product::<u32>() as usize;
        let slots = H100_SMS * ATTN_CTAS_PER_SM;
        assert!(
            ctas <= slots && ctas * 10 >= slots * 9,
            "{ctas} CTAs for {slots} slots"
        );
        assert_eq!(p.partial_len(), p.splits * 408 * 258);
        assert_eq!(p.entry(), "reflex_attn_tc");
        assert_eq!(
            p.clone().with_double_buffer(true).entry(),
            "reflex_attn_tc_db"
        );
        let half = p.clone().with_part16(true);
        assert_eq!(half.partial_len(), p.splits * 408 * 130);
        assert!(half.defines().contains("#define PART16 1\n"));
        assert_eq!(pi0_attention(40).partial_len(), 0);
    }

    #[test]
    fn the_combine_spreads_many_splits_over_lanes() {
        // Pi0 N=10 (36 splits) gets 8 lanes of 4-5 splits; N=1's 8 splits, like any count
        // under ATTN_COMBINE_MIN_SPLITS, keep one lane per output (the earlier combine), and the
        // switch off does too.
        let lanes = |tk: usize, spread: bool| {
            let p = pi0_attention(tk).with_combine_lanes(spread);
            (p.splits, p.combine_lanes)
        };
        assert_eq!(lanes(5651, true), (36, 8));
        assert_eq!(lanes(611, true), (8, 1));
        assert_eq!(lanes(5651, false), (36, 1));
        assert_eq!(lanes(40, true), (1, 1));
        assert_eq!(lanes(2291, true), (29, 4));
        for tk in [17, 64, 200, 611, 1200, 2291, 2500, 5651, 20_000] {
            let p = pi0_attention(tk).with_combine_lanes(true);
            let l = p.combine_lanes;
            assert!(l.is_power_of_two() && l <= ATTN_COMBINE_MAX_LANES, "{p:?}");
            assert!(l == 1 || p.splits >= ATTN_COMBINE_MIN_SPLITS, "{p:?}");
            assert!(
                l == 1 || p.splits >= l * ATTN_COMBINE_SPLITS_PER_LANE,
                "{p:?}"
            );
            // The most lanes the rule allows: doubling would leave a lane too few splits.
            assert!(
                l == ATTN_COMBINE_MAX_LANES
                    || p.splits < ATTN_COMBINE_MIN_SPLITS
                    || p.splits < 2 * l * ATTN_COMBINE_SPLITS_PER_LANE,
                "{p:?}"
            );
            // Every (row, 4 head-dim elements) output has its lanes inside the grid.
            let quads = 408 * 256 / 4;
            let threads = p.combine_grid() as usize * 256;
            assert!(threads >= quads * l && threads < quads * l + 256, "{p:?}");
            assert!(p.defines().contains(&format!("#define CLANES {l}\n")));
        }
    }

    #[test]
    fn attention_rejects_what_the_kernel_cannot_take() {
        let s = [[64, 64, 64]; 3];
        let plan = |d: [usize; 6], s| {
            TcAttentionPlan::new(d, s, None, false, 264, ATTN_MIN_KEYS_PER_SPLIT)
        };
        assert!(plan([1, 4, 9, 4, 2, 64], s).is_some());
        // Head dims that pad to 64 stay on the single-buffered kernel (Q's halves too narrow).
        let narrow = plan([1, 4, 9, 4, 2, 64], s)
            .unwrap()
            .with_double_buffer(true);
        assert!(!narrow.double_buffer);
        assert_eq!(narrow.entry(), "reflex_attn_tc");
        let padded = plan([1, 4, 9, 4, 2, 72], s)
            .unwrap()
            .with_double_buffer(true);
        assert_eq!(padded.entry(), "reflex_attn_tc_db");
        assert!(
            plan([1, 4, 9, 4, 2, 72], s).is_some(),
            "SigLIP's 72, padded"
        );
        assert!(plan([1, 4, 9, 4, 2, 12], s).is_none(), "hd % 8");
        assert!(plan([1, 4, 9, 4, 2, 512], s).is_none(), "hd > 256");
        assert!(
            plan([1, 4, 9, 4, 3, 64], s).is_none(),
            "KV does not divide H"
        );
        assert!(plan([1, 4, 0, 4, 2, 64], s).is_none(), "no keys");
        assert!(
            plan([1, 4, 9, 4, 2, 64], [[64, 68, 64], s[1], s[2]]).is_none(),
            "stride"
        );
    }

    #[test]
    fn defines_are_exactly_what_the_attention_kernel_requires() {
        let text = pi0_attention(611).defines();
        assert_defines_match(include_str!("kernels/attention_tc.cu"), &text);
        assert!(text.contains("#define MASK_T unsigned char\n"));
        // The K/V prefetch is off unless asked for, and changes no other define.
        assert!(text.contains("#define KVPF 0\n"));
        let pf = pi0_attention(611).with_kv_prefetch(true).defines();
        assert_eq!(pf, text.replace("#define KVPF 0\n", "#define KVPF 1\n"));
        // So is the mask's lookahead.
        assert!(text.contains("#define MASKLA 0\n"));
        let la = pi0_attention(611).with_mask_lookahead(true).defines();
        assert_eq!(la, text.replace("#define MASKLA 0\n", "#define MASKLA 1\n"));
        // And the early copies.
        assert!(text.contains("#define KVEARLY 0\n"));
        let early = pi0_attention(611).with_kv_early(true).defines();
        assert_eq!(
            early,
            text.replace("#define KVEARLY 0\n", "#define KVEARLY 1\n")
        );
        assert!(text.contains("#define VSPLIT 1\n"));
    }

    #[test]
    fn the_head_split_doubles_the_row_blocks_and_halves_the_key_splits() {
        let slots = H100_SMS * ATTN_CTAS_PER_SM;
        // N=10: 36 splits of 7 row blocks fill the wave, so the doubled blocks take 18. N=1: 8
        // splits (at least 64 keys each) leave room for twice the CTAs, so they stay.
        for (tk, splits) in [(611, 8), (5651, 18)] {
            let db = pi0_attention(tk).with_double_buffer(true);
            let hs = db.clone().with_head_split(true, slots);
            assert!(hs.head_split);
            assert_eq!(hs.grid()[1], 2 * db.grid()[1]);
            assert_eq!(hs.splits, splits, "{tk} keys");
            assert!(hs.per_split * hs.splits >= tk && hs.per_split.is_multiple_of(ATTN_KEYS));
            // One wave of the same slots, as before.
            let ctas = |p: &TcAttentionPlan| p.grid().iter().product::<u32>();
            assert!(ctas(&hs) <= slots as u32, "{tk} keys");
            assert!(hs.defines().contains("#define VSPLIT 2\n"));
            // Twice the slots give the plan's own splits back: what kernel-selftest compares
            // bit for bit.
            let wide = TcAttentionPlan::pi0_expert(tk, 2 * slots)
                .with_double_buffer(true)
                .with_head_split(true, 2 * slots);
            assert_eq!((wide.per_split, wide.splits), (db.per_split, db.splits));
        }
        // Not without the double buffer, nor for padded head dims that are not whole 128s.
        assert!(!pi0_attention(611).with_head_split(true, slots).head_split);
        let single = pi0_attention(611)
            .with_double_buffer(true)
            .with_head_split(true, slots)
            .with_double_buffer(false);
        assert!(!single.head_split && single.grid()[1] == pi0_attention(611).grid()[1]);
        let (q, kv) = ([5 * 4 * 192, 4 * 192, 192], [300 * 192, 192, 192]);
        let hd192 = TcAttentionPlan::new([1, 5, 300, 4, 1, 192], [q, kv, kv], None, false, 264, 64)
            .unwrap()
            .with_double_buffer(true);
        assert!(hd192.double_buffer);
        assert!(!hd192.with_head_split(true, slots).head_split);
    }
}
