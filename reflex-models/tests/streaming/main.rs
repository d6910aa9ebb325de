//! Streaming policy tests (issue 6): E2 exactness, the Causal drift report, E4's cache
//! ablation, memory, concurrent observe/act, errors.

mod captured;
mod causal;
mod concurrency;
mod e2;
mod e4;
mod encodes;
mod errors;
mod fixtures;
mod memory;
