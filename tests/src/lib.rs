//! Cross-crate integration tests; see the files under `tests/tests/`. This library only finds the
//! `cogmap` executable that the multi-process tests start.

use std::path::PathBuf;

/// The `cogmap` executable of this build: `target/PROFILE/cogmap`, beside the `deps/` folder that
/// holds the running test. `cargo nextest run --workspace` (or `cargo build -p cogmap` first)
/// builds it; a missing one fails the test with that advice.
pub fn cogmap_exe() -> PathBuf {
    let test = std::env::current_exe().unwrap_or_default();
    let dir = test.parent().and_then(|deps| deps.parent()).map(PathBuf::from).unwrap_or_default();
    let exe = dir.join(format!("cogmap{}", std::env::consts::EXE_SUFFIX));
    assert!(
        exe.is_file(),
        "{} is missing: run the tests with `cargo nextest run --workspace`, or `cargo build -p cogmap` first",
        exe.display()
    );
    exe
}

/// Every file of a directory with its bytes, sorted by name (to compare two outputs byte for byte).
pub fn dir_files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|e| {
            let e = e.unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()));
            let bytes = std::fs::read(e.path()).unwrap_or_else(|err| panic!("reading {}: {err}", e.path().display()));
            (e.file_name().to_string_lossy().into_owned(), bytes)
        })
        .collect();
    v.sort();
    v
}
