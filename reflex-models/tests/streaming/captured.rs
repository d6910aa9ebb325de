//! The captured chunk loop (`StreamConfig::capture_loop`): on the CPU backends a replay re-runs
//! the recorded closure, so these check the bookkeeping around it: each chunk's noise and state
//! reach the loop through the refreshed input buffers (a stale input gives another chunk's
//! actions), a layout change records again, and the actions are bitwise the plain loop's.

use std::sync::Arc;

use burn::prelude::*;
use reflex_models::SmolVlaModel;
use reflex_models::streaming::{Strategy, StreamStep, StreamingPolicy};

use crate::fixtures::*;

/// A stream whose frames all keep the first frame's pad masks (a robot's cameras and prompt
/// padding do not change from frame to frame; the synthetic stream varies them, and a new
/// validity pattern is a new merged layout).
fn steady_stream<M: Dense>(model: &M, len: usize, seed: u64) -> Vec<StreamStep> {
    let mut steps = stream(model, len, seed);
    let (images, tokens) = (
        steps[0].frame.inputs.image_masks.clone(),
        steps[0].frame.inputs.token_masks.clone(),
    );
    for s in &mut steps {
        s.frame.inputs.image_masks.clone_from(&images);
        s.frame.inputs.token_masks.clone_from(&tokens);
    }
    steps
}

fn captured_equals_plain<M: Dense + 'static>(name: &str, model: Arc<M>, strategy: Strategy) {
    let n = 2;
    let cfg = config(model.as_ref(), n, 0).with_strategy(strategy);
    let plain = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let captured = StreamingPolicy::new(Arc::clone(&model), cfg.with_capture_loop(true)).unwrap();
    let steps = steady_stream(model.as_ref(), 3 * n + 2, 7);
    let mut previous: Option<Tensor<2>> = None;
    for (i, s) in steps.iter().enumerate() {
        plain.observe(s.frame.clone()).unwrap();
        captured.observe(s.frame.clone()).unwrap();
        let p = plain.act(s.state.as_ref(), s.noise.clone()).unwrap();
        let c = captured.act(s.state.as_ref(), s.noise.clone()).unwrap();
        assert_bitwise(
            &c.actions,
            &p.actions,
            &format!("{name} {strategy:?} chunk {i}: captured vs plain"),
        );
        // Fresh noise every chunk: a loop fed stale inputs would repeat the last chunk.
        if let Some(prev) = &previous {
            assert!(
                max_abs_diff(prev, &c.actions) > 0.0,
                "{name} chunk {i}: repeated"
            );
        }
        previous = Some(c.actions);
    }
    // Chunks 0..n-1 fill the window (a new layout each; chunk n - 1 is the full window's first,
    // plain); chunk n records, and it and every later one replay.
    let stats = captured.stats();
    assert_eq!(stats.loop_captures, 1, "{name}: one recording");
    assert_eq!(stats.loop_replays, (steps.len() - n) as u64, "{name}");
    assert_eq!(
        captured.loop_graph(),
        Some(false),
        "CPU: replays re-run the ops"
    );
    assert_eq!(plain.stats().loop_captures, 0);
    assert_eq!(plain.loop_graph(), None);
}

#[test]
fn captured_loop_is_bitwise_the_plain_loop() {
    let device = Device::flex();
    captured_equals_plain("pi0", load_pi("pi0", &device), Strategy::Reflex);
    captured_equals_plain("pi05", load_pi("pi05", &device), Strategy::Reflex);
    captured_equals_plain("smolvla", load_smolvla(&device), Strategy::Reflex);
    captured_equals_plain("pi0", load_pi("pi0", &device), Strategy::Standard);
    captured_equals_plain("pi0", load_pi("pi0", &device), Strategy::NaiveCache);
}

#[test]
fn a_new_layout_or_strategy_records_again() {
    let device = Device::flex();
    let model = load_pi("pi0", &device);
    let cfg = config(model.as_ref(), 1, 0).with_capture_loop(true);
    let p = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let steps = steady_stream(model.as_ref(), 8, 3);
    let act = |i: usize| {
        p.observe(steps[i].frame.clone()).unwrap();
        p.act(steps[i].state.as_ref(), steps[i].noise.clone())
            .unwrap()
    };
    act(0);
    act(1);
    assert_eq!(p.stats().loop_captures, 1);
    p.set_strategy(Strategy::NaiveCache).unwrap();
    act(2); // a new key: plain
    assert_eq!(p.stats().loop_captures, 1);
    act(3); // seen once: records
    assert_eq!(p.stats().loop_captures, 2);
    // A state of another length is another key.
    let short = steps[4].state.as_ref().map(|s| s.clone().narrow(0, 0, 3));
    p.observe(steps[4].frame.clone()).unwrap();
    p.act(short.as_ref(), steps[4].noise.clone()).unwrap();
    p.observe(steps[5].frame.clone()).unwrap();
    p.act(short.as_ref(), steps[5].noise.clone()).unwrap();
    assert_eq!(p.stats().loop_captures, 3);
    assert_eq!(p.stats().loop_replays, 3);
    // Another validity pattern is another layout: plain again.
    let mut frame = steps[6].frame.clone();
    let last = frame.inputs.token_masks.len() - 1;
    frame.inputs.token_masks[last] = !frame.inputs.token_masks[last];
    p.observe(frame).unwrap();
    p.act(short.as_ref(), steps[6].noise.clone()).unwrap();
    assert_eq!(p.stats().loop_replays, 3);
}

