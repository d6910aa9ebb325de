//! Cache memory, measured: `StreamingPolicy::memory_report`'s ring / pinned / merged bytes are
//! summed from the tensors the cache holds (`KvCache::allocated_bytes`), so these tests check
//! (a) the measured bytes equal the layout's arithmetic (`MemoryReport::for_layout`) and
//! (b) they never change over a long stream of pushes, evictions, acts, strategy switches and a
//! new instruction; the raw frames are constant once N frames are in. The tables printed here
//! are the ones in the `reflex_models::streaming` module docs (checked below).

use std::sync::Arc;

use burn::prelude::*;
use reflex_cache::{CacheLayout, KvShape, Regions};
use reflex_models::streaming::{MemoryReport, Strategy, StreamingModel, StreamingPolicy};

use crate::fixtures::*;

/// The streaming module's source, whose docs carry the memory table.
const MODULE_DOCS: &str = include_str!("../../src/streaming/mod.rs");

fn memory_model<M: StreamingModel + 'static>(model: Arc<M>) -> Vec<MemoryReport> {
    let g = model.geometry();
    let dtype_bytes = 4; // the fixtures run in f32
    let mut reports = Vec::new();
    for n in [1usize, 3, 4] {
        for l in [0usize, 4] {
            for strategy in [Strategy::Reflex, Strategy::Standard] {
                let cfg = config(model.as_ref(), n, l).with_strategy(strategy);
                let p = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
                let lay = *p.layout();
                // (a) measured = the layout's arithmetic, and that arithmetic by hand.
                let computed = MemoryReport::for_layout(&lay, dtype_bytes, 0);
                let fresh = p.memory_report();
                assert_eq!(fresh, computed, "measured before reset");
                let row = 2 * g.layers * g.kv_heads * g.head_dim * dtype_bytes;
                assert_eq!(computed.ring_bytes, n * lay.frame_len() * row);
                assert_eq!(computed.pinned_bytes, l * row);
                assert_eq!(computed.merged_bytes, lay.merged_rows() * row);
                let (tokens, masks) = instruction(model.as_ref(), l);
                p.reset(&tokens, &masks).unwrap();
                assert_eq!(p.memory_report(), computed, "measured after reset");
                // (b) a long stream: 4N + 3 frames (every push past the N-th evicts), an act
                // after each, the strategy switched twice (Standard -> Reflex rebuilds the ring)
                // and NaiveCache's reuse of D in between.
                let steps = stream(model.as_ref(), 4 * n + 3, 5);
                let switches = [
                    (n + 1, Strategy::NaiveCache),
                    (2 * n + 2, Strategy::Standard),
                ];
                let mut after_n = None;
                let mut evictions = 0;
                for (i, s) in steps.iter().enumerate() {
                    if let Some((_, to)) = switches.iter().find(|(at, _)| *at == i) {
                        p.set_strategy(*to).unwrap();
                        assert_eq!(p.memory_report().cache_bytes(), computed.cache_bytes());
                    }
                    if i == 3 * n + 2 {
                        p.set_strategy(Strategy::Reflex).unwrap();
                    }
                    evictions += p.observe(s.frame.clone()).unwrap().evicted;
                    let m = p.memory_report();
                    assert_eq!(m.cache_bytes(), computed.cache_bytes(), "after push {i}");
                    p.act(s.state.as_ref(), s.noise.clone()).unwrap();
                    let m = p.memory_report();
                    assert_eq!(
                        m.cache_bytes(),
                        computed.cache_bytes(),
                        "cache bytes after act {i} ({:?})",
                        p.strategy()
                    );
                    assert_eq!(
                        m,
                        MemoryReport::for_layout(&lay, dtype_bytes, m.raw_frame_bytes),
                        "the whole report is the layout's, plus the stored frames"
                    );
                    if i + 1 == n {
                        after_n = Some(m);
                    }
                    if i + 1 >= n {
                        assert_eq!(Some(m), after_n, "constant once N frames are in");
                    }
                }
                assert_eq!(evictions, steps.len() - n, "the stream evicted");
                assert_eq!(p.stats().acts, steps.len() as u64);
                // A new instruction empties the window: raw frames go, the cache stays.
                p.reset(&tokens, &masks).unwrap();
                assert_eq!(p.memory_report(), computed, "after a second reset");
                if strategy == Strategy::Reflex {
                    reports.push(after_n.unwrap());
                }
            }
        }
    }
    reports
}

/// One markdown row of the docs' "memory per layout" table.
fn table_row(model: &str, r: &MemoryReport) -> String {
    format!(
        "| {model} | {} × {} × {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
        r.layers,
        r.kv_heads,
        r.head_dim,
        r.dtype_bytes,
        r.max_frames,
        r.prefix_len,
        r.frame_len,
        r.dynamic_len,
        r.ring_bytes,
        r.pinned_bytes,
        r.merged_bytes,
        r.ring_bytes + r.pinned_bytes + r.merged_bytes,
        r.raw_frame_bytes,
    )
}

/// Prints the rows and returns those missing from the module docs' table.
fn missing_rows(model: &str, reports: &[MemoryReport]) -> Vec<String> {
    let mut missing = Vec::new();
    for r in reports {
        let row = table_row(model, r);
        println!("{row}");
        if !MODULE_DOCS.contains(&format!("//! {row}\n")) {
            missing.push(row);
        }
    }
    missing
}

/// Every row must be in the module docs' table, so the docs cannot go stale.
fn assert_documented(missing: &[String]) {
    assert!(
        missing.is_empty(),
        "rows missing from the memory table of reflex-models/src/streaming/mod.rs:\n{}",
        missing.join("\n")
    );
}

/// The same arithmetic for full-size PI0 (DESIGN.md §7: Gemma 2B, 18 layers, 1 KV head of 256,
/// bf16; 2 cameras × 256 tokens + 48 text tokens = 560 per frame; S = 1 + 50), no allocation.
#[test]
fn full_size_pi0_layouts() {
    let mut reports = Vec::new();
    for n in [1usize, 4, 10] {
        for l in [0usize, 32] {
            let layout = CacheLayout::new(
                Regions {
                    prefix_len: l,
                    frame_len: 560,
                    max_frames: n,
                    dynamic_len: 51,
                },
                KvShape {
                    layers: 18,
                    kv_heads: 1,
                    head_dim: 256,
                },
            )
            .unwrap();
            // Raw frames: 2 × 3 × 224 × 224 f32 pixels, 48 token ids and masks, 2 camera masks.
            let raw = n * (2 * 3 * 224 * 224 * 4 + 48 * 4 + 48 + 2);
            let r = MemoryReport::for_layout(&layout, 2, raw);
            assert_eq!(r.ring_bytes, 2 * 18 * 256 * 2 * n * 560);
            reports.push(r);
        }
    }
    assert_documented(&missing_rows("PI0 full size (computed)", &reports));
}

#[test]
fn memory_is_measured_and_constant_once_the_window_is_full() {
    let device = Device::flex();
    let mut missing = missing_rows("PI0 tiny", &memory_model(load_pi("pi0", &device)));
    missing.extend(missing_rows(
        "PI0.5 tiny",
        &memory_model(load_pi("pi05", &device)),
    ));
    missing.extend(missing_rows(
        "SmolVLA tiny",
        &memory_model(load_smolvla(&device)),
    ));
    assert_documented(&missing);
}
