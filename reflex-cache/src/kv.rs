//! `KvCache`: the tensor layer. Per layer a K and a V ring, the pinned prefix and one merged
//! buffer, all preallocated at construction and only ever written in place (`slice_assign` into
//! a uniquely owned buffer; see the crate docs for how each backend honours that).

use core::ops::Range;

use burn::prelude::*;
use burn::tensor::DType;

use crate::error::GatherError;
use crate::mask::check_len;
use crate::positions::prefix_positions;
use crate::rope::rotate_half_parts;
use crate::{CacheError, CacheLayout, MergedContext, Ring, RopeTable, apply_rotate_half};

/// One layer's buffers. Every field is the single owner of its allocation.
#[derive(Debug)]
struct LayerBuffers {
    /// `[L, kvh, hd]`, keys rotated at `P`'s positions (they never change while `P` stays).
    prefix_k: Tensor<3>,
    /// `[L, kvh, hd]`.
    prefix_v: Tensor<3>,
    /// `[N·F, kvh, hd]`, keys **before** rotation.
    ring_k: Tensor<3>,
    /// `[N·F, kvh, hd]`.
    ring_v: Tensor<3>,
    /// `[L + N·F + S, kvh, hd]`, keys rotated at their merged positions.
    merged_k: Tensor<3>,
    /// `[L + N·F + S, kvh, hd]`.
    merged_v: Tensor<3>,
}

impl LayerBuffers {
    fn all(&self) -> [&Tensor<3>; 6] {
        [
            &self.prefix_k,
            &self.prefix_v,
            &self.ring_k,
            &self.ring_v,
            &self.merged_k,
            &self.merged_v,
        ]
    }
}

/// Bytes a tensor holds, read from the tensor itself: its shape's element count × its dtype's
/// size.
fn tensor_bytes(t: &Tensor<3>) -> usize {
    t.shape().num_elements() * t.dtype().size()
}

/// Bytes of the buffers a [`KvCache`] owns, per region, **measured** from the tensors it holds
/// (every layer's K and V; [`KvCache::allocated_bytes`]), not computed from the layout.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct CacheBytes {
    /// The K and V rings of every layer (`N·F` rows each).
    pub ring: usize,
    /// The pinned prefix's K and V of every layer (`L` rows each).
    pub pinned: usize,
    /// The merged K and V buffers of every layer (`L + N·F + S` rows each).
    pub merged: usize,
}

impl CacheBytes {
    /// `ring + pinned + merged`.
    pub fn total(&self) -> usize {
        self.ring + self.pinned + self.merged
    }
}

/// Writes `values` into rows `rows` of `buffer`, in place when `buffer` is uniquely owned.
/// Returns 1 when it was not (the write replaced `buffer` by a copy: the buffer moved), else 0.
fn write_rows(buffer: &mut Tensor<3>, rows: Range<usize>, values: Tensor<3>) -> u64 {
    let moved = u64::from(!buffer.can_mut());
    buffer.inplace(|b| b.slice_assign([rows], values));
    moved
}

/// A fused gather of the window into the merged buffer, plugged into [`KvCache::merge_with`]
/// (reflex-models passes reflex-kernels' merge-gather kernel, which this crate cannot depend
/// on). Its result must equal [`KvCache::merge`]'s: `merged_k[dst + r] = rotate(ring_k[src[r]])`
/// at the row's position, `merged_v[dst + r] = ring_v[src[r]]`.
pub trait WindowGather {
    /// What one merge prepares once for every layer (row indices, cos/sin on the device).
    type Plan;

    /// The plan of one merge: ring row `src_rows[r]` goes to merged row `dst_start + r`, its key
    /// rotated with `cos[r]`, `sin[r]` (`[rows, head_dim / 2]`, f32), and merged rows
    /// `zero_rows` (disjoint from those) are set to zero in the same pass: the `D` region at a
    /// merge, nothing for the denoising loop's `D` writes.
    ///
    /// # Errors
    /// The implementation's, wrapped.
    fn plan(
        &self,
        src_rows: Vec<usize>,
        dst_start: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
        zero_rows: Range<usize>,
    ) -> Result<Self::Plan, GatherError>;

    /// One layer: writes the plan's rows into `merged_k`, `merged_v` (in place when they are
    /// uniquely owned) and returns them.
    ///
    /// # Errors
    /// The implementation's, wrapped.
    fn gather(
        &self,
        plan: &Self::Plan,
        merged_k: Tensor<3>,
        merged_v: Tensor<3>,
        ring_k: &Tensor<3>,
        ring_v: &Tensor<3>,
    ) -> Result<(Tensor<3>, Tensor<3>), GatherError>;
}

/// What [`KvCache::dynamic_rows_plan`] prepares for [`KvCache::write_dynamic_rows_with`]: the
/// gather's plan and the merge it was made for.
#[derive(Debug, Clone)]
pub struct DynamicRowsPlan<P> {
    plan: P,
    rows: usize,
    offset: usize,
}

impl<P> DynamicRowsPlan<P> {
    /// Rows written.
    pub fn rows(&self) -> usize {
        self.rows
    }
}

/// This crate's own window gather (what [`KvCache::merge`] uses): the plan's rows as maximal runs
/// of consecutive ring rows (at most two: before and after the wrap), each rotated and written
/// with one op per layer.
struct RunsGather;

/// [`RunsGather`]'s plan: `(ring rows, index of the run's first row in the plan)` per run.
struct RunsPlan {
    runs: Vec<(Range<usize>, usize)>,
    dst_start: usize,
    cos: Tensor<2>,
    sin: Tensor<2>,
    zero_rows: Range<usize>,
}

impl WindowGather for RunsGather {
    type Plan = RunsPlan;

    fn plan(
        &self,
        src_rows: Vec<usize>,
        dst_start: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
        zero_rows: Range<usize>,
    ) -> Result<RunsPlan, GatherError> {
        let mut runs: Vec<(Range<usize>, usize)> = Vec::new();
        for (i, &r) in src_rows.iter().enumerate() {
            match runs.last_mut() {
                Some((run, _)) if run.end == r => run.end += 1,
                _ => runs.push((r..r + 1, i)),
            }
        }
        Ok(RunsPlan {
            runs,
            dst_start,
            cos,
            sin,
            zero_rows,
        })
    }

    fn gather(
        &self,
        plan: &RunsPlan,
        mut merged_k: Tensor<3>,
        mut merged_v: Tensor<3>,
        ring_k: &Tensor<3>,
        ring_v: &Tensor<3>,
    ) -> Result<(Tensor<3>, Tensor<3>), GatherError> {
        let [_, kvh, hd] = merged_k.dims();
        let (half, dtype) = (hd / 2, merged_k.dtype());
        for (src, offset) in &plan.runs {
            let len = src.len();
            let dst = plan.dst_start + offset..plan.dst_start + offset + len;
            let cos = plan.cos.clone().narrow(0, *offset, len);
            let sin = plan.sin.clone().narrow(0, *offset, len);
            // Rotated halves go straight into the merged rows (no intermediate output); same
            // arithmetic as `apply_rotate_half`, so the same bits as the model's rotation.
            let k = ring_k.clone().slice([src.clone()]);
            let (first, second) = rotate_half_parts(k, &cos, &sin);
            let (first, second) = (first.cast(dtype), second.cast(dtype));
            merged_k.inplace(|m| {
                m.slice_assign([dst.clone(), 0..kvh, 0..half], first)
                    .slice_assign([dst.clone(), 0..kvh, half..hd], second)
            });
            let v = ring_v.clone().slice([src.clone()]);
            write_rows(&mut merged_v, dst, v);
        }
        zero_rows(&mut merged_k, &mut merged_v, &plan.zero_rows);
        Ok((merged_k, merged_v))
    }
}

/// Sets rows `rows` of a layer's merged K and V to zero, in place (nothing for an empty range).
fn zero_rows(merged_k: &mut Tensor<3>, merged_v: &mut Tensor<3>, rows: &Range<usize>) {
    if rows.is_empty() {
        return;
    }
    merged_k.inplace(|b| b.slice_fill([rows.clone()], 0.0));
    merged_v.inplace(|b| b.slice_fill([rows.clone()], 0.0));
}

