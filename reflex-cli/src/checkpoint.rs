//! Checkpoint directories: which model a `config.json` describes, loading it (LeRobot, openpi
//! or Reflex layout, all `config.json` + `model.safetensors`), the presets shipped in the
//! binary, and the few facts every command needs (chunk, action and state sizes, cameras).

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::tensor::DType;
use reflex_models::pi0::FrameInputs;
use reflex_models::streaming::{ModelGeometry, StreamingModel};
use reflex_models::{LoadOptions, Noise, PiModel, SmolVlaModel};

use crate::error::{CliError, Result, load_error};
use crate::tensors::{host, state_tensor};

/// The model families Reflex runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// PI0 (PaliGemma + Gemma expert, state token).
    Pi0,
    /// PI0.5 (adaptive norms in the expert, state in the prompt).
    Pi05,
    /// SmolVLA (SmolVLM2 + interleaved Llama expert).
    SmolVla,
}

impl ModelKind {
    /// From LeRobot's `config.json → type`.
    pub fn from_type(t: &str) -> Option<Self> {
        match t {
            "pi0" => Some(ModelKind::Pi0),
            "pi05" => Some(ModelKind::Pi05),
            "smolvla" => Some(ModelKind::SmolVla),
            _ => None,
        }
    }

    /// LeRobot's `type` name.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Pi0 => "pi0",
            ModelKind::Pi05 => "pi05",
            ModelKind::SmolVla => "smolvla",
        }
    }

    /// Whether the model takes a robot state vector (PI0.5 puts it into its prompt instead).
    pub fn takes_state(self) -> bool {
        !matches!(self, ModelKind::Pi05)
    }
}

/// A checkpoint directory's two files.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    /// The directory.
    pub dir: PathBuf,
    /// `config.json`, parsed but untyped (every field is kept when rewriting it).
    pub config: serde_json::Value,
    /// The model family from `config.json → type`.
    pub kind: ModelKind,
}

impl CheckpointDir {
    /// Opens `dir`: it must hold `config.json` (LeRobot's with a known `type`, or openpi's
    /// export, whose model the tensors name) and `model.safetensors`.
    ///
    /// # Errors
    /// [`CliError::Checkpoint`] for a missing file, unparsable config or unknown model type.
    pub fn open(dir: &Path) -> Result<Self> {
        let bad = |reason: String| CliError::Checkpoint {
            path: dir.to_path_buf(),
            reason,
        };
        if !dir.is_dir() {
            return Err(bad("not a directory".into()));
        }
        let config_path = dir.join("config.json");
        let text = std::fs::read_to_string(&config_path)
            .map_err(|e| bad(format!("cannot read config.json: {e}")))?;
        let config: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| bad(format!("config.json is not valid JSON: {e}")))?;
        let weights = dir.join("model.safetensors");
        if !weights.is_file() {
            return Err(bad("model.safetensors is missing".into()));
        }
        let kind = if reflex_models::config::OpenpiConfig::is_openpi(&text) {
            // openpi's export names no model type: PI0.5 is the one with a time MLP.
            let source = reflex_models::loader::TensorSource::open(&weights)
                .map_err(|e| load_error(dir, e))?;
            if source.contains("time_mlp_in.weight") {
                ModelKind::Pi05
            } else {
                ModelKind::Pi0
            }
        } else {
            let t = config.get("type").and_then(|t| t.as_str()).ok_or_else(|| {
                bad("config.json has no \"type\" (pi0, pi05 or smolvla) and is not an openpi export".into())
            })?;
            ModelKind::from_type(t).ok_or_else(|| {
                bad(format!(
                    "model type {t:?} is not supported (pi0, pi05, smolvla)"
                ))
            })?
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            config,
            kind,
        })
    }

    /// `model.safetensors`.
    pub fn weights(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }

    /// Camera feature names in the config's order (the order of the model's image tokens).
    ///
    /// # Errors
    /// An unparsable config.
    pub fn camera_keys(&self) -> Result<Vec<String>> {
        let path = self.dir.join("config.json");
        let keys = match self.kind {
            ModelKind::Pi0 | ModelKind::Pi05 => {
                reflex_models::LeRobotPiConfig::from_file(&path).map(|c| c.camera_keys())
            }
            ModelKind::SmolVla => {
                reflex_models::config::SmolVlaConfig::from_file(&path).map(|c| c.camera_keys())
            }
        };
        keys.map_err(|e| load_error(&self.dir, e))
    }

    /// Reflex's own metadata block (`config.json → reflex`), when the directory was written by
    /// `reflex convert`.
    pub fn reflex_meta(&self) -> Option<&serde_json::Value> {
        self.config.get("reflex")
    }

    /// Loads the model on `device` (compute dtype from the weights unless `dtype` is given).
    ///
    /// # Errors
    /// [`CliError::Invalid`] listing every tensor problem, [`CliError::Load`] otherwise.
    pub fn load(&self, device: &Device, dtype: Option<DType>) -> Result<Loaded> {
        let options = LoadOptions { dtype };
        let err = |e| load_error(&self.dir, e);
        let (model, notes) = match self.kind {
            ModelKind::Pi0 | ModelKind::Pi05 => {
                let loaded = PiModel::load_dir(&self.dir, device, &options).map_err(err)?;
                let mut notes = loaded.notes;
                notes.extend(loaded.overrides.iter().map(ToString::to_string));
                (AnyModel::Pi(loaded.model), notes)
            }
            ModelKind::SmolVla => {
                let loaded = SmolVlaModel::load_dir(&self.dir, device, &options).map_err(err)?;
                (AnyModel::SmolVla(loaded.model), loaded.notes)
            }
        };
        let action_dim = feature_dim(&self.config, "output_features", "ACTION");
        let state_dim = feature_dim(&self.config, "input_features", "STATE");
        Ok(Loaded {
            model,
            notes,
            action_dim: action_dim.unwrap_or(0),
            state_dim,
        })
    }
}

