//! LeRobot's PI0 / PI0.5 `config.json`, as `save_pretrained` writes it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::arch::PiArch;
use crate::error::{ModelError, Result};

/// One entry of `input_features` / `output_features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyFeature {
    /// `VISUAL`, `STATE`, `ACTION`, …
    #[serde(rename = "type")]
    pub kind: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
}

fn d_chunk() -> usize {
    50
}
fn d_dim() -> usize {
    32
}
fn d_steps() -> usize {
    10
}
fn d_min_period() -> f64 {
    4e-3
}
fn d_max_period() -> f64 {
    4.0
}
fn d_resolution() -> [usize; 2] {
    [224, 224]
}
fn d_vlm() -> String {
    "gemma_2b".into()
}
fn d_expert() -> String {
    "gemma_300m".into()
}
fn d_dtype() -> String {
    "float32".into()
}

/// LeRobot 0.6.1's `PI0Config` / `PI05Config` as serialised to `config.json`.
///
/// The fields the model needs are typed; everything else (training, optimiser and
/// normalisation settings) is kept verbatim in [`LeRobotPiConfig::other`], so a config read and
/// written back loses nothing. [`LeRobotPiConfig::arch`] is Reflex's extension: the real
/// architecture sizes (LeRobot only knows variant names, and writes `gemma_2b` even for resized
/// models); absent in LeRobot's files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeRobotPiConfig {
    /// `"pi0"` or `"pi05"`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Cameras and state (`observation.images.*`, `observation.state`), in file order (the
    /// camera order is the order of the model's image tokens).
    #[serde(default, with = "ordered_map")]
    pub input_features: Vec<(String, PolicyFeature)>,
    /// `action`.
    #[serde(default, with = "ordered_map")]
    pub output_features: Vec<(String, PolicyFeature)>,
    /// VLM size name (`gemma_2b`).
    #[serde(default = "d_vlm")]
    pub paligemma_variant: String,
    /// Expert size name (`gemma_300m`).
    #[serde(default = "d_expert")]
    pub action_expert_variant: String,
    /// Storage dtype LeRobot builds the model in (informational: the compute dtype is probed from
    /// the weights).
    #[serde(default = "d_dtype")]
    pub dtype: String,
    /// Action horizon H.
    #[serde(default = "d_chunk")]
    pub chunk_size: usize,
    /// Actions executed per chunk.
    #[serde(default = "d_chunk")]
    pub n_action_steps: usize,
    /// State padding width.
    #[serde(default = "d_dim")]
    pub max_state_dim: usize,
    /// Action padding width.
    #[serde(default = "d_dim")]
    pub max_action_dim: usize,
    /// Euler steps.
    #[serde(default = "d_steps")]
    pub num_inference_steps: usize,
    /// Shortest period of the timestep embedding.
    #[serde(default = "d_min_period")]
    pub min_period: f64,
    /// Longest period of the timestep embedding.
    #[serde(default = "d_max_period")]
    pub max_period: f64,
    /// Model input resolution `[H, W]`.
    #[serde(default = "d_resolution")]
    pub image_resolution: [usize; 2],
    /// Extra all-`-1` cameras LeRobot appends.
    #[serde(default)]
    pub empty_cameras: usize,
    /// Prompt length the processor pads to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer_max_length: Option<usize>,
    /// Reflex extension: explicit architecture sizes (same layout as the fixtures'
    /// `case.json → arch`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arch: Option<PiArch>,
    /// Every other field, verbatim.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

impl LeRobotPiConfig {
    /// Reads `config.json`: LeRobot's, or the five fields openpi's PyTorch export writes
    /// ([`OpenpiConfig`]).
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let json = |source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        };
        if OpenpiConfig::is_openpi(&text) {
            let o: OpenpiConfig = serde_json::from_str(&text).map_err(json)?;
            return Ok(o.into_lerobot());
        }
        serde_json::from_str(&text).map_err(json)
    }

    /// Writes `config.json` (pretty-printed).
    pub fn to_file(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        std::fs::write(path, text).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Camera feature names in config order (`VISUAL` inputs).
    pub fn camera_keys(&self) -> Vec<String> {
        self.input_features
            .iter()
            .filter(|(_, f)| f.kind == "VISUAL")
            .map(|(k, _)| k.clone())
            .collect()
    }
}

