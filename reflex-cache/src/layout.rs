//! `CacheLayout`: the sizes of the three regions and of the per-layer K/V rows.

use crate::CacheError;

/// Token counts of the three regions (DESIGN.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Regions {
    /// `L`: tokens of the pinned prefix `P` (may be 0).
    pub prefix_len: usize,
    /// `F`: tokens per frame (all cameras plus the frame's own text, padded to a fixed length).
    pub frame_len: usize,
    /// `N`: frames the sliding window holds.
    pub max_frames: usize,
    /// `S`: tokens of the dynamic region `D` (state token and/or action tokens).
    pub dynamic_len: usize,
}

/// Per-layer K/V geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct KvShape {
    /// Transformer layers (one K and one V buffer set per layer).
    pub layers: usize,
    /// Key/value heads (1 for Gemma's multi-query attention).
    pub kv_heads: usize,
    /// Head dimension (even: rotate-half RoPE).
    pub head_dim: usize,
}

/// A validated cache layout: region sizes and K/V geometry.
///
/// Row counts (each row is `[kv_heads, head_dim]`):
/// - ring: `N·F`;
/// - pinned prefix: `L`;
/// - merged buffer: `L + N·F + S`; with `n ≤ N` frames merged, the active rows are
///   `[0, L + n·F + S)` and the dynamic region starts at `L + n·F` (compact merge).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CacheLayout {
    regions: Regions,
    kv: KvShape,
}

impl CacheLayout {
    /// Validates and builds a layout.
    ///
    /// # Errors
    /// [`CacheError::ZeroSize`] if `F`, `N`, `S`, `layers`, `kv_heads` or `head_dim` is zero;
    /// [`CacheError::OddHeadDim`] if `head_dim` is odd.
    pub fn new(regions: Regions, kv: KvShape) -> Result<Self, CacheError> {
        for (what, v) in [
            ("frame_len", regions.frame_len),
            ("max_frames", regions.max_frames),
            ("dynamic_len", regions.dynamic_len),
            ("layers", kv.layers),
            ("kv_heads", kv.kv_heads),
            ("head_dim", kv.head_dim),
        ] {
            if v == 0 {
                return Err(CacheError::ZeroSize { what });
            }
        }
        if !kv.head_dim.is_multiple_of(2) {
            return Err(CacheError::OddHeadDim(kv.head_dim));
        }
        Ok(Self { regions, kv })
    }

    /// Region sizes.
    pub fn regions(&self) -> Regions {
        self.regions
    }

    /// K/V geometry.
    pub fn kv_shape(&self) -> KvShape {
        self.kv
    }

    /// `L`, the pinned prefix length.
    pub fn prefix_len(&self) -> usize {
        self.regions.prefix_len
    }

    /// `F`, tokens per frame.
    pub fn frame_len(&self) -> usize {
        self.regions.frame_len
    }

    /// `N`, the window size in frames.
    pub fn max_frames(&self) -> usize {
        self.regions.max_frames
    }

    /// `S`, the dynamic region length.
    pub fn dynamic_len(&self) -> usize {
        self.regions.dynamic_len
    }

    /// Number of layers.
    pub fn layers(&self) -> usize {
        self.kv.layers
    }

    /// Key/value heads.
    pub fn kv_heads(&self) -> usize {
        self.kv.kv_heads
    }

    /// Head dimension.
    pub fn head_dim(&self) -> usize {
        self.kv.head_dim
    }

    /// Rows of one ring buffer: `N·F`.
    pub fn ring_rows(&self) -> usize {
        self.regions.max_frames * self.regions.frame_len
    }

    /// Rows of one merged buffer: `L + N·F + S`.
    pub fn merged_rows(&self) -> usize {
        self.regions.prefix_len + self.ring_rows() + self.regions.dynamic_len
    }

    /// Rows of the context (P and `n` frames): `L + n·F`. This is also where `D` starts in the
    /// merged buffer after merging `n` frames.
    pub fn context_rows(&self, frames: usize) -> usize {
        self.regions.prefix_len + frames * self.regions.frame_len
    }

    /// Active rows of the merged buffer with `n` frames: `L + n·F + S`.
    pub fn active_rows(&self, frames: usize) -> usize {
        self.context_rows(frames) + self.regions.dynamic_len
    }

