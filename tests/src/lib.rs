//! Helpers for the multi-process integration tests in `tests/tests/`: they start the real
//! DVAC-rs binaries as child processes, the way users start them. This crate owns no product
//! code.

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

/// Path of the workspace binary `name` in the target directory of the running test
/// (`target/<profile>/<name>`). The first call of each test process runs
/// `cargo build --workspace --bins` for the same profile (a no-op when nothing changed), so that
/// tests never start a stale binary, whether run by `make test` or a bare `cargo test`.
///
/// # Panics
/// When the binaries cannot be built or `name` is not among them: no test can go on without it.
pub fn binary(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let dir = BUILT.get_or_init(build_binaries).as_ref().unwrap_or_else(|e| panic!("{e}"));
    let path = dir.join(name);
    assert!(path.is_file(), "{} is not a workspace binary", path.display());
    path
}

fn build_binaries() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("the test binary has no path: {e}"))?;
    // target/<profile-dir>/deps/<test> -> target/<profile-dir>
    let dir =
        exe.parent().and_then(|deps| deps.parent()).ok_or("test binaries live in target/<profile>/deps")?.to_path_buf();
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => "dev".to_owned(),
        Some(other) => other.to_owned(),
        None => return Err(format!("no profile directory in {}", dir.display())),
    };
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let status = Command::new(cargo)
        .args(["build", "--quiet", "--workspace", "--bins", "--profile", &profile])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .status()
        .map_err(|e| format!("cannot run cargo: {e}"))?;
    if !status.success() {
        return Err(format!("`cargo build --workspace --bins --profile {profile}` failed"));
    }
    Ok(dir)
}

/// Parses every line of `text` as JSON, panicking with the offending line.
pub fn json_lines(text: &str) -> Vec<serde_json::Value> {
    text.lines()
        .filter(|l| l.trim_start().starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}
