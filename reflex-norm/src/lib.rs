//! # reflex-norm
//!
//! Normalisation layers for flow-matching VLAs with f32 statistics whatever the activation
//! dtype: Gemma RMSNorm (`x / rms(x) · (1 + w)`), the paper's AdaRMSNorm and Pi0.5's adaptive
//! norm (scale, shift, gate), plus the sinusoidal timestep embedding and the dtype probe.
//!
//! | item | formula | precision |
//! |---|---|---|
//! | [`RmsNorm`] (Gemma, `unit_offset`) | `(norm(x)·(1 + w)).to(dtype)` | stats + gain in f32 |
//! | [`RmsNorm`] (Llama) | `w · norm(x).to(dtype)` | stats in f32, gain in dtype |
//! | [`AdaptiveRmsNorm`] (Pi0.5) | `norm(x)·(1 + scale) + shift`, gate out | dense in model dtype, rest f32 |
//! | [`AdaRmsNorm`] (paper) | `norm(x) ⊙ (1 + MLP(c))` | MLP in model dtype, rest f32 |
//! | [`rms_norm_activation_dtype`], [`fused_adaptive_norm_activation_dtype`] (**studies only**) | as [`RmsNorm`] / [`AdaptiveRmsNorm`] | every op in the activation dtype: loses precision |
//!
//! `norm(x) = x · 1/sqrt(mean(x²) + eps)` over the last axis, always in f32
//! ([`rms_normalize_f32`]). The orders of operations are the reference ones: transformers'
//! `GemmaRMSNorm` (gain applied in f32, one cast at the end), `LlamaRMSNorm` (cast first, gain in
//! the input dtype) and LeRobot 0.6.1's `PiGemmaRMSNorm` (dense in the model dtype, scale and
//! shift upcast, modulation in f32, output and gate cast to the input dtype).
//!
//! The one exception to f32 statistics is deliberate and opt-in: the `*_activation_dtype`
//! functions compute the statistics in the activation dtype (bf16 in a bf16 model) for the
//! stability study below ("statistics in bf16"), and nothing else in the workspace calls them
//! unless a study asks (`reflex_models::NormStatistics::ActivationDtype`).
//!
//! [`timestep_embedding`] is the models' sinusoidal embedding (periods 4e-3..4, `[sin ; cos]`,
//! angle in f64); it is bitwise equal to the LeRobot fixtures' `out.time_emb_t0` for PI0, PI0.5
//! and SmolVLA. [`compute_dtype_of`] reads the compute dtype off a loaded weight (the attention
//! output projection), never off a config string.
//!
//! # bf16 statistics: what f32 buys
//!
//! bf16 has f32's 8-bit exponent, so f32 statistics do not widen the range much: a row's sum of
//! squares overflows bf16 only in (3.396e38, 3.403e38), and squares underflow bf16 only below
//! ~4.6e-41, which matters only with an eps below that. The tests pin both windows
//! (`tests/bf16_statistics.rs`). What f32 statistics mainly buy is precision: with bf16
//! statistics the mean, the reciprocal square root and the gain are each rounded to 8 bits.
//! Note that burn-flex's bf16 reductions accumulate in f32 and round only the result, as PyTorch's
//! do, so even a "bf16" mean does not lose the sum to swamping.
//!
//! # BF16 long-horizon stability study
//!
//! The paper claims that in BF16 a plain norm collapses after 120–220 streaming steps, an
//! f32-norm-only variant lasts 700–1200 and AdaRMSNorm more than 2000 with no NaN/Inf. The
//! example `examples/stability.rs` checks this on a standalone stand-in for the action expert
//! (bf16 stack of norm + GeGLU MLP blocks, no attention; the rerun on the real expert is in the
//! next section): fresh N(0, I) noise at t = 1 every chunk, 10 Euler flow steps, the next chunk
//! conditioned on this chunk's last action (clamped to ±2, the only state carried across chunks),
//! residual stream at RMS ≈ 90 with two outlier channels at ±600 (max |h| ≈ 750).
//!
//! *Collapse* is defined as a chunk whose actions contain NaN/Inf or whose relative error
//! `max|a − a_f32| / max|a_f32|` exceeds 0.25, where `a_f32` is the same variant run in f32 on
//! the same noise and state. "Max stable chunks" counts chunks before the first such chunk.
//!
//! Result, dev box (2-core x86_64 CPU, shared with other builds, so timings are inflated and
//! noisy), burn-flex bf16, `cargo run -p reflex-norm --example stability -- --shadow-every 1`
//! (2,000 chunks = 20,000 denoising steps per variant; 781 s wall):
//!
//! | variant | max stable chunks | NaN/Inf events | rel. err median / p99 / max | norm call (µs) | added vs bf16-stats (µs) | ms per chunk |
//! |---|---|---|---|---|---|---|
//! | bf16-stats (plain norm, all bf16) | 2000 of 2000 (no collapse observed) | 0 | 2.67e-3 / 3.56e-3 / 4.33e-3 | 181.7 | — | 100.0 |
//! | f32-norm ([`RmsNorm`]) | 2000 of 2000 (no collapse observed) | 0 | 2.27e-3 / 3.16e-3 / 3.52e-3 | 54.4 | −127.2 | 79.2 |
//! | adarms ([`AdaRmsNorm`]) | 2000 of 2000 (no collapse observed) | 0 | 2.19e-3 / 3.18e-3 / 3.62e-3 | 70.7 | −110.9 | 87.8 |
//!
//! Stress run: `--act-scale 300 --outlier 30000 --layers 8 --shadow-every 10` (residual RMS ≈
//! 3,800, max |h| ≈ 30,800 — Gemma-scale massive activations; 1,038 s wall):
//!
//! | variant | max stable chunks | NaN/Inf events | rel. err median / p99 / max | norm call (µs) | added vs bf16-stats (µs) | ms per chunk |
//! |---|---|---|---|---|---|---|
//! | bf16-stats | 2000 of 2000 (no collapse observed) | 0 | 2.93e-3 / 4.26e-3 / 4.44e-3 | 170.9 | — | 167.7 |
//! | f32-norm | 2000 of 2000 (no collapse observed) | 0 | 2.52e-3 / 3.96e-3 / 4.26e-3 | 53.8 | −117.1 | 196.9 |
//! | adarms | 2000 of 2000 (no collapse observed) | 0 | 1.94e-3 / 2.59e-3 / 2.74e-3 | 86.2 | −84.7 | 133.4 |
//!
//! Long run of the variant the claim says fails first, `--variants bf16-stats --chunks 10000
//! --shadow-every 50` (100,000 denoising steps, 817 s wall): 10,000 of 10,000 chunks stable, 0
//! NaN/Inf (every chunk checked), rel. err median / p99 / max 2.66e-3 / 3.93e-3 / 4.04e-3 over the
//! 200 sampled chunks.
//!
//! (The timing columns swing with the other builds sharing the two cores — the same bf16-stats
//! norm call measured 96 µs in the long run and 182 µs in the first; compare variants only within
//! one run, where the norm calls are timed interleaved.)
//!
//! **No collapse observed** in any variant: the paper's collapse of a plain bf16 norm after
//! 120–220 steps is not reproduced by this stack. The bf16 error per chunk stays flat at the
//! bf16 rounding level (~2^-8) from the first chunk to the last; f32 statistics shave ~15% off
//! it. In this setting nothing can accumulate: each chunk restarts from fresh noise and the only
//! channel between chunks is the clamped state, so a per-chunk error of 3e-3 stays 3e-3. A
//! collapse, if real, needs a mechanism this stand-in lacks (attention over cached bf16 K/V,
//! the real expert's weights and activation statistics, or state that is not bounded); the
//! rerun on the real expert follows.
//!
//! ## Rerun on the real expert (`reflex-models/examples/stability_expert.rs`)
//!
//! The tiny LeRobot 0.6.1 PI0.5 and PI0 fixture checkpoints
//! (`tests/fixtures/lerobot-0.6.1/{pi05,pi0}/checkpoint`: the real PaliGemma + Gemma-expert
//! architecture at toy size: 2 layers, VLM width 64, expert width 48, chunk 10, 10 Euler steps),
//! loaded in bf16 (`LoadOptions { dtype: Some(BF16) }`, burn-flex). `PiModel::load_dir` refuses
//! the tiny `config.json` alone (it cannot determine SigLIP's head split at width 32), so the
//! example adds the case's `arch` section and calls `PiModel::load`, as the models' fixture
//! tests do. The checkpoints are streamed through `reflex-models`' `StreamingPolicy` (Reflex
//! strategy: ring window of N = 2 frames, each a fresh synthetic frame of 2 cameras and 16
//! prompt tokens encoded once, merged with RoPE at its window position, 10 expert steps per
//! chunk attending the merged bf16 K/V), with fresh N(0, I) noise (`Noise::Seeded`) at t = 1
//! every chunk. PI0's state for the next chunk is this chunk's last bf16 action (clamped to ±2).
//! Every K chunks the same checkpoint loaded in f32 runs the same chunk on the same window
//! (same frames, same `seq_id`s, same state and noise); NaN/Inf is checked on every chunk. Same
//! collapse definition as above (NaN/Inf, or rel. err `max|a − a_f32| / max|a_f32|` > 0.25).
//!
//! The decoder norms' statistics are a per-model option of `reflex-models`:
//! `PiModel::set_norm_statistics(NormStatistics)` sets them on every decoder norm of the VLM and
//! the expert (both norms of every layer and each stack's final norm). `NormStatistics::F32` is
//! the default and the reference (this crate's f32 statistics through `reflex_kernels::rms_norm`
//! / `fused_adaptive_norm`, bitwise unchanged: the parity and E2 tests run it);
//! `NormStatistics::ActivationDtype` (studies only) runs [`rms_norm_activation_dtype`] /
//! [`fused_adaptive_norm_activation_dtype`]: `mean(x²)`, the reciprocal square root and every
//! product in bf16, no f32 cast, the adaptive norm's `(1 + scale)`, `shift` in bf16 too (its
//! `dense` still in its f32 weights, the gate cast as on the f32 path). The stand-in's
//! bf16-stats variant uses the same definition. `--stats both` runs four variants on the real
//! expert:
//!
//! | run | issue 3's variant |
//! |---|---|
//! | PI0, bf16 stats | statistics in bf16 (plain norm) |
//! | PI0, f32 stats | f32 norm only (RMSNorm with f32 statistics) |
//! | PI0.5, f32 stats | adaptive norm: Pi0.5's timestep-conditioned scale / shift / gate, the real model's counterpart of AdaRMSNorm (not the paper's condition MLP, which no checkpoint has) |
//! | PI0.5, bf16 stats | the adaptive norm with bf16 statistics |
//!
//! The f32 reference is always the same checkpoint loaded in f32 with f32 statistics. "Added
//! latency" comes from a microbenchmark inside the example: one norm call in isolation on the
//! model's shapes (the expert's first input norm on its suffix rows, `[10 + 1 state token, 48]`
//! for PI0 and `[10, 48]` with a `[1, 48]` condition for PI0.5; the VLM's first input norm on
//! one frame, `[48, 64]`), bf16 activations, f32 against bf16 statistics, 9 interleaved rounds of
//! 2,000 calls (after a warm-up round), median round; each call reads one element back. A chunk
//! runs 50 expert norm calls (2 layers × 2 norms + the final norm, × 10 Euler steps) and 3 VLM
//! norm calls (one new frame; the last VLM layer stops after its K/V).
//!
//! Machine: 2-core AMD EPYC x86_64 VM (load ≈ 2: another engineer's builds shared the cores),
//! burn-flex (CPU), release profile, single-threaded example; built from this change applied to
//! `f5965fb` (the captured-loop commit `93c7996` landed beside it; its `capture_loop` is off by
//! default, and a 200-chunk rerun on top of it gives the same error levels).
//!
//! `cargo run --release -p reflex-models --example stability_expert -- --model both --stats
//! both --chunks 10000 --compare-every 1` (every chunk compared with the f32 model; 10,000
//! chunks = 100,000 denoising steps per run; 439 s wall for the four runs):
//!
//! | run (norm statistics) | chunks streamed | max stable chunks | NaN/Inf events | compared chunks over bound | rel. err median / p99 / max | bf16 ms per chunk | f32 ms per compared chunk |
//! |---|---|---|---|---|---|---|---|
//! | PI0, bf16 stats (plain norm) | 10000 | 10000 (no collapse observed) | 0 | 0 of 10000 | 7.74e-3 / 1.40e-2 / 2.18e-2 | 6.13 | 4.61 |
//! | PI0, f32 stats (f32 norm only) | 10000 | 10000 (no collapse observed) | 0 | 0 of 10000 | 6.68e-3 / 1.25e-2 / 1.92e-2 | 6.37 | 4.78 |
//! | PI0.5, f32 stats (adaptive norm) | 10000 | 10000 (no collapse observed) | 0 | 0 of 10000 | 2.88e-3 / 4.72e-3 / 7.23e-3 | 6.12 | 4.57 |
//! | PI0.5, bf16 stats (adaptive norm) | 10000 | 10000 (no collapse observed) | 0 | 0 of 10000 | 3.17e-3 / 5.32e-3 / 7.93e-3 | 6.14 | 4.58 |
//!
//! Norm call in isolation, µs per call (the microbenchmark before each run; the two rows of a
//! model are the two runs' measurements):
//!
//! | model | expert norm: f32 stats / bf16 stats | added by f32 stats | VLM norm: f32 stats / bf16 stats | added by f32 stats |
//! |---|---|---|---|---|
//! | PI0 (RMSNorm) | 6.92 / 7.01, 6.88 / 7.00 | −0.08, −0.12 | 11.54 / 14.33, 11.45 / 14.35 | −2.79, −2.90 |
//! | PI0.5 (adaptive) | 13.56 / 14.44, 13.59 / 14.44 | −0.88, −0.85 | 11.47 / 14.39, 11.40 / 14.36 | −2.91, −2.96 |
//!
//! Long run, `… -- --model both --stats both --chunks 30000 --compare-every 10` (300,000
//! denoising steps per run, every 10th chunk compared, NaN/Inf checked on every chunk; 925 s
//! wall for the four runs, load ≈ 3–3.8 from doc builds beside it, so its timings are inflated):
//!
//! | run (norm statistics) | chunks streamed | max stable chunks | NaN/Inf events | compared chunks over bound | rel. err median / p99 / max | bf16 ms per chunk | f32 ms per compared chunk |
//! |---|---|---|---|---|---|---|---|
//! | PI0, bf16 stats (plain norm) | 30000 | 30000 (no collapse observed) | 0 | 0 of 3000 | 7.80e-3 / 1.43e-2 / 1.92e-2 | 6.34 | 5.76 |
//! | PI0, f32 stats (f32 norm only) | 30000 | 30000 (no collapse observed) | 0 | 0 of 3000 | 6.70e-3 / 1.24e-2 / 1.89e-2 | 7.51 | 6.95 |
//! | PI0.5, f32 stats (adaptive norm) | 30000 | 30000 (no collapse observed) | 0 | 0 of 3000 | 2.87e-3 / 4.73e-3 / 7.16e-3 | 6.97 | 6.37 |
//! | PI0.5, bf16 stats (adaptive norm) | 30000 | 30000 (no collapse observed) | 0 | 0 of 3000 | 3.17e-3 / 5.44e-3 / 8.05e-3 | 7.04 | 6.49 |
//!
//! Its microbenchmarks: expert norm f32 / bf16 stats 6.95 / 7.07 and 6.95 / 7.56 µs (PI0),
//! 13.81 / 14.66 and 13.89 / 14.59 µs (PI0.5); VLM norm 11.52–13.23 / 14.34–16.25 µs.
//!
//! **No collapse observed** in any of the four variants: no NaN/Inf and no chunk over the 0.25
//! bound in 10,000 chunks compared one by one (nor in the long run's 30,000 chunks per variant,
//! every 10th compared), the worst chunk at 2.2e-2. The paper's claims are not reproduced here:
//! the plain (bf16-statistics) norm does not collapse after 120–220 steps and the f32-norm-only
//! variant does not fail after 700–1,200 (whether a step is a chunk or a denoising step); both
//! outlast the paper's AdaRMSNorm bar of 2,000, as the adaptive norm does (with either
//! statistics), so the study gives no ordering of the variants by stability. What bf16
//! statistics do cost is precision, and it stays flat: the error to the f32 model rises by about
//! 16% for PI0 (median 6.68e-3 → 7.74e-3, max 1.92e-2 → 2.18e-2) and 10% for PI0.5 (2.88e-3 →
//! 3.17e-3), with no drift: the 30,000-chunk medians (PI0 6.70e-3 / 7.80e-3, PI0.5 2.87e-3 /
//! 3.17e-3) are the 10,000-chunk ones within 1%. Caveats: the tiny fixture weights (2 layers,
//! widths 64 / 48), not a trained checkpoint (no trained Gemma activation statistics or massive
//! activations), a 2-frame window; the full-size checkpoints were not available here.
//!
//! Latency: on burn-flex (CPU) the f32-statistics norm is *faster* than the all-bf16 one, because
//! flex's bf16 element-wise ops are slower than one cast to f32 plus f32 ops; so the "added
//! latency" of f32 statistics is negative here: −0.1 µs (PI0 expert) to −0.9 µs (PI0.5 expert)
//! and −2.9 µs (VLM) per call; per chunk (50 expert + 3 VLM norm calls) ≈ −13 µs for PI0 and
//! ≈ −53 µs for PI0.5, under 1% of a ~6.1 ms chunk and below the per-chunk noise (the chunk
//! times of the four runs agree within 4%). (In the stand-in, AdaRMSNorm adds its condition
//! MLP, ~16 µs, on top of the f32 norm.) GPU numbers will differ and belong to the kernels'
//! benchmarks.
//!
//! ### Earlier runs: f32 statistics only
//!
//! Before the models had a bf16-statistics option, only the f32-statistics variants ran (dev
//! profile; load ≈ 3 on 2 cores, so ms per chunk inflated).
//! `cargo run -p reflex-models --example stability_expert -- --model both --chunks 2000
//! --compare-every 1` (every chunk compared; 94 s wall):
//!
//! | model (norm statistics) | max stable chunks | NaN/Inf events | compared chunks over bound | rel. err median / p99 / max | bf16 ms per chunk | f32 ms per compared chunk |
//! |---|---|---|---|---|---|---|
//! | PI0.5 (f32 stats, adaptive norms) | 2000 of 2000 (no collapse observed) | 0 | 0 of 2000 | 2.89e-3 / 4.80e-3 / 6.07e-3 | 13.78 | 9.47 |
//! | PI0 (f32 stats) | 2000 of 2000 (no collapse observed) | 0 | 0 of 2000 | 6.60e-3 / 1.23e-2 / 1.51e-2 | 13.46 | 9.08 |
//!
//! `… -- --model both --chunks 10000 --compare-every 10` (100,000 denoising steps per model;
//! 340 s wall):
//!
//! | model (norm statistics) | max stable chunks | NaN/Inf events | compared chunks over bound | rel. err median / p99 / max | bf16 ms per chunk | f32 ms per compared chunk |
//! |---|---|---|---|---|---|---|
//! | PI0.5 (f32 stats, adaptive norms) | 10000 of 10000 (no collapse observed) | 0 | 0 of 1000 | 2.88e-3 / 4.68e-3 / 5.91e-3 | 14.47 | 11.51 |
//! | PI0 (f32 stats) | 10000 of 10000 (no collapse observed) | 0 | 0 of 1000 | 6.77e-3 / 1.24e-2 / 1.89e-2 | 15.86 | 12.65 |
//!
//! Rerun of the first command at commit `9641bdd` (after the models' RoPE and gated MLP moved to
//! `reflex-kernels`): the same rel. err to the last digit, 13.46 / 13.11 ms per chunk.
//!
//! ("f32 ms per compared chunk" includes the f32 policy's encodes of that chunk's window
//! frames.) The bf16 error stayed at the bf16 rounding level and did not drift between the
//! first 2,000 chunks and 10,000, as in the four-variant runs above.

mod ada;
mod adaptive;
mod dtype;
mod error;
mod rms;
mod stats;
mod study;
#[cfg(test)]
mod test_util;
mod timestep;

pub use ada::{AdaRmsNorm, AdaRmsNormConfig};
pub use adaptive::{AdaptiveRmsNorm, AdaptiveRmsNormConfig};
pub use dtype::{compute_dtype, compute_dtype_of};
pub use error::NormError;
pub use rms::{RmsNorm, RmsNormConfig};
pub use stats::rms_normalize_f32;
pub use study::{
    adaptive_norm_activation_dtype, fused_adaptive_norm_activation_dtype,
    rms_norm_activation_dtype, rms_normalize_activation_dtype,
};
pub use timestep::{
    DEFAULT_MAX_PERIOD, DEFAULT_MIN_PERIOD, timestep_embedding, timestep_embedding_host,
};
