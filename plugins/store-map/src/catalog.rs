//! A store's product catalog (optional per store): a CSV of its products, `sku,name,aliases`
//! (aliases `;`-separated, may be empty; a header row). The captioner's names are matched to it
//! ([`Catalog::ground`]: the mapping's fuzzy similarity, over the name and every alias, best
//! first): a name that scores at least `min_score` takes the catalog's name and SKU, so the
//! variants a captioner writes of one product ("oat milk", "Oatly oat milk", "oat milk 1L") are
//! one item of the store map; a name that does not is kept as it came, flagged unmatched (no
//! SKU, its score the best it got).

use std::path::{Path, PathBuf};

use piggyback_mapping::names::{normalize, similarity};

/// A name whose best two entries' scores are closer than this matches neither.
pub const AMBIGUOUS: f64 = 0.05;

/// One product of the catalog.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub sku: String,
    /// Normalised.
    pub name: String,
    /// Normalised.
    pub aliases: Vec<String>,
}

/// A name matched to the catalog.
#[derive(Debug, Clone, PartialEq)]
pub struct Grounded {
    /// The catalog's name (matched) or the name as it came (normalised).
    pub name: String,
    /// Empty: unmatched.
    pub sku: String,
    /// The best similarity found, 0 to 1.
    pub score: f64,
}

/// Why a catalog was refused.
#[derive(Debug, thiserror::Error)]
pub enum CatalogError {
    #[error(
        "catalog {path}: {why} (a CSV with the header sku,name,aliases; see plugins/store-map/src/catalog.rs)"
    )]
    Read { path: PathBuf, why: String },
    #[error("catalog {path}, line {line}: {field}: {why}")]
    Row { path: PathBuf, line: u64, field: &'static str, why: String },
}

/// The catalog of one store.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Catalog {
    pub entries: Vec<Entry>,
}

impl Catalog {
    /// Reads `path` (see the module docs); every row checked: a SKU and a name, no SKU twice.
    pub fn from_csv(path: &Path) -> Result<Self, CatalogError> {
        let read = |why: String| CatalogError::Read { path: path.to_path_buf(), why };
        let (mut r, headers) = crate::table::open(path).map_err(read)?;
        let col = |name: &str| crate::table::column(&headers, name);
        let (Some(sku_col), Some(name_col)) = (col("sku"), col("name")) else {
            return Err(read(format!(
                "its header is {:?}: it needs sku and name",
                headers.iter().collect::<Vec<_>>()
            )));
        };
        let alias_col = col("aliases");
        let mut entries: Vec<Entry> = Vec::new();
        for rec in r.records() {
            let rec = rec.map_err(|e| read(e.to_string()))?;
            let line = rec.position().map_or(0, csv::Position::line);
            let row = |field, why: &str| CatalogError::Row {
                path: path.to_path_buf(),
                line,
                field,
                why: why.to_string(),
            };
            let sku = rec.get(sku_col).unwrap_or("").to_string();
            let name = normalize(rec.get(name_col).unwrap_or(""));
            if sku.is_empty() {
                return Err(row("sku", "empty"));
            }
            if name.is_empty() {
                return Err(row("name", "empty"));
            }
            if entries.iter().any(|e| e.sku == sku) {
                return Err(row("sku", &format!("{sku} is on an earlier line too")));
            }
            let aliases = alias_col
                .and_then(|c| rec.get(c))
                .map(|a| a.split(';').map(normalize).filter(|a| !a.is_empty()).collect())
                .unwrap_or_default();
            entries.push(Entry { sku, name, aliases });
        }
        Ok(Self { entries })
    }

    /// `name` matched to the catalog (see the module docs). A name as alike to two entries
    /// (within [`AMBIGUOUS`]: "battery 1l" with the brand left out, where the store sells two
    /// brands of it) matches neither.
    pub fn ground(&self, name: &str, min_score: f64) -> Grounded {
        let name = normalize(name);
        let mut scored: Vec<(f64, &Entry)> = self
            .entries
            .iter()
            .map(|e| {
                let s = std::iter::once(&e.name)
                    .chain(&e.aliases)
                    .map(|n| similarity(&name, n))
                    .fold(0.0, f64::max);
                (s, e)
            })
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        let best = scored.first().map_or(0.0, |b| b.0);
        let second = scored.get(1).map_or(0.0, |b| b.0);
        match scored.first() {
            Some((s, e)) if *s >= min_score && second < s - AMBIGUOUS => {
                Grounded { name: e.name.clone(), sku: e.sku.clone(), score: *s }
            }
            _ => Grounded { name, sku: String::new(), score: best },
        }
    }

    /// The entry of `sku` (case-insensitive).
    pub fn by_sku(&self, sku: &str) -> Option<&Entry> {
        self.entries.iter().find(|e| e.sku.eq_ignore_ascii_case(sku))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn catalog(text: &str) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("catalog.csv");
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    #[test]
    fn a_captioners_variants_take_the_catalogs_name_and_sku() {
        let (_d, p) = catalog(
            "sku,name,aliases\nA-1,Copperleaf oat milk 1L,oatly;barista oat\nA-2,\"Copperleaf rye bread, sliced\",\nA-3,Sunny lip balm,\n",
        );
        let c = Catalog::from_csv(&p).unwrap();
        assert_eq!(c.entries.len(), 3);
        assert_eq!(c.entries[1].name, normalize("Copperleaf rye bread, sliced"));
        let g = c.ground("Copperleaf Oat Milks 1L", 0.8);
        assert_eq!((g.name.as_str(), g.sku.as_str()), ("copperleaf oat milk 1l", "A-1"));
        assert_eq!(c.ground("Oatly", 0.8).sku, "A-1", "an alias");
        let u = c.ground("toothpaste", 0.8);
        assert_eq!((u.name.as_str(), u.sku.as_str()), ("toothpaste", ""));
        assert!(u.score < 0.8);
        assert_eq!(c.by_sku("a-3").map(|e| e.name.as_str()), Some("sunny lip balm"));
        // the brand left out where two brands sell it: neither
        let (_d, p) = catalog("sku,name\nB-1,Copperleaf battery 1L\nB-2,Evergreen battery 1L\n");
        let c = Catalog::from_csv(&p).unwrap();
        assert_eq!(c.ground("battery 1l", 0.6).sku, "");
        assert_eq!(c.ground("evergreen batteries 1l", 0.6).sku, "B-2");
    }

    #[test]
    fn a_bad_catalog_names_its_line_and_field() {
        let (_d, p) = catalog("sku,name\nA-1,oat milk\nA-1,rye bread\n");
        let e = Catalog::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 3: sku: A-1 is on an earlier line too"), "{e}");
        let (_d, p) = catalog("sku,name\nA-1,\n");
        let e = Catalog::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 2: name: empty"), "{e}");
        let (_d, p) = catalog("id,title\nA-1,oat milk\n");
        let e = Catalog::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("it needs sku and name"), "{e}");
        let e = Catalog::from_csv(Path::new("no/such/catalog.csv")).unwrap_err().to_string();
        assert!(e.contains("no/such/catalog.csv"), "{e}");
    }
}
