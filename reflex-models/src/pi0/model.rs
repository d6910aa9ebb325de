//! The PI0 / PI0.5 module tree (mirroring the checkpoint tree) and its loading.

use std::path::Path;

use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::DType;
use reflex_cache::RopeTable;

use super::head::PiHead;
use super::infer::reconcile;
use super::paths::{EXPERT, EXPERT_LM_HEAD, LANGUAGE, LM_HEAD, PROJECTOR, VISION, join};
use crate::config::{ConfigOverride, LeRobotPiConfig, PiConfig, PiVariant};
use crate::error::Result;
use crate::loader::convert::{burn_dtype, check_dtype, is_float_target};
use crate::loader::{LoadSession, RandomWeights, TensorSource};
use crate::nn::decoder::{Decoder, NormStatistics};
use crate::nn::siglip::SiglipVisionTransformer;

/// PaliGemma (`…paligemma.model`): the vision tower, the projector and the language model.
#[derive(Module, Debug)]
pub struct PaliGemma {
    /// SigLIP.
    pub vision_tower: SiglipVisionTransformer,
    /// `multi_modal_projector.linear`, vision width → VLM width, with bias.
    pub multi_modal_projector: Linear,
    /// Gemma, with `embed_tokens`.
    pub language_model: Decoder,
}

/// `paligemma_with_expert`: the VLM and the action expert, layer-aligned.
#[derive(Module, Debug)]
pub struct PaliGemmaWithExpert {
    /// The VLM.
    pub paligemma: PaliGemma,
    /// The action expert (`gemma_expert.model`; no embedding).
    pub gemma_expert: Decoder,
}

/// Options for loading.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Compute dtype to convert every tensor to (e.g. run a bf16 checkpoint in f32). `None`:
    /// the stored dtype of the VLM's first attention output projection (DESIGN.md §5), falling
    /// back to f32 when the device cannot compute in it.
    pub dtype: Option<DType>,
}

/// A loaded model and what the loader has to say about it.
#[derive(Debug)]
pub struct LoadedPi {
    /// The model.
    pub model: PiModel,
    /// Where the tensors overruled the config.
    pub overrides: Vec<ConfigOverride>,
    /// Other decisions the loader made (tied embeddings, ignored tensors, dtype fallbacks).
    pub notes: Vec<String>,
}

/// PI0 or PI0.5, batch size 1 (one robot stream).
///
/// The struct tree mirrors the canonical checkpoint tree: `paligemma_with_expert.…` and the
/// head's root-level projections. See the crate docs for the API.
#[derive(Debug)]
pub struct PiModel {
    /// VLM + expert.
    pub paligemma_with_expert: PaliGemmaWithExpert,
    /// The flow-matching head.
    pub head: PiHead,
    pub(crate) config: PiConfig,
    pub(crate) rope: RopeTable,
    pub(crate) dtype: DType,
    pub(crate) device: Device,
}

impl PiModel {
    /// Loads a LeRobot checkpoint directory (`config.json` + `model.safetensors`).
    pub fn load_dir(dir: &Path, device: &Device, options: &LoadOptions) -> Result<LoadedPi> {
        let config = LeRobotPiConfig::from_file(&dir.join("config.json"))?;
        Self::load(&config, &dir.join("model.safetensors"), device, options)
    }

    /// Loads `weights` with a LeRobot config (its `arch` section, else its variant names; the
    /// tensors overrule both where they disagree).
    pub fn load(
        config: &LeRobotPiConfig,
        weights: &Path,
        device: &Device,
        options: &LoadOptions,
    ) -> Result<LoadedPi> {
        Self::load_with_config(PiConfig::from_lerobot(config)?, weights, device, options)
    }

    /// Loads `weights` starting from a resolved configuration (e.g. a preset).
    pub fn load_with_config(
        config: PiConfig,
        weights: &Path,
        device: &Device,
        options: &LoadOptions,
    ) -> Result<LoadedPi> {
        let source = TensorSource::open(weights)?;
        let (config, overrides) = reconcile(config, &source)?;
        let mut notes = Vec::new();
        let dtype = Self::choose_dtype(&source, device, options, &mut notes)?;
        let session = LoadSession::new(&source, device, dtype);
        let model = Self::build(&session, config, device, &mut notes)?;
        session.finish()?;
        Ok(LoadedPi {
            model,
            overrides,
            notes,
        })
    }

    /// `config`'s architecture with seeded random weights in `dtype` (no checkpoint): e.g.
    /// [`PiConfig::pi0`] at full size for benchmarks. The same `weights` give the same model
    /// on every device.
    ///
    /// # Errors
    /// An inconsistent config; a dtype the device cannot compute in.
    pub fn random(
        config: PiConfig,
        weights: RandomWeights,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        config.validate()?;
        check_dtype(device, dtype)?;
        let session = LoadSession::random(weights, device, dtype);
        let model = Self::build(&session, config, device, &mut Vec::new())?;
        session.finish()?;
        Ok(model)
    }

    fn choose_dtype(
        source: &TensorSource,
        device: &Device,
        options: &LoadOptions,
        notes: &mut Vec<String>,
    ) -> Result<DType> {
        if let Some(d) = options.dtype {
            check_dtype(device, d)?;
            return Ok(d);
        }
        let probe = join(LANGUAGE, "layers.0.self_attn.o_proj.weight");
        let stored = source
            .dtype(&probe)
            .and_then(burn_dtype)
            .unwrap_or(DType::F32);
        let wanted = if stored == DType::F64 {
            DType::F32
        } else {
            stored
        };
        if is_float_target(wanted) && device.supports_dtype(wanted) {
            Ok(wanted)
        } else {
            notes.push(format!(
                "weights are {wanted:?}, which this device cannot compute in: using F32"
            ));
            Ok(DType::F32)
        }
    }

