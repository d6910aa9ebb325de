//! Configuration: LeRobot's `config.json` ([`LeRobotPiConfig`]), the real sizes ([`PiArch`],
//! [`PiConfig`] with the `pi0`/`pi05` full-size and tiny presets) and the notes the loader
//! returns when the tensors overrule the config ([`ConfigOverride`]). SmolVLA has its own
//! ([`SmolVlaConfig`] → [`SmolVlaArch`]; there the config is authoritative, see its module).
//!
//! Precedence when loading: the tensors' shapes win over everything for every size they
//! determine (widths, depths, MLP widths, vocabulary, patch and image size, padding widths, the
//! head split given the configured KV-head count or head dimension); the config's `arch` section
//! (a Reflex extension) wins over the variant names (`gemma_2b`, `gemma_300m`), which LeRobot
//! writes even for resized models. What the tensors cannot tell (epsilons, RoPE θ, chunk size,
//! steps, periods) comes from the config.

mod arch;
mod lerobot;
mod smolvla;
mod smolvla_arch;
mod smolvlm;

pub use arch::{GemmaArch, PALIGEMMA_VOCAB, PiArch, PiConfig, PiVariant, SiglipArch};
pub use lerobot::{LeRobotPiConfig, OpenpiConfig, PolicyFeature};
pub use smolvla::SmolVlaConfig;
pub use smolvla_arch::{
    ExpertLayerKind, ImageSpecialTokens, LlamaArch, SMOLVLA_ROPE_THETA, SmolVlaArch,
    lerobot_expert_mlp_dim,
};
pub use smolvlm::{LlamaTextConfig, SMOLVLM2_500M, SmolVlmConfig, SmolVlmVisionConfig};

/// One place where the checkpoint's tensors overruled the config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigOverride {
    /// Dotted field name, e.g. `vlm_gemma.width`.
    pub field: String,
    /// What the config said.
    pub config: String,
    /// What the tensors say (the value used).
    pub tensors: String,
}

impl std::fmt::Display for ConfigOverride {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: config says {}, tensors say {} (using the tensors)",
            self.field, self.config, self.tensors
        )
    }
}
