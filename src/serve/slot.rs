//! The hot-swappable model slot of a site.

use super::backend::ActiveModel;
use parking_lot::RwLock;
use std::sync::Arc;

/// The model a site serves now. Readers take an `Arc` at batch start, so a
/// swap never disturbs a batch in flight: it finishes on the model it began
/// with, and the next batch uses the new one.
#[derive(Debug, Default)]
pub struct ModelSlot {
    inner: RwLock<Option<Arc<ActiveModel>>>,
}

impl ModelSlot {
    pub fn current(&self) -> Option<Arc<ActiveModel>> {
        self.inner.read().clone()
    }

    /// Installs `model` (or clears the slot with `None`), returning the previous one.
    pub fn replace(&self, model: Option<Arc<ActiveModel>>) -> Option<Arc<ActiveModel>> {
        std::mem::replace(&mut *self.inner.write(), model)
    }

    /// Installs `model` only if the slot is empty; false when it held one
    /// (a lazy load that lost to an activation leaves the newer model).
    pub fn fill_if_empty(&self, model: Arc<ActiveModel>) -> bool {
        let mut g = self.inner.write();
        if g.is_some() {
            return false;
        }
        *g = Some(model);
        true
    }
}