    /// Number of RoPE positions the layout can produce (`0..L + N·F + S`).
    ///
    /// Positions are counted over valid tokens of `[P; window; D]`, so they never exceed the
    /// merged row count, however long the stream runs.
    pub fn max_positions(&self) -> usize {
        self.merged_rows()
    }

    /// Row range of ring slot `slot` (`[slot·F, (slot+1)·F)`).
    pub fn slot_rows(&self, slot: usize) -> core::ops::Range<usize> {
        slot * self.regions.frame_len..(slot + 1) * self.regions.frame_len
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn regions(l: usize, f: usize, n: usize, s: usize) -> Regions {
        Regions {
            prefix_len: l,
            frame_len: f,
            max_frames: n,
            dynamic_len: s,
        }
    }

    const KV: KvShape = KvShape {
        layers: 2,
        kv_heads: 1,
        head_dim: 4,
    };

    #[test]
    fn row_arithmetic() {
        let lay = CacheLayout::new(regions(3, 5, 4, 2), KV).unwrap();
        assert_eq!(lay.ring_rows(), 20);
        assert_eq!(lay.merged_rows(), 25);
        assert_eq!(lay.context_rows(0), 3);
        assert_eq!(lay.context_rows(2), 13);
        assert_eq!(lay.active_rows(4), 25);
        assert_eq!(lay.slot_rows(3), 15..20);
        assert_eq!(lay.max_positions(), 25);
    }

    #[test]
    fn zero_prefix_is_allowed_other_zeros_are_not() {
        assert!(CacheLayout::new(regions(0, 1, 1, 1), KV).is_ok());
        assert_eq!(
            CacheLayout::new(regions(0, 0, 1, 1), KV),
            Err(CacheError::ZeroSize { what: "frame_len" })
        );
        assert_eq!(
            CacheLayout::new(regions(0, 1, 0, 1), KV),
            Err(CacheError::ZeroSize { what: "max_frames" })
        );
        assert_eq!(
            CacheLayout::new(regions(0, 1, 1, 0), KV),
            Err(CacheError::ZeroSize {
                what: "dynamic_len"
            })
        );
        let odd = KvShape { head_dim: 3, ..KV };
        assert_eq!(
            CacheLayout::new(regions(0, 1, 1, 1), odd),
            Err(CacheError::OddHeadDim(3))
        );
        let no_heads = KvShape { kv_heads: 0, ..KV };
        assert_eq!(
            CacheLayout::new(regions(0, 1, 1, 1), no_heads),
            Err(CacheError::ZeroSize { what: "kv_heads" })
        );
    }

    /// What a row of a buffer holds, in the naive reference.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Row {
        /// Row `i` of the pinned prefix.
        Prefix(usize),
        /// Row `i` of the frame in logical (merged) place or ring slot `f`.
        Frame(usize, usize),
        /// Row `i` of the dynamic region.
        Dynamic(usize),
        /// Allocated but not active.
        Unused,
    }

    /// The ring as a list of rows, built slot by slot, row by row.
    fn naive_ring(r: Regions) -> Vec<Row> {
        let mut rows = Vec::new();
        for slot in 0..r.max_frames {
            for i in 0..r.frame_len {
                rows.push(Row::Frame(slot, i));
            }
        }
        rows
    }

    /// The merged buffer with `n` frames merged, built region by region, row by row: `P`, the
    /// `n` frames, `D`, then the rows left over for the frames not (yet) in the window.
    fn naive_merged(r: Regions, n: usize) -> Vec<Row> {
        let mut rows = Vec::new();
        for i in 0..r.prefix_len {
            rows.push(Row::Prefix(i));
        }
        for f in 0..n {
            for i in 0..r.frame_len {
                rows.push(Row::Frame(f, i));
            }
        }
        for i in 0..r.dynamic_len {
            rows.push(Row::Dynamic(i));
        }
        for _ in n..r.max_frames {
            for _ in 0..r.frame_len {
                rows.push(Row::Unused);
            }
        }
        rows
    }

