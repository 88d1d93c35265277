//! Shared helpers of the sim_* integration tests.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

/// Every file under `root` by its path relative to `root`, with its bytes
/// (to compare two generated datasets byte for byte).
pub fn files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}
