//! The code version an experiment's results name: the commit the binary was built from
//! (`git rev-parse`), with `-dirty` when the workspace's code differed from that commit at build
//! time, or the package version outside a git checkout.

use std::process::Command;

fn main() {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let version = match git(&["rev-parse", "--short=10", "HEAD"]) {
        Some(rev) if !rev.is_empty() => {
            // Only the code that goes into the binaries counts: configs, docs and tests do not.
            let code = [
                "Cargo.toml",
                "Cargo.lock",
                "launch",
                "libs",
                "messages",
                "nodes",
            ];
            let mut args = vec!["status", "--porcelain", "--untracked-files=no", "--"];
            let top = git(&["rev-parse", "--show-toplevel"]).unwrap_or_default();
            let paths: Vec<String> = code.iter().map(|p| format!("{top}/{p}")).collect();
            args.extend(paths.iter().map(String::as_str));
            match git(&args) {
                Some(changes) if !changes.is_empty() => format!("{rev}-dirty"),
                _ => rev,
            }
        }
        _ => format!(
            "v{}",
            std::env::var("CARGO_PKG_VERSION").unwrap_or_default()
        ),
    };
    println!("cargo:rustc-env=SOS_CODE_VERSION={version}");
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        let dir = std::path::Path::new(&dir);
        for f in ["HEAD", "refs/heads", "packed-refs", "index"] {
            println!("cargo:rerun-if-changed={}", dir.join(f).display());
        }
        // A directory is scanned whole: any edit of the code reruns this, so `-dirty` is current.
        for p in [
            "../Cargo.toml",
            "../Cargo.lock",
            "src",
            "../libs",
            "../messages",
            "../nodes",
        ] {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
