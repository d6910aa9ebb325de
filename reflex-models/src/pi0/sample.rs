//! Flow-matching sampling: Euler from t = 1 (noise) to t = 0 (actions).

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_cache::positions::{count_valid, positions_after};

use super::context::Context;
use super::forward::{Embedded, check_finite};
use super::model::PiModel;
use crate::error::{ModelError, Result};

/// One observation: every camera and its prompt tokens.
#[derive(Debug, Clone)]
pub struct FrameInputs {
    /// `[Ncam, 3, S, S]`, float in `[-1, 1]`.
    pub images: Tensor<4>,
    /// `[Ncam]`, `false` = camera absent.
    pub image_masks: Vec<bool>,
    /// Prompt token ids `[L]` (PI0.5: including the discretised state).
    pub tokens: Vec<u32>,
    /// `[L]`, `false` = padding.
    pub token_masks: Vec<bool>,
}

/// The noise `x₁` the flow starts from.
#[derive(Debug, Clone)]
pub enum Noise {
    /// Explicit `[chunk, max_action_dim]` noise (boxed: a tensor handle is large).
    Given(Box<Tensor<2>>),
    /// N(0, I) drawn on the host from this seed ([`crate::noise::gaussian`]): the same on every
    /// backend.
    Seeded(u64),
}

/// One Euler step as taken.
#[derive(Debug, Clone)]
pub struct StepTrace {
    /// The time the velocity was evaluated at.
    pub t: f32,
    /// The input `x_t`, `[chunk, max_action_dim]` f32.
    pub x_t: Tensor<2>,
    /// The velocity, `[chunk, max_action_dim]` f32.
    pub v_t: Tensor<2>,
}

/// Actions with the path that produced them.
#[derive(Debug, Clone)]
pub struct Sampled {
    /// `[chunk, max_action_dim]` f32: `x` at t = 0.
    pub actions: Tensor<2>,
    /// Every step (empty unless traced).
    pub steps: Vec<StepTrace>,
}

/// The Euler step `dt = f32(−1/steps)` and times `t_k = f32(1 + k·(−1/steps))`, the product
/// and sum in f64 with the f64 step, rounded once (never accumulated): exactly 1.0, 0.9, …, 0.1
/// in f32 for 10 steps, as LeRobot 0.6.1 does (its `dt` is a Python float; the update
/// `x + dt·v` runs in f32). Using the f32 `dt` inside the f64 product instead gives
/// 0.29999998 at k = 7, one ulp off the reference.
pub fn euler_times(steps: usize) -> (f32, Vec<f32>) {
    let dt64 = -1.0f64 / steps as f64;
    let times = (0..steps).map(|k| (1.0 + k as f64 * dt64) as f32).collect();
    (dt64 as f32, times)
}

/// Seeded N(0, I) noise `[chunk, width]` in f32, drawn on the host (the same on every backend).
pub(crate) fn seeded_noise(seed: u64, chunk: usize, width: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(crate::noise::gaussian(seed, chunk * width), [chunk, width]),
        (device, DType::F32),
    )
}

/// The Euler loop's starting point from `noise`: f32 `[chunk, width]`, finite.
///
/// Seeded noise always has that shape.
///
/// # Errors
/// Another shape; NaN/Inf.
pub(crate) fn resolve_noise(
    noise: Noise,
    chunk: usize,
    width: usize,
    device: &Device,
) -> Result<Tensor<2>> {
    // Seeded noise is finite by construction: only given noise is checked (a read-back, i.e.
    // a device sync, that the per-chunk path should not pay for nothing).
    let x = match noise {
        Noise::Given(x) => x.cast(DType::F32),
        Noise::Seeded(seed) => return Ok(seeded_noise(seed, chunk, width, device)),
    };
    if x.dims() != [chunk, width] {
        return Err(ModelError::Shape {
            what: "noise".into(),
            expected: format!("{:?}", [chunk, width]),
            got: format!("{:?}", x.dims()),
        });
    }
    check_finite("noise", &x)?;
    Ok(x)
}

impl PiModel {
    /// Seeded N(0, I) noise `[chunk, max_action_dim]`, f32.
    pub fn seeded_noise(&self, seed: u64) -> Tensor<2> {
        let a = &self.config.arch;
        seeded_noise(seed, a.chunk_size, a.max_action_dim, &self.device)
    }

    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>> {
        let a = &self.config.arch;
        resolve_noise(noise, a.chunk_size, a.max_action_dim, &self.device)
    }

    /// The Euler loop over a prepared context: `steps` (default: the configured number) steps
    /// `x ← x + dt·v(x, t_k)` from the noise. `first_position` as in
    /// [`PiModel::denoise_step`].
    pub fn euler(
        &self,
        context: &Context,
        first_position: usize,
        state: Option<&Tensor<1>>,
        noise: Noise,
        steps: Option<usize>,
        trace: bool,
    ) -> Result<Sampled> {
        let steps = steps.unwrap_or(self.config.arch.num_inference_steps);
        if steps == 0 {
            return Err(ModelError::Config("at least one Euler step".into()));
        }
        if let Some(s) = state {
            check_finite("state", s)?;
        }
        let mut x = self.resolve_noise(noise)?;
        let (dt, times) = euler_times(steps);
        let mut trace_steps = Vec::new();
        for t in times {
            let v = self.denoise_step(&x, t, state, context, first_position)?;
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

    /// The reference computation (N = 1, L = 0): embed the frame, encode it as one segment,
    /// rotate its keys into a context, and run the Euler loop. Returns `[chunk,
    /// max_action_dim]` f32 actions (the policy keeps the first `action_dim` columns).
    pub fn sample_actions(
        &self,
        frame: &FrameInputs,
        state: Option<&Tensor<1>>,
        noise: Noise,
    ) -> Result<Tensor<2>> {
        Ok(self
            .sample_actions_traced(frame, state, noise, false)?
            .1
            .actions)
    }

    /// [`PiModel::sample_actions`] that also returns the prefix embeddings and, when `trace`,
    /// every step.
    pub fn sample_actions_traced(
        &self,
        frame: &FrameInputs,
        state: Option<&Tensor<1>>,
        noise: Noise,
        trace: bool,
    ) -> Result<(Embedded, Sampled)> {
        let prefix = self.embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )?;
        let positions = positions_after(0, &prefix.valid);
        let seg = self.encode_segment(prefix.embs.clone(), &prefix.valid, &positions, None)?;
        let context = self.rotate_segment(&seg)?;
        let first = count_valid(&prefix.valid);
        let sampled = self.euler(&context, first, state, noise, None, trace)?;
        Ok((prefix, sampled))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_times_are_exact_and_not_accumulated() {
        let (dt, t) = euler_times(10);
        assert_eq!(dt, -0.1f32);
        let expect = [1.0f32, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1];
        assert_eq!(t, expect);
        // The f32 step inside the f64 product is one ulp off at k = 7.
        assert_ne!((1.0 + 7.0 * f64::from(dt)) as f32, 0.3f32);
        // Accumulating in f32 drifts away from these values.
        let mut acc = 1.0f32;
        let mut drift = false;
        for e in expect {
            drift |= acc != e;
            acc += dt;
        }
        assert!(drift, "accumulation should differ somewhere");
    }
}
