//! Content-addressed image storage with a disk quota (crate docs: "Disk quota", "Crash
//! safety").

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::config::CaptureError;

/// What [`ImageStore::put`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Stored {
    /// Written (or already there with the same content): the path relative to the root.
    Image { path: String, sha256: String, new_bytes: u64 },
    /// Not written: the quota would be exceeded.
    OverQuota { sha256: String },
}

/// JPEGs under `<root>/<run_id>/<sha256>.<ext>`.
#[derive(Debug)]
pub struct ImageStore {
    root: PathBuf,
    quota_bytes: u64,
    used_bytes: u64,
}

/// Lowercase hex SHA-256 of `data`.
pub fn sha256_hex(data: &[u8]) -> String {
    let digest = Sha256::digest(data);
    let mut s = String::with_capacity(64);
    for b in digest {
        s.push(char::from(b"0123456789abcdef"[usize::from(b >> 4)]));
        s.push(char::from(b"0123456789abcdef"[usize::from(b & 15)]));
    }
    s
}

/// A run id as a folder name: ASCII letters, digits, `-`, `_`, `.` kept, anything else `_`;
/// never empty, never `.` or `..`.
pub fn folder_name(run_id: &str) -> String {
    let s: String = run_id
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' })
        .collect();
    if s.is_empty() || s.chars().all(|c| c == '.') { format!("run_{}", s.len()) } else { s }
}

impl ImageStore {
    /// Opens the store at `root`: counts what is stored and deletes the `.tmp` files a crash
    /// left. The folder is created with the first picture (a stage that never captures writes
    /// nothing).
    pub fn open(root: &Path, quota_bytes: u64) -> Result<Self, CaptureError> {
        let io = |what, source| CaptureError::Io { path: root.to_path_buf(), what, source };
        let mut used = 0u64;
        if !root.exists() {
            return Ok(Self { root: root.to_path_buf(), quota_bytes, used_bytes: 0 });
        }
        for run in std::fs::read_dir(root).map_err(|e| io("cannot list the folder", e))? {
            let run = run.map_err(|e| io("cannot list the folder", e))?;
            if !run.file_type().is_ok_and(|t| t.is_dir()) {
                continue;
            }
            let dir = run.path();
            let entries = std::fs::read_dir(&dir).map_err(|source| CaptureError::Io {
                path: dir.clone(),
                what: "cannot list the run's folder",
                source,
            })?;
            for f in entries.flatten() {
                let p = f.path();
                if p.extension().is_some_and(|e| e == "tmp") {
                    tracing::warn!(path = %p.display(), "capture store: removing a partial image left by a crash");
                    let _ = std::fs::remove_file(&p);
                } else if let Ok(m) = f.metadata()
                    && m.is_file()
                {
                    used += m.len();
                }
            }
        }
        Ok(Self { root: root.to_path_buf(), quota_bytes, used_bytes: used })
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Bytes stored.
    pub fn used_bytes(&self) -> u64 {
        self.used_bytes
    }

    /// Stores `data` for `run_id` with extension `ext` (see [`Stored`]).
    pub fn put(&mut self, run_id: &str, data: &[u8], ext: &str) -> Result<Stored, CaptureError> {
        let sha256 = sha256_hex(data);
        let folder = folder_name(run_id);
        let rel = format!("{folder}/{sha256}.{ext}");
        let dir = self.root.join(&folder);
        let path = self.root.join(&rel);
        if path.exists() {
            return Ok(Stored::Image { path: rel, sha256, new_bytes: 0 });
        }
        let len = data.len() as u64;
        if self.used_bytes.saturating_add(len) > self.quota_bytes {
            return Ok(Stored::OverQuota { sha256 });
        }
        let io = |p: &Path, what, source| CaptureError::Io { path: p.to_path_buf(), what, source };
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, "cannot create the run's folder", e))?;
        let tmp = dir.join(format!("{sha256}.{ext}.tmp"));
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(data)?;
            f.sync_all()
        };
        if let Err(e) = write() {
            let _ = std::fs::remove_file(&tmp);
            return Err(io(&tmp, "cannot write the image", e));
        }
        std::fs::rename(&tmp, &path).map_err(|e| io(&path, "cannot rename the image", e))?;
        // the rename itself survives a power cut once the folder is synced (best effort)
        if let Ok(d) = std::fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        self.used_bytes += len;
        Ok(Stored::Image { path: rel, sha256, new_bytes: len })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_abc() {
        // FIPS 180-2, appendix B.1
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn folder_names_stay_inside_the_root() {
        assert_eq!(folder_name("run-20261215-1"), "run-20261215-1");
        assert_eq!(folder_name("../../etc"), ".._.._etc");
        assert_eq!(folder_name(".."), "run_2");
        assert_eq!(folder_name(""), "run_0");
        assert_eq!(folder_name("a/b c"), "a_b_c");
    }

    #[test]
    fn content_addressed_and_deduplicated() {
        let d = tempfile::tempdir().unwrap();
        let mut s = ImageStore::open(d.path(), 1000).unwrap();
        let Stored::Image { path, sha256, new_bytes } = s.put("r1", b"jpeg-1", "jpg").unwrap()
        else {
            panic!("not stored")
        };
        assert_eq!(path, format!("r1/{sha256}.jpg"));
        assert_eq!(new_bytes, 6);
        assert_eq!(std::fs::read(d.path().join(&path)).unwrap(), b"jpeg-1");
        let again = s.put("r1", b"jpeg-1", "jpg").unwrap();
        assert!(matches!(again, Stored::Image { new_bytes: 0, .. }));
        assert_eq!(s.used_bytes(), 6);
    }

    #[test]
    fn the_quota_keeps_what_is_stored_and_refuses_the_rest() {
        let d = tempfile::tempdir().unwrap();
        let mut s = ImageStore::open(d.path(), 25).unwrap();
        for i in 0..2u8 {
            assert!(matches!(s.put("r1", &[i; 10], "jpg").unwrap(), Stored::Image { .. }));
        }
        // 20 stored; 10 more would be 30 > 25
        assert!(matches!(s.put("r1", &[9; 10], "jpg").unwrap(), Stored::OverQuota { .. }));
        // a smaller one still fits
        assert!(matches!(s.put("r2", &[7; 5], "jpg").unwrap(), Stored::Image { .. }));
        assert_eq!(s.used_bytes(), 25);
        // nothing was deleted, and a reopened store counts the same
        let count = walk(d.path()).len();
        assert_eq!(count, 3);
        let s2 = ImageStore::open(d.path(), 25).unwrap();
        assert_eq!(s2.used_bytes(), 25);
    }

    #[test]
    fn opening_writes_nothing() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("not-yet");
        let mut s = ImageStore::open(&root, 100).unwrap();
        assert!(!root.exists());
        assert!(matches!(s.put("r", b"x", "jpg").unwrap(), Stored::Image { .. }));
        assert!(root.join("r").is_dir());
    }

    #[test]
    fn a_crash_leaves_no_half_written_image() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("r1")).unwrap();
        std::fs::write(d.path().join("r1/abc.jpg.tmp"), b"half").unwrap();
        let s = ImageStore::open(d.path(), 100).unwrap();
        assert_eq!(s.used_bytes(), 0);
        assert!(walk(d.path()).is_empty());
    }

    fn walk(root: &Path) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for r in std::fs::read_dir(root).unwrap().flatten() {
            for f in std::fs::read_dir(r.path()).unwrap().flatten() {
                out.push(f.path());
            }
        }
        out
    }
}
