//! Fills a buffer with NaN: the self-test poisons every output before a kernel writes it, so an
//! element the kernel skips shows up as NaN instead of stale memory that might pass.

use cubecl::prelude::*;

use super::flat_pos;

#[cube(launch)]
fn poison_kernel<E: Float>(out: &mut Tensor<E>, n: u32, #[define(E)] _dtype: ElemType) {
    let pos = flat_pos();
    if pos < n as usize {
        out[pos] = E::new(f32::NAN);
    }
}

/// Writes NaN into the first `n` elements of `out`.
pub fn launch_poison(client: &Client, out: TensorBinding, n: usize, dtype: ElemType) {
    let units = 256.min(client.properties().hardware.max_units_per_cube.max(1) as usize);
    poison_kernel::launch(
        client,
        super::grid_1d(n.div_ceil(units)),
        CubeDim::new_1d(units as u32),
        out.into_tensor_arg(),
        n as u32,
        dtype,
    );
}
