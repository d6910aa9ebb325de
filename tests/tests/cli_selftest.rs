//! `reflex selftest` on the CPU: the ndarray backend against the flex f32 oracle passes at the
//! default tolerance and fails at tolerance 0 (the two backends round differently), so the
//! check is live; bad flags are usage errors.

mod cli_common;

use cli_common::reflex;
use reflex_cli::Exit;

const ARCHS: &str = "tiny-pi0,tiny-pi05,tiny-smolvla";

#[test]
fn ndarray_passes_against_the_flex_oracle_and_a_zero_tolerance_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("selftest.json");
    let args = [
        "selftest", "--device", "ndarray", "--archs", ARCHS, "--dtypes", "f32",
    ];
    let mut ok: Vec<&std::ffi::OsStr> = args.iter().map(std::ffi::OsStr::new).collect();
    ok.extend(["--json".as_ref(), json.as_os_str()]);
    let r = reflex(&ok);
    assert_eq!(r.exit, Exit::Ok, "{}", r.all());
    assert!(r.out.contains("| tiny-smolvla | f32 |"), "{}", r.out);
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 3);
    for row in rows {
        assert_eq!(row["pass"], true);
        // On a CPU backend Reflex equals Standard bitwise.
        assert_eq!(row["stream_rel"], 0.0, "{row}");
        // ndarray cannot record the loop (it never reports a buffer unique): no replays.
        assert_eq!(row["capture_rel"], 0.0, "{row}");
        assert_eq!(row["capture_replays"], 0, "{row}");
    }
    let mut strict: Vec<&str> = args.to_vec();
    strict.extend(["--tol-f32", "0"]);
    let r = reflex(&strict);
    assert_eq!(r.exit, Exit::Failure, "{}", r.all());
    assert!(r.err.contains("over tolerance"), "{}", r.err);
}

#[test]
fn bad_selftest_flags_are_usage_errors() {
    for bad in [
        vec!["selftest", "--archs", "gemma", "--device", "cpu"],
        vec!["selftest", "--device", "cuda"],
        vec!["selftest", "--dtypes", "f64"],
    ] {
        let r = reflex(&bad);
        assert_eq!(r.exit, Exit::Usage, "{bad:?}: {}", r.all());
    }
}

#[test]
fn no_capture_runs_the_third_stream_plain_and_expects_no_replays() {
    let tmp = tempfile::tempdir().unwrap();
    let replays = |extra: &[&str]| {
        let json = tmp.path().join("selftest.json");
        let mut args: Vec<&std::ffi::OsStr> = [
            "selftest", "--device", "cpu", "--archs", "tiny-pi0", "--dtypes", "f32",
        ]
        .iter()
        .chain(extra)
        .map(std::ffi::OsStr::new)
        .collect();
        args.extend(["--json".as_ref(), json.as_os_str()]);
        let r = reflex(&args);
        assert_eq!(r.exit, Exit::Ok, "{}", r.all());
        // The phase notes say how far each chunk got.
        assert!(r.err.contains("chunk 6: observed"), "{}", r.err);
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let row = &rows.as_array().unwrap()[0];
        assert_eq!(row["pass"], true, "{row}");
        (
            row["capture_replays"].clone(),
            row["encode_replays"].clone(),
        )
    };
    // flex re-runs a recorded closure as its "graph": the loop and encode replay by default.
    assert_eq!(replays(&[]), (5.into(), 6.into()));
    assert_eq!(replays(&["--no-capture"]), (0.into(), 0.into()));
}
