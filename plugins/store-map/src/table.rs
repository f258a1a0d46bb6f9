//! A store's own CSV files (the catalog, the aisles): a header row, cells trimmed, rows of any
//! length (a missing optional cell is empty), columns found by their header's name in any case.

use std::path::Path;

/// `path` opened, and its header row; the error's text for the file's own error variant.
pub(crate) fn open(path: &Path) -> Result<(csv::Reader<std::fs::File>, csv::StringRecord), String> {
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_path(path)
        .map_err(|e| e.to_string())?;
    let headers = r.headers().map_err(|e| e.to_string())?.clone();
    Ok((r, headers))
}

/// The column headed `name` (any case).
pub(crate) fn column(headers: &csv::StringRecord, name: &str) -> Option<usize> {
    headers.iter().position(|h| h.eq_ignore_ascii_case(name))
}
