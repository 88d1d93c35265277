//! Test-only counts of the passes over model bytes (whole-file reads and
//! sha256 hashes) by byte length, so a test can show that one upload of a
//! file of a size no other test uses reads it once and hashes it once.

use std::collections::HashMap;
use std::sync::Mutex;

static COUNTS: Mutex<Option<HashMap<(&'static str, usize), usize>>> = Mutex::new(None);

pub(crate) fn record(kind: &'static str, len: usize) {
    let mut g = COUNTS.lock().unwrap_or_else(|e| e.into_inner());
    *g.get_or_insert_with(HashMap::new)
        .entry((kind, len))
        .or_default() += 1;
}

/// How many `kind` passes over `len` bytes were recorded.
pub(crate) fn count(kind: &'static str, len: usize) -> usize {
    let g = COUNTS.lock().unwrap_or_else(|e| e.into_inner());
    g.as_ref()
        .and_then(|m| m.get(&(kind, len)).copied())
        .unwrap_or(0)
}
