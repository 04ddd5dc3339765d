//! Records the git commit the binary is built from, and whether the tree had changes, for the
//! provenance each run writes (`run.json`). Without git or outside a repository both are unknown
//! (empty here, null in run.json); the build never fails for it.
use std::path::{Path, PathBuf};
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_default();
    // Tracked files only: an untracked scratch file does not make the build differ. No
    // optional locks: status must not rewrite the index it watches (a rebuild every time).
    let dirty = if commit.is_empty() {
        String::new()
    } else {
        git(&["--no-optional-locks", "status", "--porcelain", "--untracked-files=no"]).map(|s| (!s.is_empty()).to_string()).unwrap_or_default()
    };
    println!("cargo:rustc-env=CSPR_GIT_COMMIT={commit}");
    println!("cargo:rustc-env=CSPR_GIT_DIRTY={dirty}");

    // Rerun when the commit moves (HEAD, the branch it names, packed refs), when the index
    // changes (staging, commits), and when a tracked source changes (the dirty flag). In a
    // worktree the git dir is not `.git`: ask git where it is. Only existing paths are named
    // (cargo reruns on every build for a missing one).
    let mut watch: Vec<PathBuf> = ["src", "shaders", "configs", "Cargo.toml", "build.rs"].iter().map(PathBuf::from).collect();
    if let (Some(git_dir), Some(common)) = (git(&["rev-parse", "--git-dir"]), git(&["rev-parse", "--git-common-dir"])) {
        let (git_dir, common) = (PathBuf::from(git_dir), PathBuf::from(common));
        watch.extend([git_dir.join("HEAD"), git_dir.join("index"), common.join("packed-refs")]);
        if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch.push(common.join(r));
        }
    }
    for p in watch.iter().filter(|p| Path::new(p).exists()) {
        println!("cargo:rerun-if-changed={}", p.display());
    }
}
