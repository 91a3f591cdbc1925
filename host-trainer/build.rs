//! Records the commit the trainer is built from, for the provenance line of its reports.
//!
//! `ADVEX_COMMIT` is the short hash of `HEAD`, with `-modified` when tracked files differ from it,
//! or `unknown` outside a git checkout (a source tarball): a report never claims a commit it was
//! not built from.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn main() {
    // Re-run when the checked-out commit, the index or any workspace source changes.
    for path in ["../.git/HEAD", "../.git/index", "src", "../sim/src", "../shared-model/src", "../firmware-shield/src"]
    {
        println!("cargo:rerun-if-changed={path}");
    }
    let commit = match git(&["rev-parse", "--short=7", "HEAD"]) {
        Some(hash) if !hash.is_empty() => {
            let modified = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if modified { format!("{hash}-modified") } else { hash }
        }
        _ => "unknown".to_owned(),
    };
    println!("cargo:rustc-env=ADVEX_COMMIT={commit}");
}
