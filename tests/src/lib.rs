//! What the end-to-end tests share: the real `matchingd` binary, built for them.
//!
//! A test in another package gets no `CARGO_BIN_EXE_matchingd`, so the binary is built here
//! with the cargo that runs the tests (`cargo build -p matchingd --bin matchingd`, a no-op when
//! it is current) and found from cargo's JSON messages.

use std::{
    path::{Path, PathBuf},
    process::Command,
    sync::OnceLock,
};

/// Builds (once per test process) and returns the path of the `matchingd` binary in the
/// workspace's target folder, in the profile the tests were built with.
///
/// # Panics
///
/// When cargo cannot build it: an end-to-end test cannot run without the binary, and cargo's
/// own error is in the message.
#[allow(clippy::panic)] // a test helper: no binary, no test
pub fn matchingd() -> &'static Path {
    static BINARY: OnceLock<PathBuf> = OnceLock::new();
    BINARY.get_or_init(|| build("matchingd").unwrap_or_else(|e| panic!("{e}")))
}

/// Builds package `package`'s binary of the same name; its path.
fn build(package: &str) -> Result<PathBuf, String> {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut command = Command::new(cargo);
    command
        .args(["build", "--quiet", "--message-format=json", "-p", package])
        .args(["--bin", package])
        .current_dir(env!("CARGO_MANIFEST_DIR"));
    if !cfg!(debug_assertions) {
        command.arg("--release");
    }
    let output = command
        .output()
        .map_err(|e| format!("running cargo build -p {package}: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "cargo build -p {package} failed:\n{}",
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == package)
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .ok_or_else(|| format!("cargo build -p {package} named no executable"))
}