    /// The first invalid field in the order the crate checks them, by a separate predicate.
    fn naive_error(r: Regions, kv: KvShape) -> Option<CacheError> {
        let fields = [
            ("frame_len", r.frame_len),
            ("max_frames", r.max_frames),
            ("dynamic_len", r.dynamic_len),
            ("layers", kv.layers),
            ("kv_heads", kv.kv_heads),
            ("head_dim", kv.head_dim),
        ];
        if let Some((what, _)) = fields.iter().find(|(_, v)| *v == 0) {
            return Some(CacheError::ZeroSize { what });
        }
        (kv.head_dim % 2 == 1).then_some(CacheError::OddHeadDim(kv.head_dim))
    }

    mod prop {
        use proptest::prelude::*;

        use super::*;

        fn sizes() -> impl Strategy<Value = (Regions, KvShape)> {
            (
                0usize..9,
                0usize..7,
                0usize..6,
                0usize..5,
                0usize..4,
                0usize..3,
                0usize..9,
            )
                .prop_map(|(l, f, n, s, layers, kvh, hd)| {
                    (
                        regions(l, f, n, s),
                        KvShape {
                            layers,
                            kv_heads: kvh,
                            head_dim: hd,
                        },
                    )
                })
        }

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(512))]

            /// Validation accepts exactly the layouts the naive predicate accepts, with the same
            /// error, and a built layout hands its sizes back unchanged.
            #[test]
            fn validation_matches_naive((r, kv) in sizes()) {
                let got = CacheLayout::new(r, kv);
                match naive_error(r, kv) {
                    Some(e) => prop_assert_eq!(got, Err(e)),
                    None => {
                        let lay = got.unwrap();
                        prop_assert_eq!(lay.regions(), r);
                        prop_assert_eq!(lay.kv_shape(), kv);
                        prop_assert_eq!(
                            (lay.prefix_len(), lay.frame_len(), lay.max_frames(), lay.dynamic_len()),
                            (r.prefix_len, r.frame_len, r.max_frames, r.dynamic_len)
                        );
                        prop_assert_eq!(
                            (lay.layers(), lay.kv_heads(), lay.head_dim()),
                            (kv.layers, kv.kv_heads, kv.head_dim)
                        );
                    }
                }
            }

            /// Every row count and range of the layout equals what the enumerated ring and
            /// merged buffers show: slot ranges, region starts, active and context rows for every
            /// `n ≤ N`, the merged size, the position bound.
            #[test]
            fn row_arithmetic_matches_naive(
                l in 0usize..9, f in 1usize..7, n in 1usize..6, s in 1usize..5,
            ) {
                let r = regions(l, f, n, s);
                let lay = CacheLayout::new(r, KV).unwrap();

                let ring = naive_ring(r);
                prop_assert_eq!(lay.ring_rows(), ring.len());
                for slot in 0..n {
                    let rows: Vec<usize> = (0..ring.len())
                        .filter(|&i| matches!(ring[i], Row::Frame(sl, _) if sl == slot))
                        .collect();
                    let range = lay.slot_rows(slot);
                    prop_assert_eq!(range.clone().collect::<Vec<_>>(), rows.clone());
                    // Row `i` of the range is the slot's row `i`.
                    for (i, row) in range.enumerate() {
                        prop_assert_eq!(ring[row], Row::Frame(slot, i));
                    }
                }

                for frames in 0..=n {
                    let merged = naive_merged(r, frames);
                    prop_assert_eq!(lay.merged_rows(), merged.len());
                    prop_assert_eq!(lay.max_positions(), merged.len());
                    let active = merged.iter().filter(|x| **x != Row::Unused).count();
                    prop_assert_eq!(lay.active_rows(frames), active);
                    // The active rows are a prefix of the buffer.
                    prop_assert!(merged[..active].iter().all(|x| *x != Row::Unused));
                    // D starts at context_rows(n) and every row before it is P or a frame.
                    let d_start = merged.iter().position(|x| *x == Row::Dynamic(0)).unwrap();
                    prop_assert_eq!(lay.context_rows(frames), d_start);
                    prop_assert!(merged[..d_start]
                        .iter()
                        .all(|x| matches!(x, Row::Prefix(_) | Row::Frame(..))));
                    // Frame `k` of the merge sits where slot `k`'s rows sit, shifted by `L`.
                    for k in 0..frames {
                        let first = merged.iter().position(|x| *x == Row::Frame(k, 0)).unwrap();
                        prop_assert_eq!(first, l + lay.slot_rows(k).start);
                    }
                }
            }
        }
    }
}