/// The partitioned ring KV cache of one robot stream (batch 1).
///
/// Lifecycle per chunk: [`push_frame`](Self::push_frame) when a frame arrives (perception),
/// then [`merge`](Self::merge), per denoising step and layer
/// [`write_dynamic`](Self::write_dynamic) and attention over [`merged_kv`](Self::merged_kv),
/// then [`split`](Self::split). [`set_prefix`](Self::set_prefix) once per instruction.
#[derive(Debug)]
pub struct KvCache {
    layout: CacheLayout,
    rope: RopeTable,
    dtype: DType,
    device: Device,
    ring: Ring,
    layers: Vec<LayerBuffers>,
    /// `None` until `set_prefix` (always `Some` when `L = 0`).
    prefix_valid: Option<Vec<bool>>,
    /// Pad mask of the frame in each slot, `N × F`.
    slot_valid: Vec<Vec<bool>>,
    merged: Option<MergedContext>,
    /// Writes into a merged buffer that found it shared (see [`KvCache::merged_relocations`]).
    merged_relocations: u64,
    /// The last merge's window RoPE rows on the device, by position list.
    window_rope: Option<WindowRope>,
    /// How often a merge uploaded window RoPE rows (see [`KvCache::window_rope_uploads`]).
    window_rope_uploads: u64,
}

/// A full window with unchanged pad masks has the same positions at every merge, so its
/// `[rows, head_dim / 2]` cos/sin rows (5 MB at Pi0's N = 10) are uploaded once, not per chunk.
#[derive(Debug, Clone)]
struct WindowRope {
    positions: Vec<usize>,
    cos: Tensor<2>,
    sin: Tensor<2>,
}

