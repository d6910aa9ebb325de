//! `reflex convert <src> -o <dst>`: a LeRobot / openpi PyTorch checkpoint directory to a
//! Reflex checkpoint directory.
//!
//! The output holds `config.json` (the source's LeRobot config with the resolved sizes in its
//! `arch` / `vlm` section and Reflex's metadata under `reflex`, so reflex-models' own
//! `load_dir` reads it with nothing left to guess), `model.safetensors` (canonical key names,
//! the chosen dtype) and `checksums.sha256`. Before anything is written the source is loaded
//! through reflex-models on the CPU, which checks every tensor's name, shape and finiteness and
//! lists every problem at once. The output is written to `<dst>.tmp-<pid>` and renamed into
//! place only when complete; an existing `dst` is replaced only with `--force`, and removed
//! only after the new one is in place.
//!
//! In bf16 the decoder norm parameters (`…layernorm.weight`, `…norm.weight`, the adaptive
//! norms' `…dense`) stay f32, as openpi and LeRobot keep them in half-precision models and as
//! reflex-models loads them.
//!
//! Fused-weight pre-packing is not offered: reflex-kernels packs QKV and gate/up at load time
//! on kernel devices (`PackedQkv` / `PackedGateUp`), and the loaders read only the separate
//! projections a checkpoint holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use clap::Args;
use reflex_models::loader::convert::convert as convert_bytes;
use reflex_models::loader::{SafetensorsFile, TensorEntry, canonical_key};
use reflex_models::nn::decoder::PACKED_GATE_UP;
use reflex_models::{LeRobotPiConfig, pi0, smolvla};
use serde::Serialize;

use crate::checkpoint::{AnyModel, CheckpointDir, ModelKind};
use crate::device::{DeviceArg, DtypeArg};
use crate::error::{CliError, Result, load_error};
use crate::progress::{Progress, Unit};
use crate::writer::{PlannedTensor, StreamingWriter, sha256_file};
use crate::{Io, emit, to_json};

/// Version of the key mapping written into converted checkpoints.
pub const KEY_MAPPING: &str = "reflex-canonical-v1";

/// Version of the Reflex checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;

/// `reflex convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Source checkpoint directory (`config.json` + `model.safetensors`, LeRobot or openpi).
    pub src: PathBuf,
    /// Output directory (must not exist unless --force).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Storage dtype of the output (decoder norm parameters stay f32 in bf16).
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub dtype: DtypeArg,
    /// Replace an existing output directory (only once the new one is complete).
    #[arg(long)]
    pub force: bool,
    /// Pre-pack every gated MLP's gate and up projections into one `…mlp.gate_up_proj.weight`
    /// (`[2·M, d]`, gate rows first), the layout the fused CUDA path multiplies with; the CPU
    /// loads its two halves as views, with bitwise the same results.
    #[arg(long)]
    pub pack_fused: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What `convert` reports.
#[derive(Debug, Serialize)]
pub struct ConvertReport {
    /// Source directory.
    pub source: PathBuf,
    /// Output directory.
    pub output: PathBuf,
    /// Model kind.
    pub model: String,
    /// Storage dtype.
    pub dtype: String,
    /// Tensors written.
    pub tensors: usize,
    /// Tensors kept in f32 (decoder norms, bf16 only).
    pub kept_f32: usize,
    /// Parameters written.
    pub parameters: u64,
    /// Size of the written `model.safetensors`.
    pub weights_bytes: u64,
    /// sha256 of every written file.
    pub sha256: BTreeMap<String, String>,
    /// What the loader noted about the source.
    pub notes: Vec<String>,
}

/// Whether a canonical key is a decoder norm parameter (kept f32 in half-precision models).
pub fn is_decoder_norm(key: &str) -> bool {
    let roots = [
        pi0::paths::LANGUAGE,
        pi0::paths::EXPERT,
        smolvla::paths::TEXT,
        smolvla::paths::EXPERT,
    ];
    roots.iter().any(|r| {
        key.strip_prefix(r)
            .is_some_and(|rest| rest.starts_with('.'))
    }) && (key.ends_with("norm.weight") || key.contains("norm.dense."))
}

