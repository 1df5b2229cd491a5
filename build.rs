//! Records the git commit the Python extension is built from, so a run made with an installed
//! wheel still says which code made it (`fgsf.rl.provenance`). A build outside a checkout of
//! this crate (an sdist, a vendored copy) records none rather than a parent repository's.

use std::path::Path;
use std::process::Command;

/// The files of a checkout that make the code, as `fgsf.rl.provenance.CODE` lists them.
const CODE: [&str; 6] = [
    "python",
    "rust",
    "build.rs",
    "Cargo.toml",
    "Cargo.lock",
    "pyproject.toml",
];

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // Only the extension carries the commit: `cargo test` and `cargo bench` need not rebuild
    // when it moves.
    if std::env::var_os("CARGO_FEATURE_PYTHON").is_none() {
        return;
    }
    let manifest = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let inside = git(&["rev-parse", "--show-toplevel"])
        .and_then(|top| Path::new(&top).canonicalize().ok())
        .is_some_and(|top| Path::new(&manifest).canonicalize().is_ok_and(|m| m == top));
    let commit = if inside {
        git(&["rev-parse", "HEAD"])
    } else {
        None
    };
    let dirty = commit.as_ref().and_then(|_| {
        let args = ["status", "--porcelain", "--untracked-files=no", "--"];
        git(&[&args[..], &CODE[..]].concat()).map(|changed| !changed.is_empty())
    });
    println!(
        "cargo:rustc-env=FGSF_BUILD_COMMIT={}",
        commit.unwrap_or_default()
    );
    println!(
        "cargo:rustc-env=FGSF_BUILD_DIRTY={}",
        dirty.map_or("", |d| if d { "1" } else { "0" })
    );
    if inside {
        // Built again when HEAD moves, a branch advances or the code changes.
        for name in ["HEAD", "packed-refs"] {
            watch(git(&["rev-parse", "--git-path", name]));
        }
        watch(
            git(&["symbolic-ref", "-q", "HEAD"])
                .and_then(|r| git(&["rev-parse", "--git-path", &r])),
        );
        for path in CODE {
            watch_tree(Path::new(path));
        }
    }
}

/// Watches every file under `path` but the built extension (which a build writes into
/// `python/fgsf`, and would make every next build a rebuild) and bytecode.
fn watch_tree(path: &Path) {
    if path.is_dir() {
        for entry in std::fs::read_dir(path).into_iter().flatten().flatten() {
            watch_tree(&entry.path());
        }
    } else if path
        .extension()
        .is_none_or(|e| !matches!(e.to_str(), Some("so" | "pyd" | "pyc")))
    {
        watch(path.to_str().map(str::to_owned));
    }
}

/// Re-runs the build script when `path` changes; a path that does not exist is left out, since
/// cargo would re-run the script on every build for it.
fn watch(path: Option<String>) {
    if let Some(path) = path.filter(|p| Path::new(p).exists()) {
        println!("cargo:rerun-if-changed={path}");
    }
}
