//! The cubecl kernels and their launchers.
//!
//! Launchers take a cubecl [`Client`] and [`TensorBinding`]s, not burn types, so the same code
//! runs under burn's CUDA backend and on cubecl's CPU runtime in local checks. Every strided
//! operand is described by its element strides; the launcher picks one vector width that every
//! operand's sizes, strides and byte offsets allow (16-byte accesses for bf16 rows when they do).

use cubecl::prelude::*;

pub mod attention;
pub mod attention_tc;
#[cfg(all(test, feature = "cubecl-cpu"))]
mod cpu_tests;
pub mod elementwise;
pub mod gemm_tc;
pub mod gemv;
pub mod merge;
pub mod mlp_tc;
pub mod norm;
pub(crate) mod offline;
pub mod poison;
pub mod precompiled;
pub mod prefetch_l2;

/// The largest vector width `v ∈ {8, 4, 2, 1}` with `v · elem_bytes ≤ 16` that divides every
/// value of `multiples_of` (sizes and strides in elements, byte offsets divided by the element
/// size).
pub fn pick_vector(elem_bytes: usize, multiples_of: &[usize]) -> usize {
    [8usize, 4, 2, 1]
        .into_iter()
        .find(|&v| v * elem_bytes <= 16 && multiples_of.iter().all(|m| m % v == 0))
        .unwrap_or(1)
}

/// What a launch needs to know about the device: its plane (warp) width and how many units a
/// cube may hold.
#[derive(Debug, Clone, Copy)]
pub struct Topology {
    /// Units of a plane (32 on NVIDIA, 1 on cubecl's CPU runtime).
    pub plane: usize,
    /// Most units in one cube.
    pub max_units: usize,
    /// Streaming multiprocessors, when the runtime knows.
    pub sms: Option<usize>,
}

impl Topology {
    /// Reads the topology off the client.
    pub fn of(client: &Client) -> Self {
        let hw = &client.properties().hardware;
        Self {
            plane: hw.plane_size_max.max(1) as usize,
            max_units: hw.max_units_per_cube.max(1) as usize,
            sms: hw.num_streaming_multiprocessors.map(|s| s as usize),
        }
    }

    /// Units for a cube that loops over `work` items: up to 256, a multiple of the plane width
    /// when the device allows, never more than `max_units`.
    pub fn units_for(&self, work: usize) -> usize {
        let want = work.clamp(1, 256).next_power_of_two().min(256);
        let units = want.div_ceil(self.plane) * self.plane;
        units.min(self.max_units).max(1)
    }
}

/// Sum over the plane, or the value itself on a runtime whose planes are one unit wide (cubecl's
/// CPU runtime has no plane operations).
#[cube]
pub(crate) fn plane_total(x: f32, #[comptime] plane: usize) -> f32 {
    if comptime!(plane > 1) {
        plane_sum(x)
    } else {
        x
    }
}

/// Splits `n` cubes into an `(x, y)` grid within CUDA's 65535 limit on `y`.
pub(crate) fn grid_1d(n: usize) -> CubeCount {
    let x = n.clamp(1, 65_535);
    let y = n.div_ceil(x).max(1);
    CubeCount::Static(x as u32, y as u32, 1)
}

/// The flat index of this unit over a [`grid_1d`] of `CUBE_COUNT_X × CUBE_COUNT_Y` cubes.
#[cube]
pub(crate) fn flat_pos() -> usize {
    (CUBE_POS_Y * CUBE_COUNT_X + CUBE_POS_X) as usize * CUBE_DIM as usize + UNIT_POS as usize
}