fn storage_dtype(key: &str, target: DtypeArg) -> safetensors::Dtype {
    if target == DtypeArg::Bf16 && is_decoder_norm(key) {
        safetensors::Dtype::F32
    } else {
        target.safetensors()
    }
}

/// Runs the command.
///
/// # Errors
/// See [`CliError`]: an existing output (2), an invalid source (3), I/O (1).
pub fn run(args: &ConvertArgs, io: &mut Io<'_>) -> Result<()> {
    let src = CheckpointDir::open(&args.src)?;
    let dst = args.output.clone();
    if same_path(&args.src, &dst) {
        return Err(CliError::bad("--output", "must differ from the source"));
    }
    if dst.exists() && !args.force {
        return Err(CliError::OutputExists(dst));
    }
    // Validate by loading: every name, shape and value is checked, every problem listed.
    io.note(format!(
        "validating {} ({})",
        src.dir.display(),
        src.kind.name()
    ));
    let device = validation_device()?;
    // In the output dtype where the CPU computes in it (so a value beyond bf16's range is
    // caught), else in f32.
    let dtype = if device.supports_dtype(args.dtype.burn()) {
        args.dtype.burn()
    } else {
        burn::tensor::DType::F32
    };
    let loaded = src.load(&device, Some(dtype))?;
    let notes = loaded.notes.clone();
    let (config_text, kind) = reflex_config(&src, &loaded.model, args)?;
    drop(loaded);

    let tmp = temp_sibling(&dst, "tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| CliError::io("cannot remove", &tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| CliError::io("cannot create", &tmp, e))?;
    let result = write_all(&src, &tmp, &config_text, args, io).and_then(|report| {
        replace_dir(&tmp, &dst, args.force)?;
        Ok(report)
    });
    let mut report = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    report.source = src.dir.clone();
    report.output = dst.clone();
    report.model = kind.name().to_string();
    report.notes = notes;
    if args.json {
        emit(io.out, &to_json(&report)?)
    } else {
        emit(
            io.out,
            &format!(
                "converted {} ({}) → {}\n  {} tensors, {} parameters, {} ({}{})\n  sha256 model.safetensors {}\n",
                report.source.display(),
                report.model,
                report.output.display(),
                report.tensors,
                crate::summary::human_count(report.parameters),
                crate::summary::human_bytes(report.weights_bytes),
                report.dtype,
                if report.kept_f32 > 0 {
                    format!(", {} norm tensors kept f32", report.kept_f32)
                } else {
                    String::new()
                },
                report
                    .sha256
                    .get("model.safetensors")
                    .cloned()
                    .unwrap_or_default()
            ),
        )
    }
}

/// Output key → (shape, the source entries whose rows it concatenates): every tensor under its
/// canonical key, except that with `pack` each `…mlp.gate_proj.weight` with a same-shaped
/// `…mlp.up_proj.weight` becomes one `…mlp.gate_up_proj.weight`.
fn tensor_sources(
    file: &SafetensorsFile,
    pack: bool,
) -> BTreeMap<String, (Vec<usize>, Vec<TensorEntry>)> {
    let by_key: BTreeMap<String, &TensorEntry> = file
        .entries()
        .iter()
        .map(|(k, e)| (canonical_key(k), e))
        .collect();
    // The stems whose gate and up projections pack: both present, the same 2-D shape.
    let packed: std::collections::BTreeSet<&str> = by_key
        .iter()
        .filter(|_| pack)
        .filter_map(|(key, gate)| {
            let stem = key.strip_suffix("mlp.gate_proj.weight")?;
            let up = by_key.get(&format!("{stem}mlp.up_proj.weight"))?;
            (up.shape == gate.shape && gate.shape.len() == 2).then_some(stem)
        })
        .collect();
    let mut out = BTreeMap::new();
    for (key, e) in &by_key {
        let stem_of = |suffix| key.strip_suffix(suffix).filter(|s| packed.contains(s));
        if let Some(stem) = stem_of("mlp.gate_proj.weight") {
            let up = by_key[&format!("{stem}mlp.up_proj.weight")];
            out.insert(
                format!("{stem}mlp.{PACKED_GATE_UP}.weight"),
                (
                    vec![2 * e.shape[0], e.shape[1]],
                    vec![(*e).clone(), up.clone()],
                ),
            );
        } else if stem_of("mlp.up_proj.weight").is_none() {
            out.insert(key.clone(), (e.shape.clone(), vec![(*e).clone()]));
        }
    }
    out
}

fn same_path(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// The CPU device the source is validated on: flex, else ndarray.
fn validation_device() -> Result<Device> {
    DeviceArg::Cpu
        .device()
        .or_else(|_| DeviceArg::Ndarray.device())
        .map_err(|_| {
            CliError::bad(
                "convert",
                "needs a CPU backend (build with the flex or ndarray feature)",
            )
        })
}

/// `<dst>.<what>-<pid>` next to `dst`.
fn temp_sibling(dst: &Path, what: &str) -> PathBuf {
    let name = dst
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "reflex-checkpoint".into());
    dst.with_file_name(format!("{name}.{what}-{}", std::process::id()))
}

/// Moves the complete `tmp` to `dst`; an existing `dst` (with `force`) is moved aside first
/// and removed only after the new one is in place (restored if the move fails).
fn replace_dir(tmp: &Path, dst: &Path, force: bool) -> Result<()> {
    if !dst.exists() {
        return std::fs::rename(tmp, dst).map_err(|e| CliError::io("cannot rename", tmp, e));
    }
    if !force {
        return Err(CliError::OutputExists(dst.to_path_buf()));
    }
    let old = temp_sibling(dst, "old");
    std::fs::rename(dst, &old).map_err(|e| CliError::io("cannot move aside", dst, e))?;
    if let Err(e) = std::fs::rename(tmp, dst) {
        let _ = std::fs::rename(&old, dst);
        return Err(CliError::io("cannot rename", tmp, e));
    }
    let removed = if old.is_dir() {
        std::fs::remove_dir_all(&old)
    } else {
        std::fs::remove_file(&old)
    };
    removed.map_err(|e| CliError::io("cannot remove", &old, e))
}

/// The Reflex `config.json`: the source config with resolved sizes and the `reflex` block.
fn reflex_config(
    src: &CheckpointDir,
    model: &AnyModel,
    args: &ConvertArgs,
) -> Result<(String, ModelKind)> {
    let config_path = src.dir.join("config.json");
    let err = |e| load_error(&src.dir, e);
    let kind = model.kind();
    let mut meta = serde_json::json!({
        "format": "reflex-checkpoint",
        "format_version": FORMAT_VERSION,
        "model": kind.name(),
        "dtype": args.dtype.name(),
        "norms_dtype": "f32",
        "key_mapping": KEY_MAPPING,
        "packed": if args.pack_fused { serde_json::json!(["gate_up_proj"]) } else { serde_json::json!([]) },
        "created_by": format!("reflex-cli {}", env!("CARGO_PKG_VERSION")),
        "source": {
            "path": src.dir.canonicalize().unwrap_or_else(|_| src.dir.clone()),
            "type": src.config.get("type"),
            "weights_bytes": std::fs::metadata(src.weights()).map(|m| m.len()).unwrap_or(0),
        },
    });
    let text = match model {
        AnyModel::Pi(m) => {
            let mut c = LeRobotPiConfig::from_file(&config_path).map_err(err)?;
            c.kind = m.variant().name().to_string();
            c.arch = Some(m.config().arch.clone());
            c.dtype = dtype_field(args.dtype).into();
            meta["arch_from"] = "tensors and config, reconciled by reflex-models".into();
            c.other.insert("reflex".into(), meta.take());
            serde_json::to_string_pretty(&c)
        }
        AnyModel::SmolVla(m) => {
            let mut c = m.config().clone();
            c.vlm = Some(c.vlm_config().map_err(err)?);
            c.other.insert("reflex".into(), meta.take());
            serde_json::to_string_pretty(&c)
        }
    }
    .map_err(|e| CliError::bad("config.json", e.to_string()))?;
    Ok((text + "\n", kind))
}

fn dtype_field(d: DtypeArg) -> &'static str {
    match d {
        DtypeArg::F32 => "float32",
        DtypeArg::Bf16 => "bfloat16",
    }
}