/// The first dimension of the first `kind` feature in `config[section]`.
fn feature_dim(config: &serde_json::Value, section: &str, kind: &str) -> Option<usize> {
    config
        .get(section)?
        .as_object()?
        .values()
        .find(|f| f.get("type").and_then(|t| t.as_str()) == Some(kind))?
        .get("shape")?
        .as_array()?
        .first()?
        .as_u64()
        .map(|v| v as usize)
}

/// A loaded PI0 / PI0.5 or SmolVLA model.
// One per command, moved into an `Arc` by the streaming commands: the size difference does not
// matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum AnyModel {
    /// PI0 or PI0.5.
    Pi(PiModel),
    /// SmolVLA.
    SmolVla(SmolVlaModel),
}

/// A loaded model with what the CLI needs to feed it.
#[derive(Debug)]
pub struct Loaded {
    /// The model.
    pub model: AnyModel,
    /// What the loader had to say (ignored tensors, tensors overruling the config).
    pub notes: Vec<String>,
    /// Action dimension the policy keeps (`output_features → action`); 0 = every column.
    pub action_dim: usize,
    /// The robot state's length (`input_features → observation.state`), if declared.
    pub state_dim: Option<usize>,
}

impl Loaded {
    /// Columns of each action kept from the model's padded output.
    pub fn kept_action_dim(&self) -> usize {
        let max = self.model.geometry().max_action_dim;
        if self.action_dim == 0 || self.action_dim > max {
            max
        } else {
            self.action_dim
        }
    }

    /// Length of the state vector the CLI feeds (0 for PI0.5).
    pub fn fed_state_dim(&self) -> usize {
        if !self.model.kind().takes_state() {
            return 0;
        }
        let max = self.model.geometry().max_state_dim;
        self.state_dim.unwrap_or(max).min(max)
    }
}

impl AnyModel {
    /// The family.
    pub fn kind(&self) -> ModelKind {
        match self {
            AnyModel::Pi(m) => match m.variant() {
                reflex_models::PiVariant::Pi0 => ModelKind::Pi0,
                reflex_models::PiVariant::Pi05 => ModelKind::Pi05,
            },
            AnyModel::SmolVla(_) => ModelKind::SmolVla,
        }
    }

    /// Its sizes as reflex-models' streaming policy sees them: chunk H, padded action and
    /// state widths (state 0 for PI0.5), image size, vocabulary, cache geometry.
    pub fn geometry(&self) -> ModelGeometry {
        match self {
            AnyModel::Pi(m) => m.geometry(),
            AnyModel::SmolVla(m) => m.geometry(),
        }
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        match self {
            AnyModel::Pi(m) => m.dtype(),
            AnyModel::SmolVla(m) => m.dtype(),
        }
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        match self {
            AnyModel::Pi(m) => m.device(),
            AnyModel::SmolVla(m) => m.device(),
        }
    }

    /// The reference computation (one frame, no pinned prefix): `[chunk, max_action_dim]` f32
    /// actions, row-major.
    ///
    /// # Errors
    /// The model's input errors (shapes, NaN, token ids, state).
    pub fn sample(&self, frame: &FrameInputs, state: &[f32], seed: u64) -> Result<Vec<f32>> {
        let device = self.device();
        let state_t = (!state.is_empty()).then(|| state_tensor(state, device));
        let actions = match self {
            AnyModel::Pi(m) => m.sample_actions(frame, state_t.as_ref(), Noise::Seeded(seed)),
            AnyModel::SmolVla(m) => {
                let s = state_t.unwrap_or_else(|| Tensor::zeros([1], (device, DType::F32)));
                m.sample_actions(&m.with_empty_cameras(frame), &s, Noise::Seeded(seed))
            }
        }
        .map_err(CliError::Model)?;
        host(actions)
    }
}

/// A checkpoint shipped inside the binary (LeRobot 0.6.1 layout, random weights).
#[derive(Debug, Clone, Copy)]
pub struct Preset {
    /// `--preset` name.
    pub name: &'static str,
    /// One line about it.
    pub about: &'static str,
    /// `config.json`.
    pub config: &'static [u8],
    /// `model.safetensors`.
    pub weights: &'static [u8],
}

