//! `reflex` usage: help everywhere (with the exit-code table), version, usage errors exit 2.

mod cli_common;

use cli_common::reflex;
use reflex_cli::Exit;

#[test]
fn help_is_everywhere_and_documents_exit_codes() {
    let r = reflex(&["--help"]);
    assert_eq!(r.exit, Exit::Ok, "{}", r.all());
    for cmd in ["convert", "inspect", "infer", "parity", "run", "bench"] {
        assert!(r.out.contains(cmd), "{cmd} not in\n{}", r.out);
        let h = reflex(&[cmd, "--help"]);
        assert_eq!(h.exit, Exit::Ok, "{cmd}: {}", h.all());
        assert!(h.out.contains("Exit codes:"), "{cmd}: {}", h.out);
        assert!(h.out.contains("Usage: reflex"), "{cmd}: {}", h.out);
    }
    assert!(r.out.contains("3  checkpoint problem"), "{}", r.out);
    let v = reflex(&["--version"]);
    assert_eq!(v.exit, Exit::Ok);
    assert!(v.out.starts_with("reflex "), "{}", v.out);
}

#[test]
fn usage_errors_exit_2_on_stderr() {
    for args in [
        vec![],
        vec!["frobnicate"],
        vec!["convert"],
        vec!["inspect", "--no-such-flag"],
        vec!["bench", "--chunks", "many"],
        // The profiler range is for CUDA only: refused before anything loads.
        vec!["bench", "--profile-chunk", "--device", "cpu"],
        // The attention planner's knob takes 1..=16 resident CTAs.
        vec!["bench", "--attn-ctas-per-sm", "0"],
        vec!["bench", "--attn-ctas-per-sm", "17"],
    ] {
        let r = reflex(&args);
        assert_eq!(r.exit, Exit::Usage, "{args:?}: {}", r.all());
        assert!(r.out.is_empty(), "{args:?}: {}", r.out);
        assert!(!r.err.is_empty(), "{args:?}");
    }
}