/// The tiny SmolVLA and two policies over it at window `n`: plain, and with the loop captured.
fn smolvla_plain_and_captured(
    n: usize,
) -> (
    Arc<SmolVlaModel>,
    StreamingPolicy<SmolVlaModel>,
    StreamingPolicy<SmolVlaModel>,
) {
    let model = load_smolvla(&Device::flex());
    let cfg = config(model.as_ref(), n, 0);
    let plain = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let captured = StreamingPolicy::new(Arc::clone(&model), cfg.with_capture_loop(true)).unwrap();
    (model, plain, captured)
}

/// SmolVLA's head rows run inside the recording, unchecked: its state is still checked every
/// chunk, before any replay. A NaN or too long state is the same typed error at every chunk,
/// recorded or not, and changes nothing (the next chunk replays and equals the plain policy's).
#[test]
fn a_bad_state_is_a_typed_error_at_every_chunk_even_replayed() {
    use reflex_models::ModelError;
    use reflex_models::streaming::StreamError;

    let n = 2;
    let (model, plain, captured) = smolvla_plain_and_captured(n);
    let steps = steady_stream(model.as_ref(), 3 * n + 2, 13);
    for (i, s) in steps.iter().enumerate() {
        plain.observe(s.frame.clone()).unwrap();
        captured.observe(s.frame.clone()).unwrap();
        let good = s.state.clone().unwrap();
        // One NaN among finite values.
        let rest = good.clone().narrow(0, 1, good.dims()[0] - 1);
        let nan = Tensor::cat(
            vec![good.clone().narrow(0, 0, 1).mul_scalar(f32::NAN), rest],
            0,
        );
        let long = Tensor::cat(vec![good.clone(); 5], 0);
        let before = captured.stats();
        assert!(
            matches!(
                captured.act(Some(&nan), s.noise.clone()),
                Err(StreamError::Model(ModelError::NonFinite(_)))
            ),
            "chunk {i}: NaN state"
        );
        assert!(
            matches!(
                captured.act(Some(&long), s.noise.clone()),
                Err(StreamError::Model(ModelError::Shape { .. }))
            ),
            "chunk {i}: long state"
        );
        assert_eq!(captured.stats(), before, "chunk {i}: nothing changed");
        let p = plain.act(Some(&good), s.noise.clone()).unwrap();
        let c = captured.act(Some(&good), s.noise.clone()).unwrap();
        assert_bitwise(
            &c.actions,
            &p.actions,
            &format!("chunk {i}: after the errors"),
        );
    }
    // The errors neither recorded nor replayed: chunk n records, it and every later one replay.
    let stats = captured.stats();
    assert_eq!(stats.loop_captures, 1);
    assert_eq!(stats.loop_replays, (steps.len() - n) as u64);
}

/// SmolVLA's head rows written before the loop and outside the recording
/// (`StreamConfig::head_in_loop` off, the A/B's earlier form) give the recorded loop's actions
/// bit for bit, chunk after chunk, and both record once.
#[test]
fn head_rows_outside_the_loop_give_the_same_actions() {
    let device = Device::flex();
    let model = load_smolvla(&device);
    let n = 2;
    let cfg = config(model.as_ref(), n, 0).with_capture_loop(true);
    let inside = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let outside = StreamingPolicy::new(Arc::clone(&model), cfg.with_head_in_loop(false)).unwrap();
    for (i, s) in steady_stream(model.as_ref(), 3 * n + 1, 17)
        .iter()
        .enumerate()
    {
        inside.observe(s.frame.clone()).unwrap();
        outside.observe(s.frame.clone()).unwrap();
        let a = inside.act(s.state.as_ref(), s.noise.clone()).unwrap();
        let b = outside.act(s.state.as_ref(), s.noise.clone()).unwrap();
        assert_bitwise(&b.actions, &a.actions, &format!("chunk {i}"));
    }
    assert_eq!(inside.stats().loop_captures, 1);
    assert_eq!(outside.stats().loop_captures, 1);
    // The two forms really ran: every chunk's head rows outside the loop, or none.
    assert_eq!(inside.stats().head_writes_outside, 0);
    assert_eq!(outside.stats().head_writes_outside, (3 * n + 1) as u64);
}

