//! The head rows written inside `chunk_loop` (recordable, from the loop plan) against the
//! unplanned `chunk_head` written before the loop, as `denoise` did before the head was recorded.

use std::sync::Arc;

use burn::prelude::*;

use super::{LoopPlan, State, StreamingPolicy, chunk_loop, lock, merged_rows};
use crate::pi0::LayerKv;
use crate::smolvla::test_util::load_fixture;
use crate::streaming::gather::merge;
use crate::streaming::synthetic::synthetic_stream;
use crate::streaming::{StreamConfig, StreamingModel};

fn bits<const D: usize>(t: &Tensor<D>) -> Vec<u32> {
    let v = t.clone().cast(burn::tensor::DType::F32).into_data();
    v.try_into_vec::<f32>()
        .unwrap()
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

/// Every layer's head row of the merged `D`, as written.
fn head_rows(st: &State, context_len: usize) -> Vec<LayerKv> {
    (0..st.cache.layout().layers())
        .map(|l| {
            let (k, v) = st.cache.merged_kv(l).unwrap();
            LayerKv {
                k: k.narrow(0, context_len, 1),
                v: v.narrow(0, context_len, 1),
            }
        })
        .collect()
}

fn assert_rows_bitwise(a: &[LayerKv], b: &[LayerKv], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: layers");
    for (l, (a, b)) in a.iter().zip(b).enumerate() {
        assert_eq!(bits(&a.k), bits(&b.k), "{what}: layer {l} K");
        assert_eq!(bits(&a.v), bits(&b.v), "{what}: layer {l} V");
    }
}

/// One loop plan (made with the first chunk's state, as a recording's) serves both chunks:
/// the head rows it writes and the actions equal the old path's bit for bit.
#[test]
fn planned_head_rows_equal_the_unplanned_head() {
    let device = Device::flex();
    let model = Arc::new(load_fixture(&device));
    let g = model.geometry();
    let f = StreamConfig::frame_len_for(model.as_ref(), 2, 10);
    let p = StreamingPolicy::new(Arc::clone(&model), StreamConfig::new(2, 3, f)).unwrap();
    p.reset(&[1, 2, 3], &[true, true, false]).unwrap();
    // 8 of 32 values: the plan's padding is used.
    let steps = synthetic_stream(&g, 2, 10, g.max_state_dim.min(8), 3, 5, &device);
    for s in &steps[..2] {
        p.observe(s.frame.clone()).unwrap();
    }
    let m = model.as_ref();
    let merged = merge(&mut lock(&p.state).cache).unwrap();
    let first = steps[0].state.as_ref();
    let plan = LoopPlan::new(m, &p.state, &p.layout, &merged, p.steps, first, true).unwrap();
    let quiet = || Ok(());
    for (i, s) in steps.iter().enumerate().skip(1) {
        let state = s.state.as_ref();
        let x = m.resolve_noise(s.noise.clone()).unwrap();
        // The old path: the unplanned head written before a loop that writes none.
        let old = {
            let context = merged_rows(&lock(&p.state).cache, &merged, 0).unwrap();
            m.chunk_head(state, &context, merged.first_dynamic_position())
                .unwrap()
                .unwrap()
        };
        {
            let mut st = lock(&p.state);
            st.cache.reset_dynamic().unwrap();
            for (l, kv) in old.iter().enumerate() {
                st.cache
                    .write_dynamic_rows(l, 0, kv.k.clone(), kv.v.clone())
                    .unwrap();
            }
        }
        let headless = LoopPlan {
            head: None,
            ..LoopPlan::new(m, &p.state, &p.layout, &merged, p.steps, first, true).unwrap()
        };
        let (old_actions, _, _) = chunk_loop(
            m,
            &p.state,
            &headless,
            p.config.strategy,
            &merged,
            x.clone(),
            state,
            &quiet,
        )
        .unwrap();
        // The new path: the loop writes the head rows from the plan.
        lock(&p.state).cache.reset_dynamic().unwrap();
        let (actions, _, _) = chunk_loop(
            m,
            &p.state,
            &plan,
            p.config.strategy,
            &merged,
            x,
            state,
            &quiet,
        )
        .unwrap();
        let written = head_rows(&lock(&p.state), merged.context_len());
        assert_rows_bitwise(&written, &old, &format!("chunk {i}: head rows"));
        assert_eq!(bits(&actions), bits(&old_actions), "chunk {i}: actions");
    }
    lock(&p.state).cache.split();
    assert_eq!(p.shared_writes(), 0, "the head write lands in place");
}