/// What every number computed on a preset means.
pub const PRESET_CAVEAT: &str =
    "tiny random-weight checkpoint: numbers show the machinery, not a trained policy";

/// The checkpoints shipped in the binary: the project's LeRobot 0.6.1 parity fixtures (random
/// weights, tiny sizes), with the real sizes written into `config.json`
/// (`assets/PROVENANCE.md`).
pub const PRESETS: [Preset; 3] = [
    Preset {
        name: "tiny-pi0",
        about: "PI0, 2 cameras of 56 px, chunk 10, action dim 7 (LeRobot 0.6.1 fixture)",
        config: include_bytes!("../assets/tiny-pi0/config.json"),
        weights: include_bytes!(
            "../../tests/fixtures/lerobot-0.6.1/pi0/checkpoint/model.safetensors"
        ),
    },
    Preset {
        name: "tiny-pi05",
        about: "PI0.5, 2 cameras of 56 px, chunk 10, action dim 7 (LeRobot 0.6.1 fixture)",
        config: include_bytes!("../assets/tiny-pi05/config.json"),
        weights: include_bytes!(
            "../../tests/fixtures/lerobot-0.6.1/pi05/checkpoint/model.safetensors"
        ),
    },
    Preset {
        name: "tiny-smolvla",
        about: "SmolVLA, 2 cameras of 64 px, chunk 10, action dim 7 (LeRobot 0.6.1 fixture)",
        config: include_bytes!("../assets/tiny-smolvla/config.json"),
        weights: include_bytes!(
            "../../tests/fixtures/lerobot-0.6.1/smolvla/checkpoint/model.safetensors"
        ),
    },
];

/// The preset called `name`.
///
/// # Errors
/// A bad-input error naming the known presets.
pub fn preset(name: &str) -> Result<&'static Preset> {
    PRESETS.iter().find(|p| p.name == name).ok_or_else(|| {
        CliError::bad(
            "--preset",
            format!(
                "unknown preset {name:?} (known: {})",
                PRESETS.map(|p| p.name).join(", ")
            ),
        )
    })
}

/// A preset written out to a private temporary directory (the loader reads files), removed
/// on drop.
#[derive(Debug)]
pub struct MaterialisedPreset {
    dir: PathBuf,
}

impl MaterialisedPreset {
    /// Writes `preset` under the system temporary directory.
    ///
    /// # Errors
    /// I/O errors.
    pub fn write(preset: &Preset) -> Result<Self> {
        static COUNTER: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!(
            "reflex-preset-{}-{}-{n}",
            preset.name,
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).map_err(|e| CliError::io("cannot create", &dir, e))?;
        let me = Self { dir };
        for (name, bytes) in [
            ("config.json", preset.config),
            ("model.safetensors", preset.weights),
        ] {
            let path = me.dir.join(name);
            std::fs::write(&path, bytes).map_err(|e| CliError::io("cannot write", &path, e))?;
        }
        Ok(me)
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

impl Drop for MaterialisedPreset {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A checkpoint named on the command line: a directory or a preset.
#[derive(Debug)]
pub enum Source {
    /// A directory on disk.
    Dir(CheckpointDir),
    /// A preset, materialised while in use.
    Preset(&'static Preset, MaterialisedPreset, CheckpointDir),
}

impl Source {
    /// Resolves `dir` / `preset` (exactly one must be given, or `default` is used).
    ///
    /// # Errors
    /// Both or neither given without a default; the checkpoint's own errors.
    pub fn resolve(
        dir: Option<&Path>,
        preset_name: Option<&str>,
        default: Option<&str>,
    ) -> Result<Self> {
        match (
            dir,
            preset_name.or(if dir.is_none() { default } else { None }),
        ) {
            (Some(_), Some(_)) => Err(CliError::bad(
                "checkpoint",
                "give a checkpoint directory or --preset, not both",
            )),
            (Some(d), None) => Ok(Source::Dir(CheckpointDir::open(d)?)),
            (None, Some(name)) => {
                let p = preset(name)?;
                let m = MaterialisedPreset::write(p)?;
                let c = CheckpointDir::open(m.dir())?;
                Ok(Source::Preset(p, m, c))
            }
            (None, None) => Err(CliError::bad(
                "checkpoint",
                "give a checkpoint directory or --preset NAME",
            )),
        }
    }

    /// The checkpoint.
    pub fn checkpoint(&self) -> &CheckpointDir {
        match self {
            Source::Dir(c) | Source::Preset(_, _, c) => c,
        }
    }

    /// How to name it in output: the path, or `preset NAME`.
    pub fn label(&self) -> String {
        match self {
            Source::Dir(c) => c.dir.display().to_string(),
            Source::Preset(p, _, _) => format!("preset {}", p.name),
        }
    }

    /// The preset, if it is one.
    pub fn preset(&self) -> Option<&'static Preset> {
        match self {
            Source::Preset(p, _, _) => Some(p),
            Source::Dir(_) => None,
        }
    }
}