    fn build(
        session: &LoadSession,
        config: PiConfig,
        device: &Device,
        notes: &mut Vec<String>,
    ) -> Result<Self> {
        let root = session.root();
        let a = &config.arch;
        let vlm = a.vlm_gemma.layer_config()?;
        let expert = a.expert_gemma.layer_config()?;
        let vocab = a.vlm_gemma.vocab_size.unwrap_or(0);

        // The token embedding: `embed_tokens`, or its tied twin `lm_head` when an export dropped
        // it (openpi's save_model keeps `lm_head`). The lm_heads themselves are never used for
        // actions: they are accepted and ignored, without an equality check.
        let lm = root.pp(LANGUAGE);
        let lm_head = root.pp(LM_HEAD);
        let embed = if lm.contains("embed_tokens.weight") || !lm_head.contains("weight") {
            lm.embedding("embed_tokens", vocab, a.vlm_gemma.width)
        } else {
            notes.push("embed_tokens absent: using the tied paligemma.lm_head.weight".into());
            burn::nn::Embedding {
                weight: lm_head.param("weight", [vocab, a.vlm_gemma.width]),
            }
        };
        if lm.contains("embed_tokens.weight") && lm_head.contains("weight") {
            notes.push(
                "paligemma.lm_head.weight ignored (tied to embed_tokens; unused for actions)"
                    .into(),
            );
            lm_head.ignore("weight");
        }
        let expert_lm_head = root.pp(EXPERT_LM_HEAD);
        if expert_lm_head.contains("weight") {
            notes.push("gemma_expert.lm_head.weight ignored (unused for actions)".into());
            expert_lm_head.ignore("weight");
        }
        root.pp(EXPERT).ignore("embed_tokens.weight");

        let paligemma = PaliGemma {
            vision_tower: SiglipVisionTransformer::load(
                &root.pp(VISION),
                &a.siglip.vision_config()?,
            ),
            multi_modal_projector: root.pp(PROJECTOR).linear(
                "linear",
                a.siglip.hidden_size,
                a.vlm_gemma.width,
                true,
            ),
            language_model: Decoder::load(&lm, &vlm, a.vlm_gemma.depth, Some(embed)),
        };
        let gemma_expert = Decoder::load(&root.pp(EXPERT), &expert, a.expert_gemma.depth, None);
        let we = a.expert_gemma.width;
        let head = match config.variant {
            PiVariant::Pi0 => PiHead::load_pi0(&root, we, a.max_state_dim, a.max_action_dim),
            PiVariant::Pi05 => PiHead::load_pi05(&root, we, a.max_action_dim),
        };
        let dtype = match paligemma.language_model.layers.first() {
            Some(l) => reflex_norm::compute_dtype_of(&l.self_attn.o_proj)?,
            None => session.dtype(),
        };
        let rope = RopeTable::new(
            a.vlm_gemma.head_dim,
            a.vlm_gemma.rope_theta as f32,
            config.max_positions,
        );
        Ok(Self {
            paligemma_with_expert: PaliGemmaWithExpert {
                paligemma,
                gemma_expert,
            },
            head,
            config,
            rope,
            dtype,
            device: device.clone(),
        })
    }

    /// The resolved configuration.
    pub fn config(&self) -> &PiConfig {
        &self.config
    }

    /// PI0 or PI0.5.
    pub fn variant(&self) -> PiVariant {
        self.config.variant
    }

    /// The compute dtype (read off the loaded attention output projection).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The RoPE table every rotation uses (shared with the cache merge for bitwise agreement).
    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// Number of VLM (= expert) layers.
    pub fn num_layers(&self) -> usize {
        self.config.arch.vlm_gemma.depth
    }

    /// Sets where every decoder norm of the VLM (Gemma) and of the action expert computes its
    /// statistics: both norms of every layer and each stack's final norm. The default, and the
    /// reference, is [`NormStatistics::F32`]; [`NormStatistics::ActivationDtype`] (every op of
    /// the norm in the compute dtype) is for the BF16 stability study only and loses precision.
    /// Setting `F32` back restores bitwise the loaded model's outputs.
    pub fn set_norm_statistics(&mut self, statistics: NormStatistics) {
        let pg = &mut self.paligemma_with_expert;
        pg.paligemma.language_model.set_norm_statistics(statistics);
        pg.gemma_expert.set_norm_statistics(statistics);
    }

    /// Where the decoder norms compute their statistics: `Some` when every norm of the VLM and
    /// the expert agrees, `None` when they are mixed.
    pub fn norm_statistics(&self) -> Option<NormStatistics> {
        let pg = &self.paligemma_with_expert;
        let mut all = pg
            .paligemma
            .language_model
            .norms()
            .chain(pg.gemma_expert.norms())
            .map(|n| n.statistics());
        let first = all.next().unwrap_or_default();
        all.all(|s| s == first).then_some(first)
    }

    /// `(kv_heads, head_dim)` of every cached K/V.
    pub fn kv_shape(&self) -> (usize, usize) {
        let g = &self.config.arch.vlm_gemma;
        (g.num_kv_heads, g.head_dim)
    }
}