/// The `config.json` of openpi's `convert_jax_model_to_pytorch.py`: no `type`, no features;
/// `action_dim` is the model's (padded) action width, `action_horizon` the chunk. PI0 and
/// PI0.5 write the same fields: the loader tells them apart by their tensors (and says so).
#[derive(Debug, Clone, Deserialize)]
pub struct OpenpiConfig {
    /// The model's action width (openpi pads state and actions to it).
    pub action_dim: usize,
    /// Actions per chunk.
    pub action_horizon: usize,
    /// The VLM's Gemma variant.
    pub paligemma_variant: String,
    /// The expert's Gemma variant.
    pub action_expert_variant: String,
    /// `bfloat16` or `float32`.
    #[serde(default = "d_dtype")]
    pub precision: String,
    /// Not openpi's: the resolved sizes, for a model whose tensors leave them ambiguous (as in
    /// LeRobot configs).
    #[serde(default)]
    pub arch: Option<PiArch>,
    /// Every other field, verbatim.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

impl OpenpiConfig {
    /// True for a JSON object with openpi's `action_horizon` and no `type`.
    pub fn is_openpi(text: &str) -> bool {
        serde_json::from_str::<serde_json::Value>(text)
            .is_ok_and(|v| v.get("type").is_none() && v.get("action_horizon").is_some())
    }

    /// The same model as a LeRobot config: type `pi05` when an `arch` section gives the
    /// expert adaptive norms, else `pi0` (the tensors overrule the variant when loading).
    pub fn into_lerobot(self) -> LeRobotPiConfig {
        let d = self.action_dim;
        let pi05 = self
            .arch
            .as_ref()
            .is_some_and(|a| a.expert_gemma.use_adarms);
        LeRobotPiConfig {
            kind: if pi05 { "pi05" } else { "pi0" }.into(),
            input_features: Vec::new(),
            output_features: Vec::new(),
            paligemma_variant: self.paligemma_variant,
            action_expert_variant: self.action_expert_variant,
            dtype: self.precision,
            chunk_size: self.action_horizon,
            n_action_steps: self.action_horizon,
            max_state_dim: d,
            max_action_dim: d,
            num_inference_steps: d_steps(),
            min_period: d_min_period(),
            max_period: d_max_period(),
            image_resolution: d_resolution(),
            empty_cameras: 0,
            tokenizer_max_length: None,
            arch: self.arch,
            other: self.other,
        }
    }
}

/// A JSON object as an ordered list of entries (serde_json's own map sorts keys).
pub(super) mod ordered_map {
    use serde::de::{MapAccess, Visitor};
    use serde::ser::SerializeMap;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer, T: Serialize>(
        entries: &[(String, T)],
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(entries.len()))?;
        for (k, v) in entries {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
        d: D,
    ) -> Result<Vec<(String, T)>, D::Error> {
        struct V<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> Visitor<'de> for V<T> {
            type Value = Vec<(String, T)>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = a.next_entry::<String, T>()? {
                    out.push((k, v));
                }
                Ok(out)
            }
        }
        d.deserialize_map(V(std::marker::PhantomData))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openpi_export_config_reads_as_pi0_with_its_sizes() {
        let dir = crate::testing::temp_dir("openpi-config");
        let path = dir.join("config.json");
        std::fs::write(
            &path,
            r#"{"action_dim": 32, "action_horizon": 10, "paligemma_variant": "gemma_2b",
               "action_expert_variant": "gemma_300m", "precision": "bfloat16"}"#,
        )
        .unwrap();
        let c = LeRobotPiConfig::from_file(&path).unwrap();
        assert_eq!(c.kind, "pi0");
        assert_eq!((c.chunk_size, c.n_action_steps), (10, 10));
        assert_eq!((c.max_action_dim, c.max_state_dim), (32, 32));
        assert_eq!(c.dtype, "bfloat16");
        assert_eq!(c.paligemma_variant, "gemma_2b");
        // A LeRobot config is not mistaken for one, and openpi's needs its fields.
        assert!(!OpenpiConfig::is_openpi(
            r#"{"type": "pi0", "action_horizon": 5}"#
        ));
        std::fs::write(&path, r#"{"action_horizon": 10}"#).unwrap();
        assert!(matches!(
            LeRobotPiConfig::from_file(&path),
            Err(ModelError::Json { .. })
        ));
        let _ = std::fs::remove_dir_all(dir);
    }
}
