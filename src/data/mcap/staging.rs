//! The hidden folder a dataset is written into, renamed into place at the
//! end (a failed import leaves nothing behind).

use super::options::*;
use std::path::{Path, PathBuf};

/// The hidden folder a dataset is written into before it is renamed into
/// place; removed on drop unless committed.
pub(super) struct Staging {
    pub(super) dir: PathBuf,
    pub(super) done: bool,
}

impl Staging {
    pub(super) fn new(out: &Path) -> Result<Self, ImportError> {
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| {
                ImportError::Options(format!("{} is not a folder path", out.display()))
            })?;
        std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
        let dir = parent.join(format!(".{name}.import-{}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        }
        std::fs::create_dir(&dir).map_err(io_err(&dir))?;
        Ok(Self { dir, done: false })
    }

    /// Renames the staged dataset to `out` (replacing what is there when
    /// `overwrite`; an empty folder is replaced regardless).
    pub(super) fn commit(mut self, out: &Path, overwrite: bool) -> Result<(), ImportError> {
        let mut old = None;
        if out.exists() {
            let empty = out.is_dir()
                && std::fs::read_dir(out)
                    .map_err(io_err(out))?
                    .next()
                    .is_none();
            if empty {
                std::fs::remove_dir(out).map_err(io_err(out))?;
            } else if overwrite {
                let aside = self.dir.with_extension("old");
                std::fs::rename(out, &aside).map_err(io_err(out))?;
                old = Some(aside);
            } else {
                return Err(ImportError::OutputExists(out.to_path_buf()));
            }
        }
        std::fs::rename(&self.dir, out).map_err(io_err(out))?;
        self.done = true;
        if let Some(o) = old {
            if let Err(e) = std::fs::remove_dir_all(&o) {
                tracing::warn!(path = %o.display(), error = %e, "could not remove the replaced dataset");
            }
        }
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}
