//! The flow-matching heads on the action expert.
//!
//! - PI0: `state_proj` makes one state token; each action token is
//!   `action_time_mlp_out(silu(action_time_mlp_in([action_in_proj(x_t) ; time_emb])))` (action
//!   first, then time, broadcast over the chunk).
//! - PI0.5: the action tokens are `action_in_proj(x_t)`; the time goes through
//!   `silu(time_mlp_out(silu(time_mlp_in(time_emb))))` into the condition of every adaptive norm.
//!
//! Both end in `action_out_proj` on the last `chunk` expert outputs.

use burn::nn::Linear;
use burn::prelude::*;
use reflex_kernels::linear;

use crate::loader::VarBuilder;
use crate::nn::activation::silu;

/// PI0's projections (root keys `state_proj`, `action_in_proj`, `action_out_proj`,
/// `action_time_mlp_in`, `action_time_mlp_out`).
#[derive(Module, Debug)]
pub struct Pi0Head {
    /// `max_state_dim → width`.
    pub state_proj: Linear,
    /// `max_action_dim → width`.
    pub action_in_proj: Linear,
    /// `width → max_action_dim`.
    pub action_out_proj: Linear,
    /// `2·width → width`.
    pub action_time_mlp_in: Linear,
    /// `width → width`.
    pub action_time_mlp_out: Linear,
}

/// PI0.5's projections (root keys `action_in_proj`, `action_out_proj`, `time_mlp_in`,
/// `time_mlp_out`).
#[derive(Module, Debug)]
pub struct Pi05Head {
    /// `max_action_dim → width`.
    pub action_in_proj: Linear,
    /// `width → max_action_dim`.
    pub action_out_proj: Linear,
    /// `width → width`.
    pub time_mlp_in: Linear,
    /// `width → width`.
    pub time_mlp_out: Linear,
}

/// The head of either variant.
#[derive(Module, Debug)]
pub enum PiHead {
    /// PI0.
    Pi0(Pi0Head),
    /// PI0.5.
    Pi05(Pi05Head),
}

/// The expert's input for one denoising step.
#[derive(Debug, Clone)]
pub struct Suffix {
    /// `[S, width]`: PI0 `1 + chunk` (state, then actions), PI0.5 `chunk`.
    pub embs: Tensor<2>,
    /// PI0.5's adaptive-norm condition `[1, width]`.
    pub cond: Option<Tensor<2>>,
}

impl PiHead {
    /// Loads PI0's head at the root.
    pub fn load_pi0(vb: &VarBuilder, width: usize, state_dim: usize, action_dim: usize) -> Self {
        Self::Pi0(Pi0Head {
            state_proj: vb.linear("state_proj", state_dim, width, true),
            action_in_proj: vb.linear("action_in_proj", action_dim, width, true),
            action_out_proj: vb.linear("action_out_proj", width, action_dim, true),
            action_time_mlp_in: vb.linear("action_time_mlp_in", 2 * width, width, true),
            action_time_mlp_out: vb.linear("action_time_mlp_out", width, width, true),
        })
    }

    /// Loads PI0.5's head at the root.
    pub fn load_pi05(vb: &VarBuilder, width: usize, action_dim: usize) -> Self {
        Self::Pi05(Pi05Head {
            action_in_proj: vb.linear("action_in_proj", action_dim, width, true),
            action_out_proj: vb.linear("action_out_proj", width, action_dim, true),
            time_mlp_in: vb.linear("time_mlp_in", width, width, true),
            time_mlp_out: vb.linear("time_mlp_out", width, width, true),
        })
    }

    /// The suffix embeddings and condition.
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`, `time_emb`: `[1, width]`, `state`: `[1, max_state_dim]`
    ///   (PI0 only), all in the compute dtype
    pub fn embed_suffix(
        &self,
        x_t: Tensor<2>,
        time_emb: Tensor<2>,
        state: Option<Tensor<2>>,
    ) -> Suffix {
        Suffix {
            embs: self.embed_tokens(x_t, time_emb.clone(), state),
            cond: self.condition(time_emb),
        }
    }

    /// The suffix embeddings alone ([`PiHead::embed_suffix`] without the condition): PI0 mixes
    /// the time into the action tokens, PI0.5 projects the actions only.
    ///
    /// # Shapes
    /// - as [`PiHead::embed_suffix`] → `[S, width]`
    pub fn embed_tokens(
        &self,
        x_t: Tensor<2>,
        time_emb: Tensor<2>,
        state: Option<Tensor<2>>,
    ) -> Tensor<2> {
        match self {
            Self::Pi0(h) => {
                let actions = linear(&h.action_in_proj, x_t);
                let [n, w] = actions.dims();
                let time = time_emb.expand([n, w]);
                let mixed = linear(&h.action_time_mlp_in, Tensor::cat(vec![actions, time], 1));
                let actions = linear(&h.action_time_mlp_out, silu(mixed));
                match state {
                    Some(s) => Tensor::cat(vec![linear(&h.state_proj, s), actions], 0),
                    None => actions,
                }
            }
            Self::Pi05(h) => linear(&h.action_in_proj, x_t),
        }
    }

    /// PI0.5's adaptive-norm condition `silu(time_mlp(time_emb))` (`[1, width]`); PI0 has none.
    pub fn condition(&self, time_emb: Tensor<2>) -> Option<Tensor<2>> {
        match self {
            Self::Pi0(_) => None,
            Self::Pi05(h) => Some(silu(linear(
                &h.time_mlp_out,
                silu(linear(&h.time_mlp_in, time_emb)),
            ))),
        }
    }

    /// `action_out_proj` of the last `chunk` expert outputs.
    ///
    /// # Shapes
    /// - `h`: `[chunk, width]` → `[chunk, max_action_dim]`
    pub fn velocity(&self, h: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Pi0(p) => linear(&p.action_out_proj, h),
            Self::Pi05(p) => linear(&p.action_out_proj, h),
        }
    }
}
