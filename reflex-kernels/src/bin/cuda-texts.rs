//! Writes the hand-written CUDA texts (`src/kernels/*_tc.cu`) with the `#define`s of the plans
//! the models run (Pi0's expert and prefix GEMMs, the loop's attention at N = 1 and N = 10 with
//! each variant, SigLIP's double-buffered in f16, the expert's fused MLP, the loop's L2 prefetch), one `.cu` file per
//! case, for `bench/gpu/check_cuda.py` to compile with NVRTC and ptxas where there is no GPU.
//! Needs no `cuda` feature: the plans are pure bookkeeping. Built with it, it also writes cubecl
//! kernels' CUDA C++ (`cubecl_*.cu`, made without a device: `kernels::merge::cuda_sources`).
//!
//! Usage: `cuda-texts DIR`

use std::path::PathBuf;

use reflex_kernels::GluActivation;
use reflex_kernels::PrefetchPlan;
use reflex_kernels::mlp_plan::{MLP_CTAS_PER_SM, MlpPrefetch, TcMlpPlan};
use reflex_kernels::tc_plan::{
    ATTN_CTAS_PER_SM, ATTN_MIN_KEYS_PER_SPLIT, TcAttentionPlan, TcGemmPlan,
};

const COMMON: &str = include_str!("../kernels/tc_common.cuh");
const GEMM: &str = include_str!("../kernels/gemm_tc.cu");
const ATTENTION: &str = include_str!("../kernels/attention_tc.cu");
const PREFETCH: &str = include_str!("../kernels/prefetch_l2.cu");
const MLP: &str = include_str!("../kernels/mlp_tc.cu");
/// An H100's multiprocessors: the plans' splits depend on it, the texts' validity does not.
const SMS: usize = 132;

fn gemm(name: &str, [m, n, k]: [usize; 3], bias: bool, f16: bool) -> (String, String) {
    let plan = TcGemmPlan::new([m, n, k], k, n, bias, f16, SMS).expect("a GEMM plan");
    (name.to_string(), plan.defines() + COMMON + GEMM)
}

/// A GEMM with its splits summed in a cluster, its GLU fused, `ctas` CTAs per multiprocessor
/// aimed at.
fn gemm_cluster(
    name: &str,
    [m, n, k]: [usize; 3],
    bias: bool,
    glu: Option<GluActivation>,
    ctas: usize,
) -> (String, String) {
    let plan = TcGemmPlan::new([m, n, k], k, n, bias, false, SMS * ctas)
        .expect("a GEMM plan")
        .with_cluster(true);
    let plan = match glu {
        Some(act) => plan.with_glu(act).expect("a GLU plan"),
        None => plan,
    };
    (name.to_string(), plan.defines() + COMMON + GEMM)
}

/// The loop's attention (`TcAttentionPlan::pi0_expert`) with the kernel's variant switches; the
/// 16-bit-partial variants (the default's) with the combine over lanes (8 at N=10; N=1's 8
/// splits keep one), the others with one lane per output, so both combines compile.
fn pi0_attention(tk: usize, part16: bool, chains4: bool, db: bool) -> TcAttentionPlan {
    TcAttentionPlan::pi0_expert(tk, SMS * ATTN_CTAS_PER_SM)
        .with_part16(part16)
        .with_chains4(chains4)
        .with_double_buffer(db)
        .with_combine_lanes(part16)
}

