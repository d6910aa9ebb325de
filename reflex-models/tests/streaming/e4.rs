//! E4: the naive cache (D's K/V of the first denoising step reused by every later step) is
//! measurably wrong; Reflex is exact. The paper's cache-ablation table, per model.

use std::sync::Arc;

use reflex_models::streaming::{AblationTable, Strategy, ablation};

use crate::fixtures::*;

/// Naive's MSE against the oracle must exceed the model's threshold, one tenth of what these
/// tiny fixtures give (N = 3, L = 4, 7 chunks, 10 steps; flex and ndarray agree to 6 digits):
/// PI0 3.91e-2, PI0.5 2.61e-4, SmolVLA 1.07e-2 (the printed tables). PI0.5's is the smallest:
/// its timestep reaches the action tokens' K/V only through the adaptive norms. The same table is
/// in the `reflex_models::streaming` module docs; [`documented`] checks its Naive cells.
const PI0_NAIVE_MSE_MIN: f64 = 3.9e-3;
const PI05_NAIVE_MSE_MIN: f64 = 2.6e-5;
const SMOLVLA_NAIVE_MSE_MIN: f64 = 1.0e-3;

/// The streaming module's source, whose docs carry the E4 table.
const MODULE_DOCS: &str = include_str!("../../src/streaming/mod.rs");

/// The docs' E4 cell of row `row` in `model`'s column (PI0, PI0.5, SmolVLA).
fn documented(row: &str, model: &str) -> Option<String> {
    let column = ["pi0", "pi05", "smolvla"]
        .iter()
        .position(|m| *m == model)?;
    let line = MODULE_DOCS
        .lines()
        .find(|l| l.starts_with(&format!("//! | {row} |")))?;
    let cells: Vec<&str> = line["//! | ".len()..].split(" | ").collect();
    cells
        .get(1 + column)
        .map(|c| c.trim_end_matches(" |").to_string())
}

fn e4_model<M: Dense + 'static>(
    naive_mse_min: f64,
    load: impl Fn(&burn::prelude::Device) -> Arc<M>,
) -> Vec<AblationTable> {
    let (n, l) = (3usize, 4usize);
    let mut tables = Vec::new();
    for (dev, device) in devices() {
        let model = load(&device);
        let (tokens, masks) = instruction(model.as_ref(), l);
        let cfg = config(model.as_ref(), n, l);
        let steps = stream(model.as_ref(), 2 * n + 1, 4242);
        let table = ablation(Arc::clone(&model), cfg, (&tokens, &masks), &steps).unwrap();
        println!("[{dev}] {}", table.markdown());
        println!("{}", serde_json::to_string(&table).unwrap());
        let row = |s| table.row(s).unwrap();
        assert_eq!(row(Strategy::Standard).mse, 0.0);
        assert_eq!(row(Strategy::Reflex).mse, 0.0, "Reflex is exact");
        assert_eq!(row(Strategy::Reflex).max_abs_diff, 0.0);
        assert!(
            row(Strategy::NaiveCache).mse > naive_mse_min,
            "[{dev}] {}: Naive MSE {:e} not above {naive_mse_min:e}",
            table.model,
            row(Strategy::NaiveCache).mse
        );
        let naive = row(Strategy::NaiveCache);
        for (doc_row, cell) in [
            ("NaiveCache", format!("{:.2e}", naive.mse)),
            (
                "NaiveCache max \\|Δ\\|",
                format!("{:.3e}", naive.max_abs_diff),
            ),
        ] {
            assert_eq!(
                documented(doc_row, table.model),
                Some(cell),
                "[{dev}] {}: the module docs' E4 row {doc_row:?}",
                table.model
            );
        }
        tables.push(table);
    }
    tables
}

#[test]
fn e4_pi0() {
    e4_model(PI0_NAIVE_MSE_MIN, |d| load_pi("pi0", d));
}

#[test]
fn e4_pi05() {
    e4_model(PI05_NAIVE_MSE_MIN, |d| load_pi("pi05", d));
}

#[test]
fn e4_smolvla() {
    e4_model(SMOLVLA_NAIVE_MSE_MIN, load_smolvla);
}
