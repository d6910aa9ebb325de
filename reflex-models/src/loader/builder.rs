//! The prefix-path builder: modules are constructed by walking a path object down the
//! checkpoint tree (`vb.pp("layers").pp(3).linear("q_proj", …)`), so tensor names fall out of the
//! construction code and every key taken is recorded. After construction,
//! [`LoadSession::finish`] lists everything that went wrong in one
//! [`ModelError::Mismatch`]: missing, unexpected (left over), misshaped, non-finite and
//! unconvertible tensors. A missing or misshaped tensor is replaced by a one-element placeholder
//! so construction can continue and find the remaining problems; the placeholder never escapes,
//! because `finish` fails.
//!
//! A session over [`RandomWeights`] instead of a file builds the same tree with seeded random
//! values of exactly the shapes the construction asks for (no file, nothing missing or
//! unexpected): full-size models without a checkpoint.

use std::cell::RefCell;
use std::collections::BTreeSet;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, LayerNorm, LayerNormConfig, Linear};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};

use super::convert::burn_dtype;
use super::random::RandomWeights;
use super::source::TensorSource;
use crate::error::{MismatchReport, Misshaped, ModelError, Result};

#[derive(Default)]
struct State {
    taken: BTreeSet<String>,
    report: MismatchReport,
    io_error: Option<ModelError>,
}

/// Where a session's tensors come from.
enum Weights<'s> {
    File(&'s TensorSource),
    Random(RandomWeights),
}

/// One loading pass over a [`TensorSource`] (or [`RandomWeights`]): target device and compute
/// dtype plus the record of what was taken.
pub struct LoadSession<'s> {
    weights: Weights<'s>,
    device: Device,
    dtype: DType,
    state: RefCell<State>,
}

impl<'s> LoadSession<'s> {
    /// Starts a pass that builds tensors on `device` in `dtype` (f32, bf16 or f16).
    pub fn new(source: &'s TensorSource, device: &Device, dtype: DType) -> Self {
        Self {
            weights: Weights::File(source),
            device: device.clone(),
            dtype,
            state: RefCell::new(State::default()),
        }
    }

    /// Starts a pass that fills every tensor asked for with `weights` instead of reading a
    /// file: the checkpoint queries ([`VarBuilder::contains`], [`VarBuilder::shape`]) see an
    /// empty file.
    pub fn random(weights: RandomWeights, device: &Device, dtype: DType) -> LoadSession<'static> {
        LoadSession {
            weights: Weights::Random(weights),
            device: device.clone(),
            dtype,
            state: RefCell::new(State::default()),
        }
    }

    /// The root path (canonical keys start here).
    pub fn root(&self) -> VarBuilder<'_> {
        VarBuilder {
            session: self,
            path: String::new(),
        }
    }

    /// The file being read (`None` for random weights).
    pub fn source(&self) -> Option<&TensorSource> {
        match self.weights {
            Weights::File(s) => Some(s),
            Weights::Random(_) => None,
        }
    }

    /// Compute dtype tensors are built in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Ends the pass: `Ok` only if every tensor was found, well-shaped, finite and convertible,
    /// and every tensor in the file was taken.
    pub fn finish(self) -> Result<()> {
        let mut state = self.state.into_inner();
        if let Some(e) = state.io_error {
            return Err(e);
        }
        if let Weights::File(source) = self.weights {
            let mut unexpected: Vec<String> = source
                .keys()
                .filter(|k| !state.taken.contains(*k))
                .filter_map(|k| source.file_key(k).map(str::to_string))
                .collect();
            unexpected.extend(source.duplicates().iter().cloned());
            unexpected.sort();
            state.report.unexpected = unexpected;
        }
        if state.report.is_empty() {
            Ok(())
        } else {
            Err(ModelError::Mismatch(Box::new(state.report)))
        }
    }

    /// Reads a tensor of the expected torch-layout `shape`, converts it to the compute dtype,
    /// checks it is finite and uploads it; a 2-D matrix is then transposed when `transpose_2d`
    /// (a strided view, as burn's own column-layout `Linear` loading does: the matmuls read
    /// strides, nothing is copied). The per-element work (conversion, the finiteness scan) runs
    /// in burn, not in loops here. `None` after a problem was recorded.
    fn load<const D: usize>(
        &self,
        key: &str,
        shape: [usize; D],
        transpose_2d: bool,
        dtype: DType,
    ) -> Option<Tensor<D>> {
        let mut state = self.state.borrow_mut();
        state.taken.insert(key.to_string());
        let source = match &self.weights {
            Weights::File(s) => *s,
            Weights::Random(w) => {
                let n = shape.iter().product();
                let data = TensorData::new(w.values(key, n), shape);
                let tensor: Tensor<D> = Tensor::from_data(data, (&self.device, dtype));
                return Some(Self::layout(tensor, transpose_2d));
            }
        };
        let Some(entry) = source.entry(key) else {
            state.report.missing.push(key.to_string());
            return None;
        };
        if entry.shape != shape {
            state.report.misshaped.push(Misshaped {
                key: key.to_string(),
                expected: shape.to_vec(),
                found: entry.shape.clone(),
            });
            return None;
        }
        let Some(stored) = burn_dtype(entry.dtype) else {
            state
                .report
                .unsupported_dtype
                .push((key.to_string(), format!("{:?}", entry.dtype)));
            return None;
        };
        let bytes = match source.file().read(entry) {
            Ok(b) => b,
            Err(e) => {
                state.io_error.get_or_insert(e);
                return None;
            }
        };
        // `from_data` converts the stored dtype to the compute dtype (round to nearest even).
        let data = TensorData::from_bytes_vec(bytes, shape, stored);
        let tensor: Tensor<D> = Tensor::from_data(data, (&self.device, dtype));
        // After the conversion, so that an f32 value beyond f16's range is caught too.
        if !tensor.clone().is_finite().all().into_scalar::<bool>() {
            state.report.non_finite.push(key.to_string());
            return None;
        }
        Some(Self::layout(tensor, transpose_2d))
    }

    /// The torch-layout `tensor` as the module stores it: a 2-D matrix transposed when
    /// `transpose_2d`: a strided view on the CPU, copied once to row-major on a kernel device
    /// (`reflex_kernels::row_major`), where the tensor-core GEMM would otherwise copy the
    /// view on every call.
    fn layout<const D: usize>(tensor: Tensor<D>, transpose_2d: bool) -> Tensor<D> {
        if transpose_2d && D == 2 {
            reflex_kernels::row_major(tensor.swap_dims(0, 1))
        } else {
            tensor
        }
    }

    fn tensor<const D: usize>(
        &self,
        key: &str,
        shape: [usize; D],
        transpose_2d: bool,
        dtype: DType,
    ) -> Tensor<D> {
        self.load(key, shape, transpose_2d, dtype)
            .unwrap_or_else(|| Tensor::zeros([1; D], (&self.device, dtype)))
    }
}

