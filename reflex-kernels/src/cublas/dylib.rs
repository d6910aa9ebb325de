#![cfg_attr(not(feature = "cuda"), allow(dead_code))]

//! Finding a CUDA library at run time. cuBLASLt and CUPTI are optional: the CUDA toolkit, the
//! driver's loader path or a PyTorch install (its `nvidia/*/lib` wheels) may each hold them, and
//! neither is needed to build.

use std::path::{Path, PathBuf};

/// Directories searched after the loader's own path, as patterns where a `*` component matches
/// any entry (sorted, newest version last, then tried newest first).
const DIRS: &[&str] = &[
    "/usr/local/cuda/lib64",
    "/usr/local/cuda/extras/CUPTI/lib64",
    "/usr/local/cuda-*/lib64",
    "/usr/local/cuda-*/targets/x86_64-linux/lib",
    "/usr/local/cuda-*/extras/CUPTI/lib64",
    "/usr/lib/x86_64-linux-gnu",
    "/usr/local/lib/python3*/dist-packages/nvidia/*/lib",
    "/usr/local/lib/python3*/site-packages/nvidia/*/lib",
    "/usr/lib/python3*/dist-packages/nvidia/*/lib",
    "/usr/lib/python3/dist-packages/nvidia/*/lib",
];

/// Every existing path a `*`-pattern names, components matched left to right (`*` matches any
/// entry whose name has the literal parts before and after it).
pub(crate) fn expand(pattern: &str) -> Vec<PathBuf> {
    let mut found = vec![PathBuf::from("/")];
    for part in Path::new(pattern).components().skip(1) {
        let part = part.as_os_str().to_string_lossy();
        let mut next = Vec::new();
        for dir in &found {
            match part.split_once('*') {
                None => {
                    let p = dir.join(part.as_ref());
                    if p.exists() {
                        next.push(p);
                    }
                }
                Some((pre, post)) => {
                    let Ok(entries) = std::fs::read_dir(dir) else {
                        continue;
                    };
                    let mut names: Vec<String> = entries
                        .filter_map(|e| e.ok())
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .filter(|n| {
                            n.len() >= pre.len() + post.len()
                                && n.starts_with(pre)
                                && n.ends_with(post)
                        })
                        .collect();
                    names.sort();
                    next.extend(names.into_iter().map(|n| dir.join(n)));
                }
            }
        }
        found = next;
    }
    found
}

/// The candidates for a library, in the order they are tried: `env` (a file path) when set, the
/// bare `names` (the loader's path), then each name in [`DIRS`], newest directory first.
pub(crate) fn candidates(env: &str, names: &[&str]) -> Vec<PathBuf> {
    candidates_after(std::env::var_os(env).map(PathBuf::from), names)
}

/// [`candidates`] with the environment's path given.
fn candidates_after(first: Option<PathBuf>, names: &[&str]) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = first.into_iter().collect();
    out.extend(names.iter().map(PathBuf::from));
    for dir in DIRS {
        for d in expand(dir).into_iter().rev() {
            out.extend(names.iter().map(|n| d.join(n)).filter(|p| p.exists()));
        }
    }
    out
}

/// The first candidate that loads, and its path.
#[cfg(feature = "cuda")]
#[allow(unsafe_code)] // loading a shared library
pub(crate) fn open(env: &str, names: &[&str]) -> Option<(libloading::Library, PathBuf)> {
    candidates(env, names).into_iter().find_map(|p| {
        // SAFETY: loading runs the library's initialisers; these are NVIDIA's own CUDA libraries.
        unsafe { libloading::Library::new(&p) }.ok().map(|l| (l, p))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expand_matches_star_components_in_order() {
        let root = std::env::temp_dir().join(format!("reflex-dylib-{}", std::process::id()));
        for d in [
            "cuda-12.8/lib64",
            "cuda-13.0/lib64",
            "cuda-13.0/bin",
            "other/lib64",
        ] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        let got = expand(&format!("{}/cuda-*/lib64", root.display()));
        let want = vec![root.join("cuda-12.8/lib64"), root.join("cuda-13.0/lib64")];
        assert_eq!(got, want);
        assert!(expand(&format!("{}/none-*/lib64", root.display())).is_empty());
        assert_eq!(
            expand(&format!("{}/other/lib64", root.display())),
            vec![root.join("other/lib64")]
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn env_path_comes_first_then_bare_names() {
        let c = candidates_after(Some("/x/libfoo.so.1".into()), &["libfoo.so.1", "libfoo.so"]);
        assert_eq!(c[0], PathBuf::from("/x/libfoo.so.1"));
        assert_eq!(c[1], PathBuf::from("libfoo.so.1"));
        assert_eq!(c[2], PathBuf::from("libfoo.so"));
    }
}
