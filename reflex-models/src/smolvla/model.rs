//! The SmolVLA module tree (mirroring LeRobot's checkpoint tree) and its loading.

use std::path::Path;

use burn::prelude::*;
use burn::tensor::DType;
use reflex_cache::RopeTable;

use super::paths::{CONNECTOR, EXPERT, LM_HEAD, TEXT, VISION};
use super::vision::SmolVlmConnector;
use crate::config::{ExpertLayerKind, SmolVlaArch, SmolVlaConfig};
use crate::error::Result;
use crate::loader::convert::{burn_dtype, check_dtype, is_float_target};
use crate::loader::{LoadSession, RandomWeights, TensorSource, VarBuilder};
use crate::nn::decoder::{Decoder, DecoderLayer, DecoderNorm};
use crate::nn::siglip::SiglipVisionTransformer;
use crate::pi0::{LoadOptions, Pi0Head, PiHead};

/// SmolVLM (`vlm_with_expert.vlm.model`): vision encoder, connector, Llama text model.
#[derive(Module, Debug)]
pub struct SmolVlm {
    /// The SigLIP-style vision encoder (`vision_model`).
    pub vision_model: SiglipVisionTransformer,
    /// Pixel shuffle + projection (`connector.modality_projection.proj`).
    pub connector: SmolVlmConnector,
    /// The text model, truncated to `num_vlm_layers` layers, with `embed_tokens`.
    pub text_model: Decoder,
}

/// `vlm_with_expert`: the VLM and the action expert, layer-aligned.
#[derive(Module, Debug)]
pub struct SmolVlmWithExpert {
    /// The VLM.
    pub vlm: SmolVlm,
    /// The action expert (`lm_expert`; no embedding). Cross layers' `k_proj`/`v_proj` take the
    /// VLM's `kv_heads · head_dim`-wide K/V rows.
    pub lm_expert: Decoder,
}

/// A loaded SmolVLA and what the loader has to say about it.
#[derive(Debug)]
pub struct LoadedSmolVla {
    /// The model.
    pub model: SmolVlaModel,
    /// Loader decisions (ignored tensors, dtype fallbacks).
    pub notes: Vec<String>,
}

/// SmolVLA, batch size 1 (one robot stream). See the [module docs](super) for the API.
///
/// The struct tree mirrors the canonical checkpoint tree: `vlm_with_expert.…` and the root-level
/// projections, held in a [`Pi0Head`] (the same five key names as PI0; `state_proj` maps the
/// state to the VLM width here, since the state token is a VLM token).
#[derive(Debug)]
pub struct SmolVlaModel {
    /// VLM + expert.
    pub vlm_with_expert: SmolVlmWithExpert,
    /// `state_proj`, `action_in_proj`, `action_out_proj`, `action_time_mlp_{in,out}`.
    pub head: PiHead,
    pub(crate) config: SmolVlaConfig,
    pub(crate) arch: SmolVlaArch,
    pub(crate) rope: RopeTable,
    pub(crate) dtype: DType,
    pub(crate) device: Device,
}

impl SmolVlaModel {
    /// Loads a LeRobot checkpoint directory (`config.json` + `model.safetensors`).
    pub fn load_dir(dir: &Path, device: &Device, options: &LoadOptions) -> Result<LoadedSmolVla> {
        let config = SmolVlaConfig::from_file(&dir.join("config.json"))?;
        Self::load(config, &dir.join("model.safetensors"), device, options)
    }

    /// Loads `weights` with `config` (e.g. [`SmolVlaConfig::smolvla_base`] or a read
    /// `config.json`). The config is authoritative: every tensor must have the shape it implies.
    ///
    /// # Errors
    /// [`crate::ModelError::Mismatch`] listing every missing, unexpected, misshaped, non-finite or
    /// unconvertible tensor at once; config errors; I/O and corrupt-file errors.
    pub fn load(
        config: SmolVlaConfig,
        weights: &Path,
        device: &Device,
        options: &LoadOptions,
    ) -> Result<LoadedSmolVla> {
        let arch = config.arch()?;
        let source = TensorSource::open(weights)?;
        let mut notes = Vec::new();
        let dtype = choose_dtype(&source, device, options, &mut notes)?;
        let session = LoadSession::new(&source, device, dtype);
        let model = Self::build(&session, config, arch, device, &mut notes)?;
        session.finish()?;
        Ok(LoadedSmolVla { model, notes })
    }

    /// `config`'s architecture with seeded random weights in `dtype` (no checkpoint): e.g.
    /// [`SmolVlaConfig::smolvla_base`] at full size for benchmarks. The same `weights` give the
    /// same model on every device.
    ///
    /// # Errors
    /// An inconsistent config; a dtype the device cannot compute in.
    pub fn random(
        config: SmolVlaConfig,
        weights: RandomWeights,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let arch = config.arch()?;
        check_dtype(device, dtype)?;
        let session = LoadSession::random(weights, device, dtype);
        let model = Self::build(&session, config, arch, device, &mut Vec::new())?;
        session.finish()?;
        Ok(model)
    }

