//! Who runs the VLM, counted independently of the policy's own counters: a wrapper model that
//! counts `embed_frame` and `encode_segment` calls. Reflex encodes each frame once, in
//! `observe`; Standard re-encodes the whole window at every `act`.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use burn::prelude::*;
use burn::tensor::{DType, Int};
use reflex_cache::{RopeTable, SuffixRule};
use reflex_models::PiModel;
use reflex_models::Result;
use reflex_models::pi0::{
    Context, Embedded, FrameInputs, LayerKv, Noise, SegmentKv, SegmentPlan, StepConstants,
    SuffixAttention,
};
use reflex_models::streaming::{ModelGeometry, Strategy, StreamingModel, StreamingPolicy};

use crate::fixtures::*;

struct Counting {
    inner: Arc<PiModel>,
    frames: AtomicUsize,
    segments: AtomicUsize,
}

impl StreamingModel for Counting {
    type ChunkState = <PiModel as StreamingModel>::ChunkState;
    type ChunkConstants = <PiModel as StreamingModel>::ChunkConstants;
    type HeadPlan = <PiModel as StreamingModel>::HeadPlan;

    fn name(&self) -> &'static str {
        "counting pi0"
    }
    fn geometry(&self) -> ModelGeometry {
        StreamingModel::geometry(self.inner.as_ref())
    }
    fn rope(&self) -> &RopeTable {
        StreamingModel::rope(self.inner.as_ref())
    }
    fn dtype(&self) -> DType {
        StreamingModel::dtype(self.inner.as_ref())
    }
    fn device(&self) -> &Device {
        StreamingModel::device(self.inner.as_ref())
    }
    fn dynamic_len(&self) -> usize {
        self.inner.dynamic_len()
    }
    fn dynamic_rule(&self) -> SuffixRule {
        self.inner.dynamic_rule()
    }
    fn head_rows(&self) -> usize {
        self.inner.head_rows()
    }
    fn frame_len(&self, cameras: usize, text: usize) -> usize {
        self.inner.frame_len(cameras, text)
    }
    fn frame_validity(&self, frame: &FrameInputs) -> Result<Vec<bool>> {
        self.inner.frame_validity(frame)
    }
    fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded> {
        StreamingModel::embed_text(self.inner.as_ref(), tokens, masks)
    }
    fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        self.segments.fetch_add(1, Ordering::Relaxed);
        StreamingModel::encode_segment(self.inner.as_ref(), embs, valid, positions, context)
    }
    fn frame_ids(&self, frame: &FrameInputs) -> Result<Option<Tensor<1, Int>>> {
        self.inner.frame_ids(frame)
    }
    fn embed_frame_ids(
        &self,
        images: &Tensor<4>,
        image_masks: &[bool],
        ids: Option<&Tensor<1, Int>>,
        token_masks: &[bool],
    ) -> Result<Embedded> {
        self.frames.fetch_add(1, Ordering::Relaxed);
        StreamingModel::embed_frame_ids(self.inner.as_ref(), images, image_masks, ids, token_masks)
    }
    fn segment_plan(
        &self,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentPlan> {
        StreamingModel::segment_plan(self.inner.as_ref(), valid, positions, context)
    }
    fn encode_segment_planned(
        &self,
        embs: Tensor<2>,
        plan: &SegmentPlan,
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        self.segments.fetch_add(1, Ordering::Relaxed);
        StreamingModel::encode_segment_planned(self.inner.as_ref(), embs, plan, context)
    }
    fn rotate(&self, x: Tensor<3>, positions: &[usize]) -> Result<Tensor<3>> {
        StreamingModel::rotate(self.inner.as_ref(), x, positions)
    }
    fn check_state(&self, state: Option<&Tensor<1>>) -> Result<()> {
        self.inner.check_state(state)
    }
    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>> {
        self.inner.resolve_noise(noise)
    }
    fn chunk_head(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Option<Vec<LayerKv>>> {
        self.inner.chunk_head(state, context, position)
    }
    fn head_plan(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Self::HeadPlan> {
        self.inner.head_plan(state, context, position)
    }
    fn chunk_head_planned(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        plan: &Self::HeadPlan,
    ) -> Result<Option<Vec<LayerKv>>> {
        self.inner.chunk_head_planned(state, context, plan)
    }
    fn begin_chunk(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        constants: &Self::ChunkConstants,
    ) -> Result<Self::ChunkState> {
        self.inner.begin_chunk(state, context, constants)
    }
    fn chunk_constants(&self, context_valid: &[bool]) -> Result<Self::ChunkConstants> {
        self.inner.chunk_constants(context_valid)
    }
    fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants> {
        self.inner.step_constants(t, first_position)
    }
    fn step(
        &self,
        x_t: &Tensor<2>,
        constants: &StepConstants,
        chunk: &Self::ChunkState,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        self.inner.step(x_t, constants, chunk, attend)
    }
}

#[test]
fn reflex_encodes_once_standard_reencodes_the_window() {
    let inner = load_pi("pi0", &Device::flex());
    let n = 3;
    for strategy in [Strategy::Reflex, Strategy::Standard] {
        let model = Arc::new(Counting {
            inner: Arc::clone(&inner),
            frames: AtomicUsize::new(0),
            segments: AtomicUsize::new(0),
        });
        let cfg = config(inner.as_ref(), n, 4).with_strategy(strategy);
        let p = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
        let (tokens, masks) = instruction(inner.as_ref(), 4);
        p.reset(&tokens, &masks).unwrap();
        assert_eq!(model.segments.load(Ordering::Relaxed), 1, "P, once");
        let mut want = 0;
        for (i, s) in stream(inner.as_ref(), 2 * n + 1, 3).iter().enumerate() {
            p.observe(s.frame.clone()).unwrap();
            let after_observe = model.frames.load(Ordering::Relaxed);
            p.act(s.state.as_ref(), s.noise.clone()).unwrap();
            let in_act = model.frames.load(Ordering::Relaxed) - after_observe;
            let window = (i + 1).min(n);
            match strategy {
                Strategy::Standard => assert_eq!((after_observe - want, in_act), (0, window)),
                _ => assert_eq!((after_observe - want, in_act), (1, 0)),
            }
            want = model.frames.load(Ordering::Relaxed);
        }
        assert_eq!(p.stats().frame_encodes as usize, want);
        assert_eq!(model.segments.load(Ordering::Relaxed), 1 + want);
    }
}
