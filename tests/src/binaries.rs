//! Finding the workspace's binaries (built beside the test executable, or built on demand).

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The `grl-server` binary of this build (see the crate docs); built on first use if missing.
///
/// # Panics
///
/// If the binary is missing and cannot be built.
pub fn server_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Some(bin) = std::env::var_os("GRL_SERVER_BIN") {
            let bin = PathBuf::from(bin);
            assert!(bin.is_file(), "GRL_SERVER_BIN={} is not a file", bin.display());
            return bin;
        }
        locate_or_build("grl-server", "grl-server")
    })
    .clone()
}

/// The `grl` binary of this build (the experiments' command line: `load`, `run`, …;
/// found or built as [`server_binary`]).
pub fn grl_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-experiments", "grl")).clone()
}

/// The `tm-emulator` binary of this build (found or built as [`server_binary`]).
pub fn emulator_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-robot-bridge", "tm-emulator")).clone()
}

/// The `grl-robot-bridge` binary of this build (found or built as [`server_binary`]).
pub fn bridge_binary() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| locate_or_build("grl-robot-bridge", "grl-robot-bridge")).clone()
}

/// Binary `name` of workspace package `package`, next to the test executable, built with
/// cargo when it is missing.
fn locate_or_build(package: &str, name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable's path");
    let mut dir = exe.parent().expect("the test executable's directory").to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let bin = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    if bin.is_file() {
        return bin;
    }
    // `target/debug` holds the dev and test profiles (`cargo test` uses test), `target/release`
    // release and bench, and a custom profile has its own directory.
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") | None => "test",
        Some(other) => other,
    };
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| OsString::from(env!("CARGO")));
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let build = format!("cargo build -p {package} --bin {name} --profile {profile}");
    eprintln!("grl-tests: {} is missing; running `{build}`", bin.display());
    // The target dir of this executable (`CARGO_TARGET_DIR` when set), so that the binary lands
    // where it is looked for.
    let target_dir = dir.parent().unwrap_or(&dir);
    let status = Command::new(&cargo)
        .args(["build", "-p", package, "--bin", name, "--profile", profile, "--target-dir"])
        .arg(target_dir)
        .current_dir(&workspace)
        .status()
        .unwrap_or_else(|e| panic!("cannot run `{build}` ({}): {e}", Path::new(&cargo).display()));
    assert!(
        status.success() && bin.is_file(),
        "the {name} binary is missing at {} and `{build}` did not make it ({status}); run \
         `cargo build -p {package} --bin {name}` (or `cargo test --workspace`) first",
        bin.display()
    );
    bin
}
