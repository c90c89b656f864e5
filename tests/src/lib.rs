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
