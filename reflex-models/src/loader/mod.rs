//! Checkpoint loading: a lazily read safetensors file ([`file`](mod@file)), key normalisation onto one
//! canonical tree ([`keys`]), dtype conversion ([`convert`]) and the recording prefix-path
//! builder modules are constructed with ([`builder`]).
//!
//! Models are built by walking a [`VarBuilder`] down the canonical tree; whatever the file
//! holds that no module took is *unexpected*, whatever a module asked for that the file lacks
//! is *missing*; both, with misshaped, non-finite and unconvertible tensors, come back in one
//! [`crate::ModelError::Mismatch`].

pub mod builder;
pub mod convert;
pub mod file;
pub mod keys;
pub mod random;
pub mod source;

pub use builder::{LoadSession, VarBuilder};
pub use file::{RawTensor, SafetensorsFile, TensorEntry, write_safetensors};
pub use keys::canonical_key;
pub use random::RandomWeights;
pub use source::TensorSource;