fn write_all(
    src: &CheckpointDir,
    tmp: &Path,
    config_text: &str,
    args: &ConvertArgs,
    io: &mut Io<'_>,
) -> Result<ConvertReport> {
    let file = SafetensorsFile::open(&src.weights()).map_err(|e| load_error(&src.dir, e))?;
    let mut plan = BTreeMap::new();
    let mut kept_f32 = 0;
    let sources = tensor_sources(&file, args.pack_fused);
    let parameters: u64 = file
        .entries()
        .values()
        .map(|e| e.shape.iter().map(|&d| d as u64).product::<u64>())
        .sum();
    for (key, (shape, _)) in &sources {
        let dtype = storage_dtype(key, args.dtype);
        if dtype != args.dtype.safetensors() {
            kept_f32 += 1;
        }
        plan.insert(
            key.clone(),
            PlannedTensor {
                dtype,
                shape: shape.clone(),
            },
        );
    }
    let total: u64 = plan.values().map(|t| t.nbytes() as u64).sum();
    let metadata = BTreeMap::from([
        ("format".to_string(), "pt".to_string()),
        (
            "producer".to_string(),
            format!("reflex-cli {}", env!("CARGO_PKG_VERSION")),
        ),
    ]);
    let weights = tmp.join("model.safetensors");
    let mut writer = StreamingWriter::create(&weights, &plan, &metadata)?;
    let mut progress = Progress::new(io, "writing", total, Unit::Bytes);
    let mut done = 0u64;
    for (key, t) in &plan {
        let target = reflex_models::loader::convert::burn_dtype(t.dtype)
            .ok_or_else(|| CliError::bad(key.clone(), "unsupported target dtype"))?;
        // Packed: the row-major parts one after the other are the concatenation along rows.
        let mut out = Vec::new();
        for entry in &sources[key].1 {
            let bytes = file.read(entry).map_err(|e| load_error(&src.dir, e))?;
            out.extend(convert_bytes(bytes, entry.dtype, target));
        }
        writer.write(key, &out)?;
        done += out.len() as u64;
        progress.set(io, done, "");
    }
    let weights_sha = writer.finish()?;
    progress.finish(io, "done");
    // The written file must parse back (header, offsets, length).
    SafetensorsFile::open(&weights).map_err(|e| load_error(tmp, e))?;
    let config = tmp.join("config.json");
    std::fs::write(&config, config_text).map_err(|e| CliError::io("cannot write", &config, e))?;
    let config_sha = sha256_file(&config)?;
    let sums = tmp.join("checksums.sha256");
    let sha256 = BTreeMap::from([
        ("config.json".to_string(), config_sha),
        ("model.safetensors".to_string(), weights_sha),
    ]);
    let text: String = sha256.iter().map(|(n, h)| format!("{h}  {n}\n")).collect();
    std::fs::write(&sums, text).map_err(|e| CliError::io("cannot write", &sums, e))?;
    Ok(ConvertReport {
        source: PathBuf::new(),
        output: PathBuf::new(),
        model: String::new(),
        dtype: args.dtype.name().to_string(),
        tensors: plan.len(),
        kept_f32,
        parameters,
        weights_bytes: std::fs::metadata(&weights).map(|m| m.len()).unwrap_or(0),
        sha256,
        notes: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decoder_norms_are_recognised_and_vision_norms_are_not() {
        let yes = [
            "paligemma_with_expert.paligemma.model.language_model.layers.0.input_layernorm.weight",
            "paligemma_with_expert.paligemma.model.language_model.norm.weight",
            "paligemma_with_expert.gemma_expert.model.layers.1.post_attention_layernorm.dense.bias",
            "vlm_with_expert.lm_expert.norm.weight",
            "vlm_with_expert.vlm.model.text_model.layers.3.input_layernorm.weight",
        ];
        let no = [
            "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight",
            "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight",
            "vlm_with_expert.vlm.model.vision_model.encoder.layers.0.layer_norm1.weight",
            "state_proj.weight",
        ];
        for k in yes {
            assert!(is_decoder_norm(k), "{k}");
        }
        for k in no {
            assert!(!is_decoder_norm(k), "{k}");
        }
    }
}