/// A position in the checkpoint tree; cheap to clone.
#[derive(Clone)]
pub struct VarBuilder<'a> {
    session: &'a LoadSession<'a>,
    path: String,
}

impl<'a> VarBuilder<'a> {
    /// The child path `self.name`.
    pub fn pp(&self, name: impl std::fmt::Display) -> Self {
        Self {
            session: self.session,
            path: self.key(&name.to_string()),
        }
    }

    /// Canonical key of `name` under this path.
    pub fn key(&self, name: &str) -> String {
        if self.path.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.path)
        }
    }

    /// This path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Device tensors are built on.
    pub fn device(&self) -> &Device {
        &self.session.device
    }

    /// Compute dtype tensors are built in.
    pub fn dtype(&self) -> DType {
        self.session.dtype
    }

    /// True when the checkpoint holds `name` under this path.
    pub fn contains(&self, name: &str) -> bool {
        self.session
            .source()
            .is_some_and(|s| s.contains(&self.key(name)))
    }

    /// Stored shape of `name` under this path.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.session
            .source()?
            .shape(&self.key(name))
            .map(<[usize]>::to_vec)
    }

    /// Marks `name` as known but unused (e.g. the lm_heads) without loading it.
    pub fn ignore(&self, name: &str) {
        let key = self.key(name);
        if self.session.source().is_some_and(|s| s.contains(&key)) {
            self.session.state.borrow_mut().taken.insert(key);
        }
    }

    /// A tensor of the given (torch-layout) shape, in the compute dtype.
    pub fn tensor<const D: usize>(&self, name: &str, shape: [usize; D]) -> Tensor<D> {
        self.session
            .tensor(&self.key(name), shape, false, self.session.dtype)
    }

    /// A tensor in f32 whatever the compute dtype: the decoder norms' parameters, which the
    /// reference keeps in f32 in half-precision models (openpi's and LeRobot's
    /// `to_bfloat16_for_selected_params`).
    pub fn tensor_f32<const D: usize>(&self, name: &str, shape: [usize; D]) -> Tensor<D> {
        self.session
            .tensor(&self.key(name), shape, false, DType::F32)
    }

    /// A parameter of the given shape.
    pub fn param<const D: usize>(&self, name: &str, shape: [usize; D]) -> Param<Tensor<D>> {
        Param::from_tensor(self.tensor(name, shape))
    }

    /// `nn.Linear(d_in, d_out)` at `name`: torch stores `weight` as `[d_out, d_in]`; burn's
    /// [`Linear`] wants `[d_in, d_out]`, so the loaded weight is the transposed (strided) view.
    pub fn linear(&self, name: &str, d_in: usize, d_out: usize, bias: bool) -> Linear {
        let vb = self.pp(name);
        let weight =
            self.session
                .tensor(&vb.key("weight"), [d_out, d_in], true, self.session.dtype);
        Linear {
            weight: Param::from_tensor(weight),
            bias: bias.then(|| vb.param("bias", [d_out])),
        }
    }

    /// `nn.LayerNorm(d, eps)` with weight and bias.
    pub fn layer_norm(&self, name: &str, d: usize, eps: f64) -> LayerNorm {
        let vb = self.pp(name);
        let mut norm = LayerNormConfig::new(d)
            .with_epsilon(eps)
            .init(self.device());
        norm.gamma = vb.param("weight", [d]);
        norm.beta = Some(vb.param("bias", [d]));
        norm
    }

    /// `nn.Conv2d(c_in, c_out, kernel = stride = patch)` with bias, valid padding (a ViT patch
    /// embedding).
    pub fn patch_conv(&self, name: &str, c_in: usize, c_out: usize, patch: usize) -> Conv2d {
        let vb = self.pp(name);
        let mut conv = Conv2dConfig::new([c_in, c_out], [patch, patch])
            .with_stride([patch, patch])
            .with_bias(true)
            .init(self.device());
        conv.weight = vb.param("weight", [c_out, c_in, patch, patch]);
        conv.bias = Some(vb.param("bias", [c_out]));
        conv
    }

    /// `nn.Embedding(n, d)`.
    pub fn embedding(&self, name: &str, n: usize, d: usize) -> Embedding {
        Embedding {
            weight: self.pp(name).param("weight", [n, d]),
        }
    }
}
