//! Third-party Python clients for the end-to-end tests (issue 20): a virtual
//! environment with the pinned packages of `tests/python/requirements.txt`
//! (openapi-spec-validator, schemathesis, openapi-python-client, the
//! Prometheus client's parsers, tifffile, ome-types), made once under the
//! target directory with Debian's `/usr/bin/python3 -m venv` (python3.11-venv,
//! on a new machine) and `pip`.
//!
//! The environment is made in place (a virtual environment cannot be moved:
//! its scripts name their interpreter by absolute path) and marked complete
//! last; one left half-made by an interrupted run is removed and made again.
//! It is keyed by a hash of the requirements, so editing them makes a new one.
//!
//! Without a network (or a `python3` with `venv`) the tests that need it
//! print a loud SKIPPED line and pass, unless `LAMINA_REQUIRE_TEST_TOOLS` is
//! set (`scripts/test` sets it): then they fail.

use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

const REQUIREMENTS: &str = include_str!("../python/requirements.txt");

/// The environment's interpreter, or `None` after printing why `test` is
/// skipped.
pub fn python(test: &str) -> Option<PathBuf> {
    static VENV: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match VENV.get_or_init(make_venv) {
        Ok(python) => Some(python.clone()),
        Err(why) => {
            assert!(
                std::env::var_os("LAMINA_REQUIRE_TEST_TOOLS").is_none(),
                "{test}: the Python test tools could not be installed, and \
                 LAMINA_REQUIRE_TEST_TOOLS (set by scripts/test) says the tests need them: {why}"
            );
            eprintln!("\n*** SKIPPED {test}: the Python test tools: {why} ***\n");
            None
        }
    }
}

fn make_venv() -> Result<PathBuf, String> {
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    REQUIREMENTS.hash(&mut hasher);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("python-tools-{:016x}", hasher.finish()));
    let python = dir.join("bin/python");
    let complete = dir.join(".complete");
    if complete.exists() {
        return Ok(python);
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| format!("removing {}: {e}", dir.display()))?;
    }
    let requirements = dir.with_extension("requirements.txt");
    std::fs::write(&requirements, REQUIREMENTS).map_err(|e| e.to_string())?;
    checked(
        Command::new("/usr/bin/python3")
            .args(["-m", "venv"])
            .arg(&dir),
        "/usr/bin/python3 -m venv",
    )?;
    checked(
        Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "--no-input",
                "-r",
            ])
            .arg(&requirements),
        "pip install -r tests/python/requirements.txt",
    )?;
    std::fs::write(&complete, "").map_err(|e| e.to_string())?;
    Ok(python)
}

fn checked(cmd: &mut Command, what: &str) -> Result<Output, String> {
    let out = cmd.output().map_err(|e| format!("{what}: {e}"))?;
    if out.status.success() {
        Ok(out)
    } else {
        Err(format!(
            "{what} exited {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ))
    }
}

/// Runs `python -c script args…` and insists that it succeeds; returns its
/// stdout.
pub fn run(python: &Path, script: &str, args: &[&str]) -> String {
    let out = Command::new(python)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("the venv's python runs");
    assert!(
        out.status.success(),
        "python failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("UTF-8 stdout")
}

/// The venv's directory of scripts (`schemathesis`, `openapi-python-client`).
pub fn bin_dir(python: &Path) -> PathBuf {
    python.parent().expect("bin/python").to_path_buf()
}
