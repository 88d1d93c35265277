//! Fair sharing of the preprocessing pool between sites.
//!
//! Every request is decoded and preprocessed on one shared thread pool. If
//! jobs went to the pool in arrival order, one site sending many large images
//! would put all of them in front of another site's request. Instead each
//! site has its own FIFO of jobs and the pool's threads take the next job
//! from the sites in turn (round robin). A lone site still gets every thread;
//! under contention each busy site gets an equal share.

use parking_lot::Mutex;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

type Task = Box<dyn FnOnce() + Send + 'static>;

#[derive(Default)]
struct Inner {
    queues: BTreeMap<String, VecDeque<Task>>,
    /// Sites with queued jobs, in the order they are served next.
    turn: VecDeque<String>,
}

/// Round-robin job queues per site in front of a rayon pool.
pub struct FairPool {
    pool: rayon::ThreadPool,
    inner: Arc<Mutex<Inner>>,
}

impl FairPool {
    pub fn new(pool: rayon::ThreadPool) -> Self {
        Self {
            pool,
            inner: Arc::default(),
        }
    }

    /// Queues `task` for `site`; a pool thread runs it when the site's turn comes.
    pub fn spawn(&self, site: &str, task: impl FnOnce() + Send + 'static) {
        {
            let mut g = self.inner.lock();
            let g = &mut *g;
            let q = g.queues.entry(site.to_string()).or_default();
            if q.is_empty() {
                g.turn.push_back(site.to_string());
            }
            q.push_back(Box::new(task));
        }
        // One pool job per queued task, so every task runs; each pool job
        // runs whichever site's turn it is.
        let inner = self.inner.clone();
        self.pool.spawn(move || {
            if let Some(t) = next(&inner) {
                t();
            }
        });
    }

    /// Jobs queued and not yet started, per site.
    #[cfg(test)]
    pub fn queued(&self) -> BTreeMap<String, usize> {
        self.inner
            .lock()
            .queues
            .iter()
            .map(|(s, q)| (s.clone(), q.len()))
            .collect()
    }
}

fn next(inner: &Mutex<Inner>) -> Option<Task> {
    let mut g = inner.lock();
    let site = g.turn.pop_front()?;
    let q = g.queues.get_mut(&site)?;
    let task = q.pop_front();
    if q.is_empty() {
        g.queues.remove(&site);
    } else {
        g.turn.push_back(site);
    }
    task
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    #[test]
    fn sites_take_turns() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let fair = FairPool::new(pool);
        let (gate_tx, gate_rx) = mpsc::channel::<()>();
        let (tx, rx) = mpsc::channel::<String>();
        // Hold the only thread while jobs queue up.
        fair.spawn("a", move || {
            let _ = gate_rx.recv();
        });
        std::thread::sleep(std::time::Duration::from_millis(50));
        for i in 0..4 {
            let tx = tx.clone();
            fair.spawn("a", move || tx.send(format!("a{i}")).unwrap());
        }
        let t = tx.clone();
        fair.spawn("b", move || t.send("b0".into()).unwrap());
        assert_eq!(fair.queued().get("a"), Some(&4));
        gate_tx.send(()).unwrap();
        let order: Vec<String> = (0..5).map(|_| rx.recv().unwrap()).collect();
        let b = order.iter().position(|s| s == "b0").unwrap();
        assert!(b <= 1, "site b waited behind site a: {order:?}");
        let a: Vec<_> = order.iter().filter(|s| s.starts_with('a')).collect();
        assert_eq!(a, ["a0", "a1", "a2", "a3"], "each site stays FIFO");
    }
}