/// A state of another dtype (same length) records again rather than replaying into the
/// recorded input buffer, and its actions stay the plain policy's.
#[test]
fn a_state_of_another_dtype_records_again() {
    use burn::tensor::DType;

    let n = 2;
    let (model, plain, captured) = smolvla_plain_and_captured(n);
    let steps = steady_stream(model.as_ref(), 2 * n + 2, 19);
    for (i, s) in steps.iter().enumerate() {
        plain.observe(s.frame.clone()).unwrap();
        captured.observe(s.frame.clone()).unwrap();
        // The last chunk's state in f16, the others in f32.
        let state = s.state.clone().map(|t| {
            if i + 1 == steps.len() {
                t.cast(DType::F16)
            } else {
                t
            }
        });
        let before = captured.stats().loop_replays;
        let p = plain.act(state.as_ref(), s.noise.clone()).unwrap();
        let c = captured.act(state.as_ref(), s.noise.clone()).unwrap();
        assert_bitwise(&c.actions, &p.actions, &format!("chunk {i}"));
        if i + 1 == steps.len() {
            assert_eq!(
                captured.stats().loop_replays,
                before,
                "an f16 state: no replay"
            );
        }
    }
    assert_eq!(captured.stats().loop_captures, 1);
}

/// The captured frame encode (`StreamConfig::capture_observe`), with the loop captured too:
/// bitwise the plain policy at every chunk while the pixels change (an encode fed stale pixels
/// gives another frame's K/V, hence other actions), one recording, and every frame after the
/// first of its layout replayed.
fn captured_encode_equals_plain<M: Dense + 'static>(name: &str, model: Arc<M>) {
    let n = 2;
    let cfg = config(model.as_ref(), n, 0);
    let plain = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let captured = StreamingPolicy::new(
        Arc::clone(&model),
        cfg.with_capture_loop(true).with_capture_observe(true),
    )
    .unwrap();
    let steps = steady_stream(model.as_ref(), 3 * n + 2, 11);
    for (i, s) in steps.iter().enumerate() {
        plain.observe(s.frame.clone()).unwrap();
        captured.observe(s.frame.clone()).unwrap();
        let p = plain.act(s.state.as_ref(), s.noise.clone()).unwrap();
        let c = captured.act(s.state.as_ref(), s.noise.clone()).unwrap();
        assert_bitwise(
            &c.actions,
            &p.actions,
            &format!("{name} chunk {i}: captured encode vs plain"),
        );
    }
    let stats = captured.stats();
    assert_eq!(stats.encode_captures, 1, "{name}: one recording");
    assert_eq!(stats.encode_replays, (steps.len() - 1) as u64, "{name}");
    assert_eq!(stats.frame_encodes, steps.len() as u64, "{name}");
    assert_eq!(
        captured.encode_graph(),
        Some(false),
        "CPU: replays re-run the ops"
    );
    assert_eq!(plain.stats().encode_captures, 0);
    assert_eq!(plain.encode_graph(), None);
}

#[test]
fn captured_encode_is_bitwise_the_plain_encode() {
    let device = Device::flex();
    captured_encode_equals_plain("pi0", load_pi("pi0", &device));
    captured_encode_equals_plain("pi05", load_pi("pi05", &device));
    captured_encode_equals_plain("smolvla", load_smolvla(&device));
}

#[test]
fn a_new_frame_layout_records_the_encode_again() {
    let device = Device::flex();
    let model = load_pi("pi0", &device);
    let cfg = config(model.as_ref(), 1, 0).with_capture_observe(true);
    let p = StreamingPolicy::new(Arc::clone(&model), cfg).unwrap();
    let steps = steady_stream(model.as_ref(), 6, 5);
    p.observe(steps[0].frame.clone()).unwrap(); // first of its layout: plain
    p.observe(steps[1].frame.clone()).unwrap(); // second: records
    p.observe(steps[2].frame.clone()).unwrap(); // replays
    assert_eq!(
        (p.stats().encode_captures, p.stats().encode_replays),
        (1, 2)
    );
    // Another token mask is another layout: plain, then recorded again.
    let flip = |i: usize| {
        let mut f = steps[i].frame.clone();
        let last = f.inputs.token_masks.len() - 1;
        f.inputs.token_masks[last] = !f.inputs.token_masks[last];
        f
    };
    p.observe(flip(3)).unwrap();
    assert_eq!(
        (p.stats().encode_captures, p.stats().encode_replays),
        (1, 2)
    );
    p.observe(flip(4)).unwrap();
    assert_eq!(
        (p.stats().encode_captures, p.stats().encode_replays),
        (2, 3)
    );
    // NaiveCache encodes on observe too and shares the recording.
    p.set_strategy(Strategy::NaiveCache).unwrap();
    p.observe(flip(5)).unwrap();
    assert_eq!(
        (p.stats().encode_captures, p.stats().encode_replays),
        (2, 4)
    );
    // Standard stores frames only.
    p.set_strategy(Strategy::Standard).unwrap();
    p.observe(flip(5)).unwrap();
    assert_eq!(p.stats().encode_replays, 4);
}
