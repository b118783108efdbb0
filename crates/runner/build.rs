//! Sets `POLAB_VERSION`, the code version a worker reports, to the git commit being built,
//! unless the build names it (the images pass it as a build argument: they have no .git).

use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=POLAB_VERSION");
    if std::env::var_os("POLAB_VERSION").is_some() {
        return;
    }
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    let Some(commit) = git(&["rev-parse", "HEAD"]) else {
        return; // not a checkout: the crate's version stands in
    };
    // Rebuild when HEAD moves: its file, and the branch file it points at.
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        println!("cargo:rerun-if-changed={dir}/HEAD");
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo:rerun-if-changed={dir}/{branch}");
        }
    }
    println!("cargo:rustc-env=POLAB_VERSION={commit}");
}
