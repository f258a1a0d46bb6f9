//! `PIGGYBACK_SOURCE_ID`: a hash of every workspace source a stage is built from (the stage
//! crates', the SDK's, the schemas' and the recordings' `src/`, their manifests, `Cargo.lock`,
//! the enabled features and the profile). The daemon and `piggyback-stage` both carry it through
//! this crate, so the supervisor can tell whether the `piggyback-stage` beside it was built from
//! the same sources: `cargo run -p piggyback` rebuilds only the daemon, and a stage binary left
//! from an older build must never run a newer daemon's stages (`daemon/src/supervisor.rs`,
//! `stage_executable`).

use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::{Path, PathBuf};

/// The workspace's folders a stage's code comes from, relative to the workspace root.
const SOURCES: &[&str] = &[
    "proto",
    "recording",
    "plugins/sdk",
    "plugins/rae-odometry",
    "plugins/loop-closure",
    "plugins/capture-trigger",
    "plugins/mapping",
    "plugins/stages",
];

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut files = Vec::new();
    for crate_dir in SOURCES {
        let dir = root.join(crate_dir);
        for sub in ["src", "proto", "build.rs", "Cargo.toml"] {
            let p = dir.join(sub);
            if p.exists() {
                println!("cargo:rerun-if-changed={}", p.display());
                walk(&p, &mut files);
            }
        }
    }
    for top in ["Cargo.toml", "Cargo.lock"] {
        let p = root.join(top);
        println!("cargo:rerun-if-changed={}", p.display());
        files.push(p);
    }
    files.sort();
    let mut h = DefaultHasher::new();
    for f in &files {
        f.strip_prefix(&root).unwrap_or(f).hash(&mut h);
        std::fs::read(f).unwrap_or_default().hash(&mut h);
    }
    let mut features: Vec<String> =
        std::env::vars().map(|(k, _)| k).filter(|k| k.starts_with("CARGO_FEATURE_")).collect();
    features.sort();
    features.hash(&mut h);
    std::env::var("PROFILE").unwrap_or_default().hash(&mut h);
    println!("cargo:rustc-env=PIGGYBACK_SOURCE_ID={:016x}", h.finish());
}

fn walk(p: &Path, out: &mut Vec<PathBuf>) {
    if p.is_dir() {
        for e in std::fs::read_dir(p).into_iter().flatten().flatten() {
            walk(&e.path(), out);
        }
    } else {
        out.push(p.to_path_buf());
    }
}
