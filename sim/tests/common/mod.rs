//! What the bridge's tests share.

use std::path::{Path, PathBuf};

/// `ADVEX_PYTHON`, else the workspace's `.venv/bin/python`; it must exist (`group` names the
/// `scripts/python-env.sh` group that installs what the test needs).
pub fn python(group: &str) -> PathBuf {
    let python = match std::env::var_os("ADVEX_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    };
    assert!(
        python.exists(),
        "{} does not exist: create the project's Python environment with `bash scripts/python-env.sh {group}`",
        python.display()
    );
    python
}