fn main() {
    let dir = PathBuf::from(std::env::args().nth(1).expect("usage: cuda-texts DIR"));
    std::fs::create_dir_all(&dir).expect("create the output directory");
    let mut cases = vec![
        gemm("gemm_expert_down", [51, 1024, 4096], false, false),
        gemm("gemm_expert_gate_up", [51, 8192, 1024], false, false),
        gemm("gemm_prefix_gate_up", [560, 32768, 2048], false, false),
        gemm("gemm_siglip_fc1_bias_f16", [512, 4304, 1152], true, true),
        gemm_cluster("gemm_expert_down_cluster", [51, 1024, 4096], false, None, 1),
        gemm_cluster(
            "gemm_expert_qkv_cluster_bias",
            [51, 2560, 1024],
            true,
            None,
            1,
        ),
        gemm_cluster(
            "gemm_expert_gate_up_glu",
            [51, 8192, 1024],
            false,
            Some(GluActivation::GeluTanh),
            1,
        ),
        gemm_cluster(
            "gemm_expert_gate_up_glu_cluster2",
            [51, 8192, 1024],
            true,
            Some(GluActivation::Silu),
            2,
        ),
    ];
    for (tk, n) in [(611, "n1"), (5651, "n10")] {
        for (part16, chains4, db, v) in [
            (false, false, false, ""),
            (true, false, false, "_p16"),
            (false, true, false, "_c4"),
            (true, true, false, "_c4p16"),
            (false, false, true, "_db"),
            (true, false, true, "_dbp16"),
        ] {
            let plan = pi0_attention(tk, part16, chains4, db);
            cases.push((
                format!("attention_{n}{v}"),
                plan.defines() + COMMON + ATTENTION,
            ));
        }
        // With the K/V prefetch, and with the mask a tile ahead (the default), on both kernels;
        // the default with the next tile's copies issued before S.
        for (db, pf, early, v) in [
            (false, true, false, "_p16pf"),
            (true, true, false, "_dbp16pf"),
            (false, false, false, "_p16mla"),
            (true, false, false, "_dbp16mla"),
            (true, false, true, "_dbp16mlaearly"),
            (true, false, false, "_dbp16mlahs"),
        ] {
            let plan = pi0_attention(tk, true, false, db)
                .with_kv_prefetch(pf)
                .with_mask_lookahead(!pf)
                .with_kv_early(early)
                .with_head_split(v.ends_with("hs"), SMS * 3);
            cases.push((
                format!("attention_{n}{v}"),
                plan.defines() + COMMON + ATTENTION,
            ));
        }
    }
    // SigLIP's encoder attention (head dim 72, padded; no mask, no split) in f16.
    let s = [256 * 16 * 72, 16 * 72, 72];
    let siglip = TcAttentionPlan::new(
        [2, 256, 256, 16, 16, 72],
        [s, s, s],
        None,
        true,
        SMS * ATTN_CTAS_PER_SM,
        ATTN_MIN_KEYS_PER_SPLIT,
    )
    .expect("SigLIP's attention plan")
    .with_double_buffer(true);
    cases.push((
        "attention_siglip_f16".into(),
        siglip.defines() + COMMON + ATTENTION,
    ));
    // The fused MLP of Pi0's expert (each way of asking L2 for its weights), and a SiLU one of one split in
    // f16 (a wider model: the down GEMM needs no split).
    let mlp = TcMlpPlan::pi0_expert(SMS, MLP_CTAS_PER_SM);
    cases.push(("mlp_expert".into(), mlp.defines() + COMMON + MLP));
    for (pf, v) in [
        (MlpPrefetch::Bulk, "bulk"),
        (MlpPrefetch::Lines, "lines"),
        (MlpPrefetch::Whole, "whole"),
        (MlpPrefetch::Down, "down"),
    ] {
        cases.push((
            format!("mlp_expert_pf{v}"),
            mlp.with_prefetch(pf).defines() + COMMON + MLP,
        ));
    }
    let wide = |n: usize, k: usize| TcGemmPlan::new([50, n, k], k, n, false, true, SMS);
    let wide = TcMlpPlan::new(
        &wide(8192, 8192).expect("a GEMM plan"),
        &wide(8192, 4096).expect("a GEMM plan"),
        GluActivation::Silu,
        SMS * MLP_CTAS_PER_SM,
    )
    .expect("a one-split MLP plan");
    cases.push(("mlp_wide_silu_f16".into(), wide.defines() + COMMON + MLP));
    // The loop's L2 prefetch after a QKV projection: o_proj, gate/up, down, the next QKV.
    let prefetch = PrefetchPlan::new([4_194_304, 16_777_216, 8_388_608, 5_242_880])
        .expect("the expert layer's prefetch plan");
    cases.push(("prefetch_l2_expert".into(), prefetch.defines() + PREFETCH));
    // Built with `cuda`: the cubecl kernels' CUDA C++ too, as cubecl makes it for an sm_90
    // device (they include CUDA's headers: check_cuda.py --cubecl).
    #[cfg(feature = "cuda")]
    cases.extend(
        reflex_kernels::kernels::merge::cuda_sources(4)
            .into_iter()
            .map(|(name, text)| (format!("cubecl_{name}"), text)),
    );
    for (name, text) in &cases {
        std::fs::write(dir.join(format!("{name}.cu")), text).expect("write a text");
    }
    println!("{} texts in {}", cases.len(), dir.display());
}