    fn build(
        session: &LoadSession,
        config: SmolVlaConfig,
        arch: SmolVlaArch,
        device: &Device,
        notes: &mut Vec<String>,
    ) -> Result<Self> {
        let root = session.root();
        let a = &arch;
        let text = root.pp(TEXT);
        let embed = text.embedding("embed_tokens", a.vocab_size, a.text.width);
        let lm_head = root.pp(LM_HEAD);
        if lm_head.contains("weight") {
            notes.push("vlm.lm_head.weight ignored (unused for actions)".into());
            lm_head.ignore("weight");
        }
        let vlm = SmolVlm {
            vision_model: SiglipVisionTransformer::load(&root.pp(VISION), &a.vision_config()?),
            connector: SmolVlmConnector {
                proj: root
                    .pp(CONNECTOR)
                    .linear("proj", a.connector_in(), a.text.width, false),
                scale_factor: a.scale_factor,
            },
            text_model: Decoder::load(&text, &a.text.layer_config(), a.text.depth, Some(embed)),
        };
        let lm_expert = load_expert(&root.pp(EXPERT), a);
        let (ws, wv, we) = (a.text.width, a.max_state_dim, a.expert.width);
        let head = PiHead::Pi0(Pi0Head {
            state_proj: root.linear("state_proj", wv, ws, true),
            action_in_proj: root.linear("action_in_proj", a.max_action_dim, we, true),
            action_out_proj: root.linear("action_out_proj", we, a.max_action_dim, true),
            action_time_mlp_in: root.linear("action_time_mlp_in", 2 * we, we, true),
            action_time_mlp_out: root.linear("action_time_mlp_out", we, we, true),
        });
        let dtype = match vlm.text_model.layers.first() {
            Some(l) => reflex_norm::compute_dtype_of(&l.self_attn.o_proj)?,
            None => session.dtype(),
        };
        let rope = RopeTable::new(a.text.head_dim, a.rope_theta as f32, a.max_positions);
        Ok(Self {
            vlm_with_expert: SmolVlmWithExpert { vlm, lm_expert },
            head,
            config,
            arch,
            rope,
            dtype,
            device: device.clone(),
        })
    }

    /// The configuration as given (LeRobot's fields).
    pub fn config(&self) -> &SmolVlaConfig {
        &self.config
    }

    /// The resolved sizes.
    pub fn arch(&self) -> &SmolVlaArch {
        &self.arch
    }

    /// The compute dtype (read off the loaded attention output projection).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The RoPE table every rotation uses (θ = 10000; shared with the cache merge).
    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// Number of VLM (= expert) layers.
    pub fn num_layers(&self) -> usize {
        self.arch.text.depth
    }

    /// `(kv_heads, head_dim)` of every cached K/V.
    pub fn kv_shape(&self) -> (usize, usize) {
        (self.arch.text.num_kv_heads, self.arch.text.head_dim)
    }

    /// Self / cross, per expert layer.
    pub fn layer_kinds(&self) -> &[ExpertLayerKind] {
        &self.arch.expert_layers
    }
}

/// The expert: self layers project k/v from the expert width, cross layers from the VLM's KV
/// width (LeRobot replaces their `k_proj`/`v_proj`).
fn load_expert(vb: &VarBuilder, a: &SmolVlaArch) -> Decoder {
    let c = a.expert.layer_config();
    let layers = a
        .expert_layers
        .iter()
        .enumerate()
        .map(|(l, kind)| {
            let kv_in = match kind {
                ExpertLayerKind::SelfAttn => a.expert.width,
                ExpertLayerKind::CrossAttn => a.text.kv_width(),
            };
            DecoderLayer::load_with_kv_input(&vb.pp("layers").pp(l), &c, kv_in)
        })
        .collect();
    let norm = DecoderNorm::load(
        &vb.pp("norm"),
        a.expert.width,
        a.expert.rms_norm_eps,
        false,
        None,
    );
    vb.ignore("embed_tokens.weight");
    Decoder {
        embed_tokens: None,
        layers,
        norm,
    }
}

/// The compute dtype: forced by `options`, else the stored dtype of the VLM's first attention
/// output projection (DESIGN.md §5), falling back to f32 where the device cannot compute in it.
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
    let stored = source
        .dtype(&format!("{TEXT}.layers.0.self_attn.o_proj.weight"))
        .and_then(burn_dtype)
        .map(|d| if d == DType::F64 { DType::F32 } else { d })
        .unwrap_or(DType::F32);
    if is_float_target(stored) && device.supports_dtype(stored) {
        Ok(stored)
    } else {
        notes.push(format!(
            "weights are {stored:?}, which this device cannot compute in: using F32"
        ));
        Ok(DType::F32)
    }
}
