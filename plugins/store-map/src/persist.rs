//! The store maps on disk: one redb file (the embedded store the fleet's router keeps its maps
//! in), a store map per store id, as JSON, written in one transaction per update — a crash
//! keeps the last one written whole.

use std::path::{Path, PathBuf};

use redb::ReadableTable;

use crate::store::StoreMap;

const MAPS: redb::TableDefinition<&str, &[u8]> = redb::TableDefinition::new("store_maps");

/// Why the store maps could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("store map {path}: {action}: {why}")]
pub struct PersistError {
    pub path: PathBuf,
    pub action: &'static str,
    pub why: String,
}

/// The store maps of one file.
pub struct Maps {
    path: PathBuf,
    db: redb::Database,
}

impl Maps {
    /// Opens `path`, or creates it.
    pub fn open(path: &Path) -> Result<Self, PersistError> {
        let err = |action, e: &dyn std::fmt::Display| PersistError {
            path: path.to_path_buf(),
            action,
            why: e.to_string(),
        };
        let db = redb::Database::create(path).map_err(|e| err("open (or create) it", &e))?;
        let w = db.begin_write().map_err(|e| err("begin a write", &e))?;
        w.open_table(MAPS).map_err(|e| err("open its table", &e))?;
        w.commit().map_err(|e| err("commit", &e))?;
        Ok(Self { path: path.to_path_buf(), db })
    }

    fn err(&self, action: &'static str, e: &dyn std::fmt::Display) -> PersistError {
        PersistError { path: self.path.clone(), action, why: e.to_string() }
    }

    /// The map of `store`, if kept.
    pub fn get(&self, store: &str) -> Result<Option<StoreMap>, PersistError> {
        let r = self.db.begin_read().map_err(|e| self.err("begin a read", &e))?;
        let t = r.open_table(MAPS).map_err(|e| self.err("open its table", &e))?;
        let Some(v) = t.get(store).map_err(|e| self.err("read", &e))? else { return Ok(None) };
        serde_json::from_slice(v.value()).map(Some).map_err(|e| self.err("decode the map", &e))
    }

    /// The stores it keeps a map of.
    pub fn stores(&self) -> Result<Vec<String>, PersistError> {
        let r = self.db.begin_read().map_err(|e| self.err("begin a read", &e))?;
        let t = r.open_table(MAPS).map_err(|e| self.err("open its table", &e))?;
        let mut v = Vec::new();
        for e in t.iter().map_err(|e| self.err("read", &e))? {
            let (k, _) = e.map_err(|e| self.err("read", &e))?;
            v.push(k.value().to_string());
        }
        Ok(v)
    }

    /// Keeps `map` (under its store id), replacing the one before.
    pub fn put(&self, map: &StoreMap) -> Result<(), PersistError> {
        let bytes = serde_json::to_vec(map).map_err(|e| self.err("encode the map", &e))?;
        let w = self.db.begin_write().map_err(|e| self.err("begin a write", &e))?;
        {
            let mut t = w.open_table(MAPS).map_err(|e| self.err("open its table", &e))?;
            t.insert(map.store.as_str(), bytes.as_slice()).map_err(|e| self.err("write", &e))?;
        }
        w.commit().map_err(|e| self.err("commit", &e))
    }
}
