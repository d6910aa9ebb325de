//! Flow-matching sampling: the reference prefix (frame, then the state token) and the Euler
//! loop from t = 1 (noise) to t = 0 (actions).

use burn::prelude::*;
use reflex_cache::positions::positions_after;

use super::model::SmolVlaModel;
use crate::error::{ModelError, Result};
use crate::pi0::{
    ConcatAttention, Context, Embedded, FrameInputs, Noise, Sampled, StepTrace, euler_times,
};

/// The reference prefix of one observation, encoded: the frame's embeddings and its context,
/// and the full context the expert attends (`[frame ; state token]`, keys rotated).
#[derive(Debug, Clone)]
pub struct Prefix {
    /// The frame's tokens (cameras, then language), before the VLM.
    pub frame: Embedded,
    /// The frame's context (its K/V rotated at `0..`).
    pub frame_context: Context,
    /// `[frame ; state]`: what the expert attends.
    pub context: Context,
}

impl SmolVlaModel {
    /// Seeded N(0, I) noise `[chunk, max_action_dim]`, f32 (host-side: the same on every
    /// backend).
    pub fn seeded_noise(&self, seed: u64) -> Tensor<2> {
        let a = &self.arch;
        crate::pi0::sample::seeded_noise(seed, a.chunk_size, a.max_action_dim, &self.device)
    }

    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>> {
        let a = &self.arch;
        crate::pi0::sample::resolve_noise(noise, a.chunk_size, a.max_action_dim, &self.device)
    }

    /// The Euler loop over a prepared context (frames + state token): `steps` (default: the
    /// configured `num_steps`) steps `x ← x + dt·v(x, t_k)` from the noise, with PI0's schedule
    /// ([`euler_times`]: exactly 1.0, 0.9, …, 0.1 for 10 steps). The cross-layer K/V and the
    /// self layers' mask are computed once, before the loop: they do not depend on `t`.
    pub fn euler(
        &self,
        context: &Context,
        first_position: usize,
        noise: Noise,
        steps: Option<usize>,
        trace: bool,
    ) -> Result<Sampled> {
        let steps = steps.unwrap_or(self.arch.num_steps);
        if steps == 0 {
            return Err(ModelError::Config("at least one Euler step".into()));
        }
        let mut x = self.resolve_noise(noise)?;
        let cross = self.cross_kv(context)?;
        let mut attend = ConcatAttention::new(context, &self.suffix_rule(), &self.device);
        let (dt, times) = euler_times(steps);
        let mut trace_steps = Vec::new();
        for t in times {
            let v = self.denoise_step_with(&x, t, first_position, &cross, &mut attend)?;
            if trace {
                trace_steps.push(StepTrace {
                    t,
                    x_t: x.clone(),
                    v_t: v.clone(),
                });
            }
            x = x + v.mul_scalar(dt);
        }
        Ok(Sampled {
            actions: x,
            steps: trace_steps,
        })
    }

    /// The reference prefix (N = 1, L = 0): embed the frame, encode it as one segment at
    /// positions `cumsum(valid) − 1`, rotate it, then the state token over it at position
    /// `valid(frame)` ([`SmolVlaModel::encode_state`]), rotated and appended.
    pub fn encode_prefix(&self, frame: &FrameInputs, state: &Tensor<1>) -> Result<Prefix> {
        let embedded = self.embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )?;
        let positions = positions_after(0, &embedded.valid);
        let seg = self.encode_segment(embedded.embs.clone(), &embedded.valid, &positions, None)?;
        let frame_context = self.rotate_segment(&seg)?;
        let state_seg = self.encode_state(state, &frame_context, frame_context.num_valid())?;
        let context = Context::concat(&[&frame_context, &self.rotate_segment(&state_seg)?])?;
        Ok(Prefix {
            frame: embedded,
            frame_context,
            context,
        })
    }

    /// The reference computation: [`SmolVlaModel::encode_prefix`], then the Euler loop with
    /// the action tokens after every valid prefix token. Returns `[chunk, max_action_dim]` f32
    /// actions (the policy keeps the first `action_dim` columns).
    pub fn sample_actions(
        &self,
        frame: &FrameInputs,
        state: &Tensor<1>,
        noise: Noise,
    ) -> Result<Tensor<2>> {
        Ok(self
            .sample_actions_traced(frame, state, noise, false)?
            .1
            .actions)
    }

    /// [`SmolVlaModel::sample_actions`] that also returns the encoded prefix and, when
    /// `trace`, every step.
    pub fn sample_actions_traced(
        &self,
        frame: &FrameInputs,
        state: &Tensor<1>,
        noise: Noise,
        trace: bool,
    ) -> Result<(Prefix, Sampled)> {
        let prefix = self.encode_prefix(frame, state)?;
        let first = prefix.context.num_valid();
        let sampled = self.euler(&prefix.context, first, noise, None, trace)?;
        Ok((prefix, sampled))
    }
}