impl KvCache {
    /// Allocates every buffer of `layout` once, in `dtype` on `device`, with a RoPE table of base
    /// `rope_theta` covering the layout's positions.
    ///
    /// # Errors
    /// [`CacheError::NotFloat`] for a non-float dtype.
    pub fn new(
        layout: CacheLayout,
        rope_theta: f32,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, CacheError> {
        let rope = RopeTable::new(layout.head_dim(), rope_theta, layout.max_positions());
        Self::with_rope(layout, rope, dtype, device)
    }

    /// As [`new`](Self::new) with a given RoPE table (the model's own, say).
    ///
    /// # Errors
    /// [`CacheError::NotFloat`]; [`CacheError::RopeTable`] if the table's head dim differs from
    /// the layout's or it covers fewer than [`CacheLayout::max_positions`] positions.
    pub fn with_rope(
        layout: CacheLayout,
        rope: RopeTable,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, CacheError> {
        if !dtype.is_float() {
            return Err(CacheError::NotFloat(dtype));
        }
        if rope.head_dim() != layout.head_dim() || rope.max_positions() < layout.max_positions() {
            return Err(CacheError::RopeTable {
                table_head_dim: rope.head_dim(),
                table_positions: rope.max_positions(),
                head_dim: layout.head_dim(),
                positions: layout.max_positions(),
            });
        }
        let (kvh, hd) = (layout.kv_heads(), layout.head_dim());
        let alloc = |rows: usize| Tensor::<3>::zeros([rows, kvh, hd], (device, dtype));
        let layers = (0..layout.layers())
            .map(|_| LayerBuffers {
                prefix_k: alloc(layout.prefix_len()),
                prefix_v: alloc(layout.prefix_len()),
                ring_k: alloc(layout.ring_rows()),
                ring_v: alloc(layout.ring_rows()),
                merged_k: alloc(layout.merged_rows()),
                merged_v: alloc(layout.merged_rows()),
            })
            .collect();
        Ok(Self {
            layout,
            rope,
            dtype,
            device: device.clone(),
            ring: Ring::new(layout.max_frames()),
            layers,
            prefix_valid: (layout.prefix_len() == 0).then(Vec::new),
            slot_valid: vec![vec![false; layout.frame_len()]; layout.max_frames()],
            merged: None,
            merged_relocations: 0,
            window_rope: None,
            window_rope_uploads: 0,
        })
    }

    /// The layout.
    pub fn layout(&self) -> &CacheLayout {
        &self.layout
    }

    /// The RoPE table the merge rotates with (rotate `D`'s queries/keys with the same one).
    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// The stored dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device every buffer lives on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The window's slot bookkeeping.
    pub fn ring(&self) -> &Ring {
        &self.ring
    }

    /// Frames in the window (`n ≤ N`).
    pub fn frames(&self) -> usize {
        self.ring.len()
    }

    /// `P`'s pad mask, once set.
    pub fn prefix_valid(&self) -> Option<&[bool]> {
        self.prefix_valid.as_deref()
    }

    /// Pad masks of the window's frames, oldest first.
    pub fn window_valid(&self) -> Vec<&[bool]> {
        self.ring
            .logical_slots()
            .map(|s| self.slot_valid[s].as_slice())
            .collect()
    }

    /// Rows of `P` and the current window: `L + n·F` (what a merge now would give).
    pub fn context_len(&self) -> usize {
        self.layout.context_rows(self.frames())
    }

    /// Where `D` starts in the merged buffer for the current window (`= context_len()`).
    pub fn dynamic_offset(&self) -> usize {
        self.context_len()
    }

    /// Position of the first dynamic token for the current window: valid tokens of `P` and the
    /// window.
    pub fn first_dynamic_position(&self) -> usize {
        let p = self.prefix_valid.as_deref().unwrap_or(&[]);
        crate::positions::count_valid(p)
            + self
                .window_valid()
                .iter()
                .map(|f| crate::positions::count_valid(f))
                .sum::<usize>()
    }

    /// The current merge, between [`merge`](Self::merge) and [`split`](Self::split).
    pub fn merged_context(&self) -> Option<&MergedContext> {
        self.merged.as_ref()
    }

    /// Whether every buffer is uniquely owned, i.e. the next write lands in place.
    ///
    /// Precise on flex and the cubecl backends (reference counts); burn-ndarray always answers
    /// `false` (it does not expose uniqueness), so this is only meaningful there as "unknown".
    pub fn buffers_exclusive(&self) -> bool {
        self.layers
            .iter()
            .all(|l| l.all().iter().all(|t| t.can_mut()))
    }

    /// Bytes of every buffer the cache owns, per region, summed over the layers from each
    /// tensor's own shape and dtype (`dims` product × dtype size), so a buffer that was replaced
    /// by one of another size or dtype shows up here. Constant after [`new`](Self::new): the
    /// buffers are only ever written in place. Views handed out are not counted (they share a
    /// buffer); host-side bookkeeping is not counted.
    pub fn allocated_bytes(&self) -> CacheBytes {
        self.layers
            .iter()
            .fold(CacheBytes::default(), |acc, l| CacheBytes {
                ring: acc.ring + tensor_bytes(&l.ring_k) + tensor_bytes(&l.ring_v),
                pinned: acc.pinned + tensor_bytes(&l.prefix_k) + tensor_bytes(&l.prefix_v),
                merged: acc.merged + tensor_bytes(&l.merged_k) + tensor_bytes(&l.merged_v),
            })
    }

    fn check_layer(&self, layer: usize) -> Result<(), CacheError> {
        if layer < self.layout.layers() {
            Ok(())
        } else {
            Err(CacheError::LayerOutOfRange {
                layer,
                layers: self.layout.layers(),
            })
        }
    }

    fn check_tensor(
        &self,
        what: &'static str,
        t: &Tensor<3>,
        rows: usize,
    ) -> Result<(), CacheError> {
        let expected = vec![rows, self.layout.kv_heads(), self.layout.head_dim()];
        let got = t.dims().to_vec();
        if got != expected {
            return Err(CacheError::Shape {
                what,
                expected,
                got,
            });
        }
        if t.dtype() != self.dtype {
            return Err(CacheError::DType {
                what,
                expected: self.dtype,
                got: t.dtype(),
            });
        }
        if t.device() != self.device {
            return Err(CacheError::Device { what });
        }
        Ok(())
    }

    fn check_layers(
        &self,
        what: [&'static str; 2],
        k: &[Tensor<3>],
        v: &[Tensor<3>],
        rows: usize,
    ) -> Result<(), CacheError> {
        for (name, ts) in [(what[0], k), (what[1], v)] {
            if ts.len() != self.layout.layers() {
                return Err(CacheError::LayerCount {
                    what: name,
                    expected: self.layout.layers(),
                    got: ts.len(),
                });
            }
            for t in ts {
                self.check_tensor(name, t, rows)?;
            }
        }
        Ok(())
    }

    fn prefix_or_err(&self) -> Result<&[bool], CacheError> {
        self.prefix_valid
            .as_deref()
            .ok_or(CacheError::PrefixNotSet(self.layout.prefix_len()))
    }

    /// Sets the pinned prefix `P` from its per-layer keys (**before** rotation) and values
    /// `[L, kv_heads, head_dim]` and its pad mask (`L` entries). Keys are rotated once, at `P`'s
    /// positions `cumsum(valid) − 1`, which no frame ever changes.
    ///
    /// Frames are encoded over `P`, so a new prefix empties the window (and ends a merge).
    ///
    /// # Errors
    /// Wrong layer count, shapes, dtype, device or validity length. Nothing changes on error.
    pub fn set_prefix(
        &mut self,
        k: &[Tensor<3>],
        v: &[Tensor<3>],
        valid: &[bool],
    ) -> Result<(), CacheError> {
        let l = self.layout.prefix_len();
        check_len("prefix", l, valid)?;
        self.check_layers(["prefix K", "prefix V"], k, v, l)?;
        if l > 0 {
            let (cos, sin) = self.rope.cos_sin(&prefix_positions(valid), &self.device);
            for (buf, (k, v)) in self.layers.iter_mut().zip(k.iter().zip(v)) {
                write_rows(
                    &mut buf.prefix_k,
                    0..l,
                    apply_rotate_half(k.clone(), &cos, &sin),
                );
                write_rows(&mut buf.prefix_v, 0..l, v.clone());
            }
        }
        self.prefix_valid = Some(valid.to_vec());
        self.ring.clear();
        self.merged = None;
        Ok(())
    }

    /// Pushes a frame (`add_new_prefix`): its per-layer keys (**before** rotation) and values
    /// `[F, kv_heads, head_dim]`, encoded over `[P; frame]`, and its pad mask (`F` entries).
    /// Writes the slot the ring's pointer names; returns how many frames were evicted (1 when the
    /// window was full, else 0).
    ///
    /// A merge in progress keeps the buffer it built; the new frame shows up at the next merge.
    ///
    /// # Errors
    /// [`CacheError::PrefixNotSet`] if `L > 0` and no prefix was set; wrong layer count, shapes,
    /// dtype, device or validity length. Nothing changes on error.
    pub fn push_frame(
        &mut self,
        k: &[Tensor<3>],
        v: &[Tensor<3>],
        valid: &[bool],
    ) -> Result<usize, CacheError> {
        self.prefix_or_err()?;
        let f = self.layout.frame_len();
        check_len("frame", f, valid)?;
        self.check_layers(["frame K", "frame V"], k, v, f)?;
        let push = self.ring.push();
        let rows = self.layout.slot_rows(push.slot);
        for (buf, (k, v)) in self.layers.iter_mut().zip(k.iter().zip(v)) {
            write_rows(&mut buf.ring_k, rows.clone(), k.clone());
            write_rows(&mut buf.ring_v, rows.clone(), v.clone());
        }
        self.slot_valid[push.slot].copy_from_slice(valid);
        Ok(push.evicted)
    }

    /// Drops the oldest frame (`evict_source_prefix`); returns 1 if one was dropped, 0 if the
    /// window was empty. The slot's data stays until a push overwrites it.
    pub fn evict_oldest(&mut self) -> usize {
        usize::from(self.ring.evict_oldest().is_some())
    }

    /// Empties the window (the prefix stays).
    pub fn clear_window(&mut self) {
        self.ring.clear();
    }

    /// Merges (`merge_caches`): writes `P` and the window's frames oldest first into each layer's
    /// merged buffer, rotating every cached key at its position in `[P; window; D]`, zeroes `D`
    /// (nothing of the previous chunk's denoising stays visible), and returns the host-side
    /// description. `D` goes right after the frames, at `L + n·F`.
    ///
    /// The window is gathered as at most two runs of consecutive ring slots (one before the
    /// wrap, one after), each rotated and written with one op per layer.
    ///
    /// # Errors
    /// [`CacheError::PrefixNotSet`] if `L > 0` and no prefix was set.
    pub fn merge(&mut self) -> Result<MergedContext, CacheError> {
        self.merge_with(&RunsGather)
    }

    /// [`merge`](Self::merge) with the window written and `D` zeroed by `gather` (one call per
    /// layer, one plan per merge) instead of this crate's ops; `P` is copied as in `merge`.
    ///
    /// # Errors
    /// [`CacheError::PrefixNotSet`]; [`CacheError::Gather`] if `gather` fails (the merged
    /// buffers then hold zeros: they are rebuilt by every merge, the ring and prefix are intact).
    pub fn merge_with<G: WindowGather>(&mut self, gather: &G) -> Result<MergedContext, CacheError> {
        let prefix_valid = self.prefix_or_err()?.to_vec();
        let window: Vec<Vec<bool>> = self.window_valid().iter().map(|f| f.to_vec()).collect();
        let ctx = MergedContext::new(self.layout, &prefix_valid, window);
        let (l, f) = (self.layout.prefix_len(), self.layout.frame_len());
        let mut src = Vec::new();
        let mut positions = Vec::new();
        for (slots, first) in self.ring.logical_runs() {
            src.extend(slots.start * f..slots.end * f);
            positions.extend(
                ctx.positions().frames[first..first + slots.len()]
                    .iter()
                    .flatten()
                    .copied(),
            );
        }
        let d = ctx.dynamic_offset()..ctx.dynamic_offset() + self.layout.dynamic_len();
        let plan = if src.is_empty() {
            None
        } else {
            let (cos, sin) = self.window_rope(positions);
            Some(
                gather
                    .plan(src, l, cos, sin, d.clone())
                    .map_err(CacheError::Gather)?,
            )
        };
        for buf in &mut self.layers {
            if l > 0 {
                self.merged_relocations +=
                    write_rows(&mut buf.merged_k, 0..l, buf.prefix_k.clone())
                        + write_rows(&mut buf.merged_v, 0..l, buf.prefix_v.clone());
            }
            let Some(plan) = &plan else {
                self.merged_relocations +=
                    u64::from(!buf.merged_k.can_mut()) + u64::from(!buf.merged_v.can_mut());
                zero_rows(&mut buf.merged_k, &mut buf.merged_v, &d);
                continue;
            };
            self.merged_relocations +=
                u64::from(!buf.merged_k.can_mut()) + u64::from(!buf.merged_v.can_mut());
            let (shape, dtype) = (buf.merged_k.shape(), buf.merged_k.dtype());
            let (mk, mv) = (buf.merged_k.extract(), buf.merged_v.extract());
            match gather.gather(plan, mk, mv, &buf.ring_k, &buf.ring_v) {
                Ok((k, v)) => (buf.merged_k, buf.merged_v) = (k, v),
                Err(e) => {
                    for b in [&mut buf.merged_k, &mut buf.merged_v] {
                        *b = Tensor::zeros(shape.clone(), (&self.device, dtype));
                    }
                    self.merged_relocations += 2;
                    return Err(CacheError::Gather(e));
                }
            }
        }
        self.merged = Some(ctx.clone());
        Ok(ctx)
    }

    /// The window's cos/sin rows at `positions`: the last merge's when the positions repeat.
    fn window_rope(&mut self, positions: Vec<usize>) -> (Tensor<2>, Tensor<2>) {
        if let Some(w) = self
            .window_rope
            .as_ref()
            .filter(|w| w.positions == positions)
        {
            return (w.cos.clone(), w.sin.clone());
        }
        let (cos, sin) = self.rope.cos_sin(&positions, &self.device);
        self.window_rope_uploads += 1;
        self.window_rope = Some(WindowRope {
            positions,
            cos: cos.clone(),
            sin: sin.clone(),
        });
        (cos, sin)
    }

    /// How many merges uploaded new window RoPE rows; the others reused the previous merge's
    /// (the positions were the same).
    pub fn window_rope_uploads(&self) -> u64 {
        self.window_rope_uploads
    }

    fn merged_or_err(&self, what: &'static str) -> Result<&MergedContext, CacheError> {
        self.merged.as_ref().ok_or(CacheError::NotMerged(what))
    }

    /// Writes one layer's dynamic keys (**already rotated** at
    /// [`MergedContext::dynamic_positions`]) and values `[S, kv_heads, head_dim]` into the
    /// merged buffer's `D` region.
    ///
    /// # Errors
    /// Not merged; layer out of range; wrong shape, dtype or device.
    pub fn write_dynamic(
        &mut self,
        layer: usize,
        k_rotated: Tensor<3>,
        v: Tensor<3>,
    ) -> Result<(), CacheError> {
        let offset = self.merged_or_err("write_dynamic")?.dynamic_offset();
        self.check_layer(layer)?;
        let s = self.layout.dynamic_len();
        self.check_tensor("dynamic K", &k_rotated, s)?;
        self.check_tensor("dynamic V", &v, s)?;
        let buf = &mut self.layers[layer];
        self.merged_relocations += write_rows(&mut buf.merged_k, offset..offset + s, k_rotated)
            + write_rows(&mut buf.merged_v, offset..offset + s, v);
        Ok(())
    }

    /// Writes rows `[start, start + r)` of one layer's `D` region from keys (**already rotated**
    /// at those rows' [`MergedContext::dynamic_positions`]) and values `[r, kv_heads, head_dim]`,
    /// leaving the other `D` rows as they are. For models whose `D` is filled in parts: SmolVLA
    /// writes its state token (row 0) once per chunk and its `H` action tokens (rows `1..`) at
    /// every denoising step. [`write_dynamic`](Self::write_dynamic) is `start = 0, r = S`.
    ///
    /// # Errors
    /// Not merged; layer out of range; [`CacheError::DynamicRows`] if `start + r > S` or
    /// `r = 0`; wrong shape (other than the row count), dtype or device.
    pub fn write_dynamic_rows(
        &mut self,
        layer: usize,
        start: usize,
        k_rotated: Tensor<3>,
        v: Tensor<3>,
    ) -> Result<(), CacheError> {
        let offset = self.merged_or_err("write_dynamic_rows")?.dynamic_offset();
        self.check_layer(layer)?;
        let s = self.layout.dynamic_len();
        let r = k_rotated.dims()[0];
        if r == 0 || start + r > s {
            return Err(CacheError::DynamicRows {
                start,
                rows: r,
                dynamic_len: s,
            });
        }
        self.check_tensor("dynamic K", &k_rotated, r)?;
        self.check_tensor("dynamic V", &v, r)?;
        let rows = offset + start..offset + start + r;
        let buf = &mut self.layers[layer];
        self.merged_relocations += write_rows(&mut buf.merged_k, rows.clone(), k_rotated)
            + write_rows(&mut buf.merged_v, rows, v);
        Ok(())
    }

    /// A plan for [`write_dynamic_rows_with`](Self::write_dynamic_rows_with): rows
    /// `[start, start + rows)` of `D` in this merge, their keys rotated by `gather` with `cos`,
    /// `sin` (`[rows, head_dim / 2]`, f32, at those rows' [`MergedContext::dynamic_positions`]).
    /// Made once and reused by every layer and every denoising step of the merged layout.
    ///
    /// # Errors
    /// Not merged; [`CacheError::DynamicRows`] if `start + rows > S` or `rows = 0`; the
    /// gather's own (wrapped).
    pub fn dynamic_rows_plan<G: WindowGather>(
        &self,
        gather: &G,
        start: usize,
        rows: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
    ) -> Result<DynamicRowsPlan<G::Plan>, CacheError> {
        let offset = self.merged_or_err("dynamic_rows_plan")?.dynamic_offset();
        let s = self.layout.dynamic_len();
        if rows == 0 || start + rows > s {
            return Err(CacheError::DynamicRows {
                start,
                rows,
                dynamic_len: s,
            });
        }
        let plan = gather
            .plan((0..rows).collect(), offset + start, cos, sin, 0..0)
            .map_err(CacheError::Gather)?;
        Ok(DynamicRowsPlan { plan, rows, offset })
    }

    /// [`write_dynamic_rows`](Self::write_dynamic_rows) with keys **not yet rotated**: `gather`
    /// rotates them into `D` as it copies (one fused kernel for K and V on CUDA, where the
    /// rotation and two row writes are otherwise three launches). `k`, `v` `[rows, kv_heads,
    /// head_dim]` may be strided views.
    ///
    /// # Errors
    /// Not merged; [`CacheError::StaleDynamicPlan`] for a plan of another merged layout; layer
    /// out of range; wrong shape (the plan's row count), dtype or device; the gather's own, after
    /// which the layer's merged buffers are zeroed (as a failed [`merge_with`](Self::merge_with)).
    pub fn write_dynamic_rows_with<G: WindowGather>(
        &mut self,
        gather: &G,
        plan: &DynamicRowsPlan<G::Plan>,
        layer: usize,
        k: Tensor<3>,
        v: Tensor<3>,
    ) -> Result<(), CacheError> {
        let offset = self
            .merged_or_err("write_dynamic_rows_with")?
            .dynamic_offset();
        if plan.offset != offset {
            return Err(CacheError::StaleDynamicPlan {
                planned: plan.offset,
                offset,
            });
        }
        self.check_layer(layer)?;
        self.check_tensor("dynamic K", &k, plan.rows)?;
        self.check_tensor("dynamic V", &v, plan.rows)?;
        let buf = &mut self.layers[layer];
        self.merged_relocations +=
            u64::from(!buf.merged_k.can_mut()) + u64::from(!buf.merged_v.can_mut());
        let (shape, dtype) = (buf.merged_k.shape(), buf.merged_k.dtype());
        let (mk, mv) = (buf.merged_k.extract(), buf.merged_v.extract());
        match gather.gather(&plan.plan, mk, mv, &k, &v) {
            Ok((k, v)) => {
                (buf.merged_k, buf.merged_v) = (k, v);
                Ok(())
            }
            Err(e) => {
                for b in [&mut buf.merged_k, &mut buf.merged_v] {
                    *b = Tensor::zeros(shape.clone(), (&self.device, dtype));
                }
                self.merged_relocations += 2;
                Err(CacheError::Gather(e))
            }
        }
    }

    /// Zeroes the `D` region of every layer, as a merge does (for a caller that reuses one merge
    /// for several chunks).
    ///
    /// # Errors
    /// Not merged.
    pub fn reset_dynamic(&mut self) -> Result<(), CacheError> {
        let offset = self.merged_or_err("reset_dynamic")?.dynamic_offset();
        let rows = offset..offset + self.layout.dynamic_len();
        for buf in &mut self.layers {
            self.merged_relocations +=
                u64::from(!buf.merged_k.can_mut()) + u64::from(!buf.merged_v.can_mut());
            zero_rows(&mut buf.merged_k, &mut buf.merged_v, &rows);
        }
        Ok(())
    }

    /// Ends the merge (`split_caches`): the merged buffer is free for the next merge; the ring
    /// stays the source of truth. Merged accessors fail until the next merge.
    pub fn split(&mut self) {
        self.merged = None;
    }

    /// How many writes into a merged buffer found it shared (a view still alive) and so replaced
    /// it by a copy: the buffer moved to a new allocation. Zero while every view is dropped
    /// before the next write, as documented. Work recorded against the buffers' addresses (a
    /// captured denoising loop) must be recorded again when this changes. Precise where the
    /// backend tracks uniqueness (flex, cubecl); burn-ndarray never reports a buffer unique, so
    /// there every write counts.
    pub fn merged_relocations(&self) -> u64 {
        self.merged_relocations
    }

    /// One layer's active merged keys (rotated) and values, `[L + n·F + S, kv_heads, head_dim]`:
    /// views of the merged buffer. Drop them before the next write (attention consumes them), or
    /// that write has to copy the buffer instead of writing it in place.
    ///
    /// # Errors
    /// Not merged; layer out of range.
    pub fn merged_kv(&self, layer: usize) -> Result<(Tensor<3>, Tensor<3>), CacheError> {
        let rows = self.merged_or_err("merged_kv")?.active_len();
        self.merged_rows(layer, 0..rows)
    }

    /// One layer's merged context (`P` and the window, without `D`), `[L + n·F, kv_heads,
    /// head_dim]`: views, as [`merged_kv`](Self::merged_kv).
    ///
    /// # Errors
    /// Not merged; layer out of range.
    pub fn merged_context_kv(&self, layer: usize) -> Result<(Tensor<3>, Tensor<3>), CacheError> {
        let rows = self.merged_or_err("merged_context_kv")?.context_len();
        self.merged_rows(layer, 0..rows)
    }

    fn merged_rows(
        &self,
        layer: usize,
        rows: Range<usize>,
    ) -> Result<(Tensor<3>, Tensor<3>), CacheError> {
        self.check_layer(layer)?;
        let buf = &self.layers[layer];
        Ok((
            buf.merged_k.clone().slice([rows.clone()]),
            buf.merged_v.clone().slice([rows]),
        ))
    }

    /// One layer's pinned prefix: keys rotated at `P`'s positions, values, `[L, kv_heads,
    /// head_dim]` (what a new frame's encoding attends besides itself). Views, as
    /// [`merged_kv`](Self::merged_kv).
    ///
    /// # Errors
    /// Prefix not set; layer out of range.
    pub fn prefix_kv(&self, layer: usize) -> Result<(Tensor<3>, Tensor<3>), CacheError> {
        self.prefix_or_err()?;
        self.check_layer(layer)?;
        let buf = &self.layers[layer];
        Ok((buf.prefix_k.clone(), buf.prefix_v.clone()))
    }

    /// One layer's keys (**before** rotation) and values of window frame `index` (0 = oldest),
    /// `[F, kv_heads, head_dim]`: views of the ring.
    ///
    /// # Errors
    /// Layer or frame out of range.
    pub fn frame_kv(
        &self,
        layer: usize,
        index: usize,
    ) -> Result<(Tensor<3>, Tensor<3>), CacheError> {
        self.check_layer(layer)?;
        let slot = self
            .ring
            .slot_of(index)
            .ok_or(CacheError::FrameOutOfRange {
                index,
                frames: self.frames(),
            })?;
        let rows = self.layout.slot_rows(slot);
        let buf = &self.layers[layer];
        Ok((
            buf.ring_k.clone().slice([rows.clone()]),
            buf.ring_v.clone().slice([rows]),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{KvShape, Regions, SuffixRule};
    use burn::tensor::TensorData;

    const KVH: usize = 2;
    const HD: usize = 4;

    fn layout(l: usize, f: usize, n: usize, s: usize, layers: usize) -> CacheLayout {
        CacheLayout::new(
            Regions {
                prefix_len: l,
                frame_len: f,
                max_frames: n,
                dynamic_len: s,
            },
            KvShape {
                layers,
                kv_heads: KVH,
                head_dim: HD,
            },
        )
        .unwrap()
    }

    #[allow(deprecated)]
    fn devices() -> [Device; 2] {
        [Device::flex(), Device::ndarray()]
    }

    /// Rows filled with `base + row index`, so every row is recognisable.
    fn rows(rows: usize, base: f32, device: &Device) -> Tensor<3> {
        let data: Vec<f32> = (0..rows * KVH * HD)
            .map(|i| base + (i / (KVH * HD)) as f32)
            .collect();
        Tensor::from_data(TensorData::new(data, [rows, KVH, HD]), (device, DType::F32))
    }

    fn per_layer(layers: usize, r: usize, base: f32, device: &Device) -> Vec<Tensor<3>> {
        (0..layers)
            .map(|i| rows(r, base + 1000.0 * i as f32, device))
            .collect()
    }

    fn host(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_to_vec().unwrap()
    }

    /// Address of a buffer's first element, read through the backend primitive.
    #[allow(deprecated)]
    fn data_ptr(t: &Tensor<3>) -> usize {
        use burn::backend::ndarray::NdArrayTensor;
        if let Ok(ft) = t.clone().try_into_primitive::<burn::backend::Flex>() {
            return ft.bytes().as_ptr() as usize;
        }
        match t.clone().try_into_primitive::<burn::backend::NdArray>() {
            Ok(NdArrayTensor::F32(s)) => s.view().as_ptr() as usize,
            other => panic!("unexpected primitive {other:?}"),
        }
    }

    fn ptrs(cache: &KvCache) -> Vec<usize> {
        cache
            .layers
            .iter()
            .flat_map(|l| l.all().map(data_ptr))
            .collect()
    }

    #[test]
    fn caller_mistakes_are_typed_errors() {
        let device = Device::flex();
        let lay = layout(2, 3, 2, 2, 2);
        let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
        let f = |base| per_layer(2, 3, base, &device);
        // Prefix first.
        assert_eq!(
            c.push_frame(&f(0.0), &f(0.0), &[true; 3]),
            Err(CacheError::PrefixNotSet(2))
        );
        assert_eq!(c.merge().unwrap_err(), CacheError::PrefixNotSet(2));
        assert!(matches!(
            c.set_prefix(
                &per_layer(2, 2, 0.0, &device),
                &per_layer(2, 2, 0.0, &device),
                &[true]
            ),
            Err(CacheError::ValidityLength { what: "prefix", .. })
        ));
        c.set_prefix(
            &per_layer(2, 2, 0.0, &device),
            &per_layer(2, 2, 0.0, &device),
            &[true, false],
        )
        .unwrap();
        // Layer count, shape, dtype, device, validity.
        assert!(matches!(
            c.push_frame(&f(0.0)[..1], &f(0.0), &[true; 3]),
            Err(CacheError::LayerCount {
                expected: 2,
                got: 1,
                ..
            })
        ));
        assert!(matches!(
            c.push_frame(&per_layer(2, 2, 0.0, &device), &f(0.0), &[true; 3]),
            Err(CacheError::Shape {
                what: "frame K",
                ..
            })
        ));
        let f64s: Vec<Tensor<3>> = f(0.0).into_iter().map(|t| t.cast(DType::F64)).collect();
        assert!(matches!(
            c.push_frame(&f(0.0), &f64s, &[true; 3]),
            Err(CacheError::DType {
                what: "frame V",
                ..
            })
        ));
        #[allow(deprecated)]
        let other = per_layer(2, 3, 0.0, &Device::ndarray());
        assert_eq!(
            c.push_frame(&other, &f(0.0), &[true; 3]),
            Err(CacheError::Device { what: "frame K" })
        );
        assert!(matches!(
            c.push_frame(&f(0.0), &f(0.0), &[true; 2]),
            Err(CacheError::ValidityLength { what: "frame", .. })
        ));
        assert_eq!(c.frames(), 0, "failed pushes change nothing");
        // Merged-buffer operations outside merge..split.
        let d = || rows(2, 0.0, &device);
        assert_eq!(
            c.write_dynamic(0, d(), d()),
            Err(CacheError::NotMerged("write_dynamic"))
        );
        assert!(matches!(c.merged_kv(0), Err(CacheError::NotMerged(_))));
        assert!(matches!(c.reset_dynamic(), Err(CacheError::NotMerged(_))));
        c.push_frame(&f(0.0), &f(0.0), &[true; 3]).unwrap();
        c.merge().unwrap();
        assert_eq!(
            c.write_dynamic(2, d(), d()),
            Err(CacheError::LayerOutOfRange {
                layer: 2,
                layers: 2
            })
        );
        assert!(matches!(
            c.write_dynamic(0, rows(3, 0.0, &device), d()),
            Err(CacheError::Shape {
                what: "dynamic K",
                ..
            })
        ));
        assert!(matches!(
            c.frame_kv(0, 1),
            Err(CacheError::FrameOutOfRange {
                index: 1,
                frames: 1
            })
        ));
        c.split();
        assert!(matches!(c.merged_kv(0), Err(CacheError::NotMerged(_))));
        // Construction.
        assert_eq!(
            KvCache::new(lay, 10000.0, DType::I32, &device).unwrap_err(),
            CacheError::NotFloat(DType::I32)
        );
        let short = RopeTable::new(HD, 10000.0, lay.max_positions() - 1);
        assert!(matches!(
            KvCache::with_rope(lay, short, DType::F32, &device),
            Err(CacheError::RopeTable { .. })
        ));
    }

    /// Whatever a chunk wrote into `D`, the next merge starts it at zero: with this crate's ops,
    /// with a plugged gather, and with an empty window (no gather at all).
    #[test]
    fn a_merge_zeroes_d_after_a_chunk_wrote_it() {
        for device in devices() {
            let (l, f, n, s) = (1, 2, 2, 3);
            let lay = layout(l, f, n, s, 2);
            let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let p = per_layer(2, l, 0.0, &device);
            c.set_prefix(&p, &p, &[true]).unwrap();
            let d_rows = |c: &KvCache, offset: usize| -> Vec<f32> {
                (0..2)
                    .flat_map(|layer| {
                        let (k, v) = c.merged_kv(layer).unwrap();
                        let (k, v) = (host(k), host(v));
                        let at = offset * KVH * HD..(offset + s) * KVH * HD;
                        [k[at.clone()].to_vec(), v[at].to_vec()].concat()
                    })
                    .collect()
            };
            let gather = RowGather { fail: false };
            for (chunk, frames) in [1usize, 2, 2, 0].into_iter().enumerate() {
                c.clear_window();
                for i in 0..frames {
                    let fr = per_layer(2, f, 100.0 * (i + 1) as f32, &device);
                    c.push_frame(&fr, &fr, &[true, true]).unwrap();
                }
                let ctx = if chunk % 2 == 0 {
                    c.merge().unwrap()
                } else {
                    c.merge_with(&gather).unwrap()
                };
                let d = ctx.dynamic_offset();
                assert_eq!(d, l + frames * f);
                assert_eq!(
                    d_rows(&c, d),
                    vec![0.0; 2 * 2 * s * KVH * HD],
                    "chunk {chunk}"
                );
                // The chunk's denoising writes D (and the window rows stay as merged).
                for layer in 0..2 {
                    c.write_dynamic(layer, rows(s, 500.0, &device), rows(s, 600.0, &device))
                        .unwrap();
                }
                assert!(d_rows(&c, d).iter().all(|&x| x >= 500.0));
                c.split();
            }
        }
    }

    #[test]
    fn partial_dynamic_writes_touch_only_their_rows() {
        for device in devices() {
            let (l, f, n, s) = (1, 2, 2, 4);
            let lay = layout(l, f, n, s, 2);
            let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let p = per_layer(2, l, 0.0, &device);
            c.set_prefix(&p, &p, &[true]).unwrap();
            let fr = per_layer(2, f, 100.0, &device);
            c.push_frame(&fr, &fr, &[true, true]).unwrap();
            assert_eq!(
                c.write_dynamic_rows(0, 0, rows(1, 0.0, &device), rows(1, 0.0, &device)),
                Err(CacheError::NotMerged("write_dynamic_rows"))
            );
            let ctx = c.merge().unwrap();
            c.reset_dynamic().unwrap();
            // Row 0 once (a state token), rows 1..4 later (action tokens), layer 1 only.
            c.write_dynamic_rows(1, 0, rows(1, 700.0, &device), rows(1, 700.0, &device))
                .unwrap();
            c.write_dynamic_rows(1, 1, rows(3, 800.0, &device), rows(3, 800.0, &device))
                .unwrap();
            let d = ctx.dynamic_offset();
            let row0 = |t: Tensor<3>| -> Vec<f32> {
                host(t).chunks(KVH * HD).map(|r| r[0]).collect::<Vec<_>>()
            };
            let (_, v1) = c.merged_kv(1).unwrap();
            assert_eq!(row0(v1)[d..], [700.0, 800.0, 801.0, 802.0]);
            let (_, v0) = c.merged_kv(0).unwrap();
            assert_eq!(row0(v0)[d..], [0.0; 4], "layer 0 untouched");
            // A full write, then row 0 rewritten: only row 0 changes.
            c.write_dynamic(0, rows(4, 800.0, &device), rows(4, 800.0, &device))
                .unwrap();
            c.write_dynamic_rows(0, 0, rows(1, 700.0, &device), rows(1, 700.0, &device))
                .unwrap();
            let (_, v0) = c.merged_kv(0).unwrap();
            assert_eq!(row0(v0)[d..], [700.0, 801.0, 802.0, 803.0]);
            // Rows past S, empty writes, wrong widths.
            for (start, r) in [(2, 3), (4, 1), (0, 5)] {
                assert_eq!(
                    c.write_dynamic_rows(0, start, rows(r, 0.0, &device), rows(r, 0.0, &device)),
                    Err(CacheError::DynamicRows {
                        start,
                        rows: r,
                        dynamic_len: s
                    })
                );
            }
            let empty = Tensor::<3>::zeros([0, KVH, HD], (&device, DType::F32));
            assert!(matches!(
                c.write_dynamic_rows(0, 0, empty.clone(), empty),
                Err(CacheError::DynamicRows { rows: 0, .. })
            ));
            assert!(matches!(
                c.write_dynamic_rows(
                    0,
                    0,
                    rows(1, 0.0, &device),
                    Tensor::zeros([1, KVH, HD + 2], (&device, DType::F32))
                ),
                Err(CacheError::Shape {
                    what: "dynamic V",
                    ..
                })
            ));
            assert!(matches!(
                c.write_dynamic_rows(2, 0, rows(1, 0.0, &device), rows(1, 0.0, &device)),
                Err(CacheError::LayerOutOfRange { .. })
            ));
        }
    }

    #[test]
    fn compact_merge_layout_and_accessors() {
        for device in devices() {
            let (l, f, n, s) = (1, 2, 3, 2);
            let lay = layout(l, f, n, s, 1);
            let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            // Values only: keys are rotated, values are copied verbatim, so V shows the order.
            c.set_prefix(
                &[rows(l, 0.0, &device)],
                &[rows(l, 500.0, &device)],
                &[true],
            )
            .unwrap();
            for i in 0..5 {
                let base = 100.0 * (i + 1) as f32;
                let ev = c
                    .push_frame(
                        &[rows(f, base, &device)],
                        &[rows(f, base, &device)],
                        &[true, i % 2 == 0],
                    )
                    .unwrap();
                assert_eq!(ev, usize::from(i >= n));
                assert_eq!(c.dynamic_offset(), l + c.frames() * f);
            }
            // Window: frames 3, 4, 5 (bases 300, 400, 500) in slots 2, 0, 1.
            assert_eq!(c.ring().logical_slots().collect::<Vec<_>>(), vec![2, 0, 1]);
            let (_, v2) = c.frame_kv(0, 2).unwrap();
            assert_eq!(host(v2)[0], 500.0);
            let ctx = c.merge().unwrap();
            assert!(ctx.is_full());
            assert_eq!(ctx.dynamic_offset(), lay.merged_rows() - s);
            // Valid tokens: P 1, frames [t, t], [t, f], [t, t] -> first D position 6.
            assert_eq!(ctx.first_dynamic_position(), 6);
            assert_eq!(c.first_dynamic_position(), 6);
            assert_eq!(ctx.dynamic_positions(), &[6, 7]);
            c.write_dynamic(0, rows(s, 900.0, &device), rows(s, 900.0, &device))
                .unwrap();
            let (k, v) = c.merged_kv(0).unwrap();
            assert_eq!(k.dims(), [lay.active_rows(n), KVH, HD]);
            let row0: Vec<f32> = host(v).chunks(KVH * HD).map(|r| r[0]).collect();
            assert_eq!(
                row0,
                vec![
                    500.0, 300.0, 301.0, 400.0, 401.0, 500.0, 501.0, 900.0, 901.0
                ]
            );
            // Keys of P are rotated once at position 0: unchanged.
            let (pk, _) = c.prefix_kv(0).unwrap();
            assert_eq!(host(pk), host(rows(l, 0.0, &device)));
            let mask = ctx.dynamic_mask(&SuffixRule::pi0(s)).unwrap();
            assert_eq!(mask.picture(), "####.###.\n####.####\n");
            c.reset_dynamic().unwrap();
            let (_, v) = c.merged_kv(0).unwrap();
            assert!(host(v)[(l + n * f) * KVH * HD..].iter().all(|x| *x == 0.0));
            c.split();
            // Warm-up layout: after an eviction D moves down by F rows.
            assert_eq!(c.evict_oldest(), 1);
            let ctx = c.merge().unwrap();
            assert!(!ctx.is_full());
            assert_eq!(ctx.dynamic_offset(), l + 2 * f);
            assert_eq!(ctx.active_len(), l + 2 * f + s);
            // A new prefix empties the window.
            c.set_prefix(&[rows(l, 0.0, &device)], &[rows(l, 0.0, &device)], &[true])
                .unwrap();
            assert_eq!(c.frames(), 0);
            assert!(c.merged_context().is_none());
        }
    }

    /// A gather of the window with plain ops, one slice per ring row (not per run as `merge`).
    struct RowGather {
        fail: bool,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("planted failure")]
    struct Planted;

    impl WindowGather for RowGather {
        type Plan = (Vec<usize>, usize, Tensor<2>, Tensor<2>, Range<usize>);

        fn plan(
            &self,
            src: Vec<usize>,
            dst: usize,
            cos: Tensor<2>,
            sin: Tensor<2>,
            zero: Range<usize>,
        ) -> Result<Self::Plan, GatherError> {
            Ok((src, dst, cos, sin, zero))
        }

        fn gather(
            &self,
            (src, dst, cos, sin, zero): &Self::Plan,
            mut mk: Tensor<3>,
            mut mv: Tensor<3>,
            rk: &Tensor<3>,
            rv: &Tensor<3>,
        ) -> Result<(Tensor<3>, Tensor<3>), GatherError> {
            if self.fail {
                return Err(GatherError::new(Planted));
            }
            for (r, &row) in src.iter().enumerate() {
                let (c, s) = (cos.clone().narrow(0, r, 1), sin.clone().narrow(0, r, 1));
                let k = apply_rotate_half(rk.clone().narrow(0, row, 1), &c, &s);
                let at = dst + r..dst + r + 1;
                mk.inplace(|b| b.slice_assign([at.clone()], k));
                let v = rv.clone().narrow(0, row, 1);
                mv.inplace(|b| b.slice_assign([at], v));
            }
            super::zero_rows(&mut mk, &mut mv, zero);
            Ok((mk, mv))
        }
    }

    /// Merges whose window positions repeat reuse the RoPE rows; the merged buffers stay bitwise
    /// those of a cache that merges the same stream for the first time.
    #[test]
    fn a_repeating_window_reuses_its_rope_rows() {
        let device = Device::flex();
        let (l, f, n, s, layers) = (2, 3, 2, 2, 1);
        let lay = layout(l, f, n, s, layers);
        let fresh_cache = || {
            let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let (k, v) = (
                per_layer(layers, l, 1.0, &device),
                per_layer(layers, l, 2.0, &device),
            );
            c.set_prefix(&k, &v, &[true, true]).unwrap();
            c
        };
        // Masks: the same for chunks 0-3, one pad from chunk 4 on.
        let valid = |chunk: usize| [true, chunk < 4, true];
        let frame = |chunk: usize| per_layer(layers, f, 10.0 * chunk as f32, &device);
        let mut c = fresh_cache();
        let mut uploads = Vec::new();
        for chunk in 0..7 {
            c.push_frame(&frame(chunk), &frame(chunk), &valid(chunk))
                .unwrap();
            c.merge().unwrap();
            uploads.push(c.window_rope_uploads());
            let mut fresh = fresh_cache();
            for i in chunk.saturating_sub(n - 1)..=chunk {
                fresh.push_frame(&frame(i), &frame(i), &valid(i)).unwrap();
            }
            fresh.merge().unwrap();
            let (kc, _) = c.merged_context_kv(0).unwrap();
            let (kf, _) = fresh.merged_context_kv(0).unwrap();
            let bits = |t: Tensor<3>| host(t).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(kc), bits(kf), "chunk {chunk}");
            c.split();
        }
        // Growing (1, then 2 frames): new positions; full with the same masks (chunks 2, 3):
        // reused; chunk 4's window mixes the masks and chunk 5's has the pad in both frames: new
        // positions each; chunk 6's window has chunk 5's masks: reused.
        assert_eq!(uploads, vec![1, 2, 2, 2, 3, 4, 4]);
    }

    #[test]
    fn merge_with_a_gather_equals_merge() {
        for device in devices() {
            let (l, f, n, s, layers) = (2, 3, 3, 2, 2);
            let lay = layout(l, f, n, s, layers);
            let mut a = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let mut b = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            for c in [&mut a, &mut b] {
                c.set_prefix(
                    &per_layer(layers, l, 1.0, &device),
                    &per_layer(layers, l, 2.0, &device),
                    &[true, false],
                )
                .unwrap();
            }
            // Warm-up, full, wrapped (two runs), after an eviction.
            for chunk in 0..6 {
                let frame = per_layer(layers, f, 10.0 * chunk as f32, &device);
                for c in [&mut a, &mut b] {
                    c.push_frame(&frame, &frame, &[true, chunk % 2 == 0, true])
                        .unwrap();
                    if chunk == 4 {
                        c.evict_oldest();
                    }
                }
                let ctx_a = a.merge().unwrap();
                let ctx_b = b.merge_with(&RowGather { fail: false }).unwrap();
                assert_eq!(ctx_a, ctx_b);
                for layer in 0..layers {
                    let (ka, va) = a.merged_context_kv(layer).unwrap();
                    let (kb, vb) = b.merged_context_kv(layer).unwrap();
                    let bits =
                        |t: Tensor<3>| host(t).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(ka), bits(kb), "chunk {chunk} layer {layer} K");
                    assert_eq!(bits(va), bits(vb), "chunk {chunk} layer {layer} V");
                }
                a.split();
                b.split();
            }
            // A failing gather is a typed error; the cache stays usable.
            let err = b.merge_with(&RowGather { fail: true }).unwrap_err();
            assert!(matches!(err, CacheError::Gather(_)), "{err:?}");
            assert!(b.merged_context().is_none());
            let ctx = b.merge().unwrap();
            let (k, _) = b.merged_kv(0).unwrap();
            assert_eq!(k.dims(), [ctx.active_len(), KVH, HD]);
        }
    }

    /// Dynamic rows written through a gather (keys rotated in the copy, K/V read from strided
    /// views) are bitwise the rows `write_dynamic_rows` writes from keys rotated beforehand; a
    /// plan of another merge and a failing gather are typed errors.
    #[test]
    fn dynamic_rows_through_a_gather_equal_rotated_writes() {
        for device in devices() {
            let (l, f, n, s) = (1, 2, 2, 4);
            let lay = layout(l, f, n, s, 2);
            let mut a = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let mut b = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let p = per_layer(2, l, 0.0, &device);
            let fr = per_layer(2, f, 100.0, &device);
            for c in [&mut a, &mut b] {
                c.set_prefix(&p, &p, &[true]).unwrap();
                c.push_frame(&fr, &fr, &[true, true]).unwrap();
            }
            let ctx = a.merge().unwrap();
            b.merge().unwrap();
            let (cos, sin) = a.rope.cos_sin(&ctx.dynamic_positions()[1..4], &device);
            // K and V as head-strided views of wider rows (as the loop's packed QKV columns).
            let view = |base: f32| {
                Tensor::cat(vec![rows(3, base, &device), rows(3, -1.0, &device)], 1)
                    .narrow(1, 0, KVH)
            };
            let (k, v) = (view(0.25), view(900.0));
            a.write_dynamic_rows(1, 1, apply_rotate_half(k.clone(), &cos, &sin), v.clone())
                .unwrap();
            let g = RowGather { fail: false };
            let plan = b
                .dynamic_rows_plan(&g, 1, 3, cos.clone(), sin.clone())
                .unwrap();
            assert_eq!(plan.rows(), 3);
            b.write_dynamic_rows_with(&g, &plan, 1, k.clone(), v.clone())
                .unwrap();
            let bits = |t: Tensor<3>| host(t).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            for layer in 0..2 {
                let (ka, va) = a.merged_kv(layer).unwrap();
                let (kb, vb) = b.merged_kv(layer).unwrap();
                assert_eq!(bits(ka), bits(kb), "layer {layer} K");
                assert_eq!(bits(va), bits(vb), "layer {layer} V");
            }
            assert_eq!(
                b.dynamic_rows_plan(&g, 2, 3, cos.clone(), sin.clone())
                    .unwrap_err(),
                CacheError::DynamicRows {
                    start: 2,
                    rows: 3,
                    dynamic_len: s
                }
            );
            assert!(matches!(
                b.write_dynamic_rows_with(&g, &plan, 1, rows(2, 0.0, &device), v.clone()),
                Err(CacheError::Shape { .. })
            ));
            let err = b
                .write_dynamic_rows_with(&RowGather { fail: true }, &plan, 1, k.clone(), v.clone())
                .unwrap_err();
            assert!(matches!(err, CacheError::Gather(_)), "{err:?}");
            // A second frame moves D: the old plan is refused.
            b.split();
            b.push_frame(&fr, &fr, &[true, true]).unwrap();
            let moved = b.merge().unwrap();
            assert_eq!(
                b.write_dynamic_rows_with(&g, &plan, 1, k, v).unwrap_err(),
                CacheError::StaleDynamicPlan {
                    planned: ctx.dynamic_offset(),
                    offset: moved.dynamic_offset()
                }
            );
        }
    }

    #[test]
    fn buffers_are_written_in_place() {
        for device in devices() {
            let (l, f, n, s, layers) = (2, 3, 2, 2, 2);
            let lay = layout(l, f, n, s, layers);
            let mut c = KvCache::new(lay, 10000.0, DType::F32, &device).unwrap();
            let before = ptrs(&c);
            c.set_prefix(
                &per_layer(layers, l, 1.0, &device),
                &per_layer(layers, l, 2.0, &device),
                &[true, true],
            )
            .unwrap();
            for chunk in 0..5 {
                let frame = per_layer(layers, f, chunk as f32, &device);
                c.push_frame(&frame, &frame, &[true, false, true]).unwrap();
                let ctx = c.merge().unwrap();
                c.reset_dynamic().unwrap();
                for _step in 0..3 {
                    for layer in 0..layers {
                        c.write_dynamic(layer, rows(s, 7.0, &device), rows(s, 8.0, &device))
                            .unwrap();
                        let (k, v) = c.merged_kv(layer).unwrap();
                        assert_eq!(k.dims()[0], ctx.active_len());
                        drop((k, v)); // attention would consume them
                    }
                }
                c.split();
                if chunk == 3 {
                    c.evict_oldest();
                }
            }
            assert_eq!(ptrs(&c), before, "a buffer was reallocated");
            if device == Device::flex() {
                assert!(c.buffers_exclusive());
                // The check is live: an outstanding view makes the buffer shared.
                assert_eq!(c.merged_relocations(), 0);
                c.merge().unwrap();
                let view = c.merged_kv(0).unwrap();
                assert!(!c.buffers_exclusive());
                // A write while the view lives copies layer 0's K and V: both buffers move.
                c.write_dynamic(0, rows(s, 1.0, &device), rows(s, 2.0, &device))
                    .unwrap();
                assert_eq!(c.merged_relocations(), 2);
                drop(view);
                assert!(c.buffers_exclusive());
            }
        }
    }

    #[test]
    fn allocated_bytes_are_measured_and_constant() {
        for device in devices() {
            // burn-ndarray has no bf16.
            let other = if device == Device::flex() {
                (DType::BF16, 2)
            } else {
                (DType::F64, 8)
            };
            for (dtype, size) in [(DType::F32, 4), other] {
                let (l, f, n, s, layers) = (2, 3, 2, 2, 3);
                let lay = layout(l, f, n, s, layers);
                let mut c = KvCache::new(lay, 10000.0, dtype, &device).unwrap();
                // The layout's arithmetic: K and V, every layer, rows × kv heads × head dim.
                let row = 2 * layers * KVH * HD * size;
                let want = CacheBytes {
                    ring: n * f * row,
                    pinned: l * row,
                    merged: (l + n * f + s) * row,
                };
                assert_eq!(c.allocated_bytes(), want);
                assert_eq!(want.total(), want.ring + want.pinned + want.merged);
                let t = |r, base| -> Vec<Tensor<3>> {
                    per_layer(layers, r, base, &device)
                        .into_iter()
                        .map(|t| t.cast(dtype))
                        .collect()
                };
                c.set_prefix(&t(l, 1.0), &t(l, 2.0), &[true, false])
                    .unwrap();
                for chunk in 0..3 * n + 1 {
                    let frame = t(f, chunk as f32);
                    c.push_frame(&frame, &frame, &[true, false, true]).unwrap();
                    assert_eq!(c.allocated_bytes(), want, "after push {chunk}");
                    c.merge().unwrap();
                    c.reset_dynamic().unwrap();
                    for layer in 0..layers {
                        let d = rows(s, 7.0, &device).cast(dtype);
                        c.write_dynamic(layer, d.clone(), d).unwrap();
                    }
                    let view = c.merged_kv(0).unwrap();
                    assert_eq!(c.allocated_bytes(), want, "views are not counted");
                    drop(view);
                    c.split();
                    if chunk % 3 == 2 {
                        c.evict_oldest();
                    }
                    assert_eq!(c.allocated_bytes(), want, "after chunk {chunk}");
                }
                c.clear_window();
                assert_eq!(c.allocated_bytes(), want);
            }
        }
    }

    #[test]
    fn bf16_cache_stores_and_rotates_in_bf16() {
        let device = Device::flex();
        let lay = layout(0, 2, 2, 1, 1);
        let mut c = KvCache::new(lay, 10000.0, DType::BF16, &device).unwrap();
        let k = rows(2, 0.5, &device).cast(DType::BF16);
        assert!(matches!(
            c.push_frame(
                &[rows(2, 0.5, &device)],
                std::slice::from_ref(&k),
                &[true, true]
            ),
            Err(CacheError::DType { .. })
        ));
        c.push_frame(
            std::slice::from_ref(&k),
            std::slice::from_ref(&k),
            &[true, true],
        )
        .unwrap();
        c.push_frame(
            std::slice::from_ref(&k),
            std::slice::from_ref(&k),
            &[true, true],
        )
        .unwrap();
        c.merge().unwrap();
        let (mk, _) = c.merged_kv(0).unwrap();
        assert_eq!(mk.dtype(), DType::BF16);
        // Second frame sits at positions 2, 3: rotated exactly like the shared RoPE does.
        let (cos, sin) = c.rope().cos_sin(&[2, 3], &device);
        let want = apply_rotate_half(k, &cos, &sin);
        let got = mk.narrow(0, 2, 2);
        assert_eq!(
            got.into_data().as_bytes().to_vec(),
            want.into_data().as_bytes().to_vec()
        );
    }
}
