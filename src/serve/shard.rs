//! Sites sharded over several servers with replicas (`fusionloc serve
//! --shard`, docs/OPERATIONS.md).
//!
//! Every server declares its liveliness token `fusionloc/@server/<id>` and
//! watches everyone's ([`keys::SERVER_TOKENS`], with history). Each site is
//! owned by the `replicas` live servers with the highest rendezvous weight
//! `hash(site, server id)` ([`owners`]): the first is the site's *primary*,
//! the others its *replicas*. All servers compute the same owners from the
//! same live set, with no coordinator; when a server comes or goes, only the
//! sites it owned (or now owns) move.
//!
//! Whenever the live set changes, every server reconciles: for a site it
//! now owns it first loads the site's active model from the shared registry
//! ([`ModelManager::serve_active`]) and then declares its keys
//! ([`Server::set_site_role`]); for a site it no longer owns it undeclares
//! them and, once the site's queue has drained, drops the model
//! ([`ModelManager::unload`]).
//!
//! One answer per request: the primary declares the site's relocalize
//! queryable *complete*, the replicas theirs not complete. Zenoh routes a
//! query with target BEST_MATCHING (the client's `get` default) to one
//! complete queryable if there is one, else to all matching ones: the
//! primary answers every query, and the moment its session is gone (a
//! crash: the router drops its declarations) the replicas do, before any
//! server has even noticed. A query that was at the dead server ends
//! without a reply (the client's timeout or transport error). Only the
//! primary subscribes to the pub/sub `.../request` key, so pub/sub fails
//! over when the shard controllers have promoted a replica (the liveliness
//! change, typically well under a second). While the servers' views of the
//! live set differ, a pub/sub request can be answered twice or not at all,
//! and with 3 or more replicas a query can be answered by each replica;
//! clients take the first reply matching their `request_id` and retry on a
//! timeout (`client::RetryPolicy`). Load: each server is the primary of
//! about 1/N of the sites.
//!
//! Model changes made through any server's admin API are recorded in the
//! shared registry and announced on `fusionloc/@control/site/<site>`
//! ([`SiteChange`] as JSON); every server re-reads the site, and owners
//! hot-swap to the newly active version.

use super::endpoint::{Server, ServerError, SiteRole};
use super::models::{ModelManager, SiteChange};
use crate::proto::keys;
use parking_lot::Mutex;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

/// The rendezvous weight of `server` for `site`: the first 8 bytes of
/// `sha256(site "\0" server)`, big-endian. Stable across processes,
/// platforms and releases (all servers must agree).
pub fn rendezvous_weight(site: &str, server: &str) -> u64 {
    let mut h = Sha256::new();
    h.update(site.as_bytes());
    h.update([0u8]);
    h.update(server.as_bytes());
    let d = h.finalize();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    u64::from_be_bytes(b)
}

/// The `replicas` servers of `live` that own `site`, primary first: highest
/// [`rendezvous_weight`] first, ties broken by server id. Fewer when fewer
/// servers are live; empty for `replicas == 0`.
pub fn owners<'a>(
    site: &str,
    live: impl IntoIterator<Item = &'a String>,
    replicas: usize,
) -> Vec<String> {
    let mut ranked: Vec<(u64, &String)> = live
        .into_iter()
        .map(|s| (rendezvous_weight(site, s), s))
        .collect();
    ranked.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.cmp(b.1)));
    ranked.dedup_by(|a, b| a.1 == b.1);
    ranked
        .into_iter()
        .take(replicas)
        .map(|(_, s)| s.clone())
        .collect()
}

/// `me`'s role for a site owned by `owners` (primary first).
pub fn role_of(me: &str, owners: &[String]) -> Option<SiteRole> {
    match owners.iter().position(|s| s == me)? {
        0 => Some(SiteRole::Primary),
        _ => Some(SiteRole::Replica),
    }
}

/// Settings of a sharded server.
#[derive(Debug, Clone)]
pub struct ShardOptions {
    /// Servers per site (at least 1).
    pub replicas: usize,
    /// Sites to own even before the registry has them (served without a
    /// model until one is activated).
    pub extra_sites: Vec<String>,
    /// How often the registry folder is re-listed for sites whose
    /// announcement was missed (e.g. uploaded while this server was cut off).
    pub rescan_interval: Duration,
    /// How long a server waits after a change of the live set for more
    /// changes before reconciling (servers often start or stop together).
    pub settle: Duration,
    /// How long a starting server listens for the other servers' tokens
    /// before it claims sites, so that servers started together do not
    /// each load every site for a moment.
    pub startup_wait: Duration,
}

impl Default for ShardOptions {
    fn default() -> Self {
        Self {
            replicas: 2,
            extra_sites: vec![],
            rescan_interval: Duration::from_secs(30),
            settle: Duration::from_millis(100),
            startup_wait: Duration::from_secs(1),
        }
    }
}

enum Event {
    Joined(String),
    Left(String),
    Changed(SiteChange),
    Rescan,
    /// A handed-over site's queue has drained: drop its model unless owned again.
    Drained(String),
}

/// A running shard controller (see the module docs). Dropping it stops it.
pub struct Shard {
    me: String,
    replicas: usize,
    live: Arc<Mutex<BTreeSet<String>>>,
    roles: Arc<Mutex<BTreeMap<String, SiteRole>>>,
    task: tokio::task::JoinHandle<()>,
    _liveliness: zenoh::pubsub::Subscriber<()>,
    _control: zenoh::pubsub::Subscriber<()>,
}

impl Drop for Shard {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Shard {
    /// Starts sharding `server` (started with `ServerOptions::sharded`),
    /// whose models `manager` manages on a registry folder shared by all
    /// servers. Learns the live servers first (a liveliness query), then
    /// claims its sites; returns once that first reconciliation is done.
    pub async fn start(
        server: Arc<Server>,
        manager: Arc<ModelManager>,
        opts: ShardOptions,
    ) -> Result<Arc<Self>, ServerError> {
        let zerr = |e: zenoh::Error| ServerError::Zenoh(e.to_string());
        let me = server.server_id().to_string();
        let replicas = opts.replicas.max(1);
        let session = server.session().clone();
        let live = Arc::new(Mutex::new(BTreeSet::from([me.clone()])));
        let roles = Arc::new(Mutex::new(BTreeMap::new()));
        let (tx, mut rx) = mpsc::unbounded_channel();

        // Announce this server's model changes to every server (itself included).
        let s = session.clone();
        manager.share_registry(move |c: &SiteChange| {
            let key = keys::site_control_key(&c.site);
            match serde_json::to_vec(c) {
                Ok(bytes) => {
                    if let Err(e) = s.put(key, bytes).wait() {
                        tracing::error!(site = %c.site, error = %e, "cannot announce a model change");
                    }
                }
                Err(e) => tracing::error!(error = %e, "cannot encode a model change"),
            }
        });
        let l = live.clone();
        manager.set_placement(&me, move |site| owners(site, l.lock().iter(), replicas));

        let t = tx.clone();
        let liveliness = session
            .liveliness()
            .declare_subscriber(keys::SERVER_TOKENS)
            .history(true)
            .callback(move |sample: Sample| {
                let Some(id) = keys::parse_server_token_key(sample.key_expr().as_str()) else {
                    return;
                };
                let ev = match sample.kind() {
                    SampleKind::Put => Event::Joined(id.to_string()),
                    SampleKind::Delete => Event::Left(id.to_string()),
                };
                let _ = t.send(ev);
            })
            .await
            .map_err(zerr)?;
        let t = tx.clone();
        let control = session
            .declare_subscriber(keys::SITE_CONTROL)
            .callback(move |sample: Sample| {
                match serde_json::from_slice::<SiteChange>(&sample.payload().to_bytes()) {
                    Ok(c) if keys::validate_id(&c.site).is_ok() => {
                        let _ = t.send(Event::Changed(c));
                    }
                    _ => tracing::warn!(key = %sample.key_expr(), "ignoring a bad control message"),
                }
            })
            .await
            .map_err(zerr)?;
        // The servers already up, before claiming anything: a starting
        // server must not load every site for a moment.
        let replies = session
            .liveliness()
            .get(keys::SERVER_TOKENS)
            .timeout(Duration::from_secs(2))
            .await
            .map_err(zerr)?;
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.into_result() {
                if let Some(id) = keys::parse_server_token_key(s.key_expr().as_str()) {
                    live.lock().insert(id.to_string());
                }
            }
        }
        // Servers started together: their tokens arrive through the
        // subscriber (history) during this wait.
        tokio::time::sleep(opts.startup_wait).await;
        let mut early = Vec::new();
        while let Ok(e) = rx.try_recv() {
            match e {
                Event::Joined(id) => {
                    live.lock().insert(id);
                }
                Event::Left(id) if id != me => {
                    live.lock().remove(&id);
                }
                other => early.push(other),
            }
        }
        for e in early {
            let _ = tx.send(e);
        }
        let ctl = Controller {
            me: me.clone(),
            replicas,
            extra_sites: opts.extra_sites.clone(),
            live: live.clone(),
            roles: roles.clone(),
            server,
            manager,
            tx: tx.clone(),
        };
        tracing::info!(server_id = %me, replicas, live = ?*live.lock(), "sharding");
        ctl.reconcile(&BTreeSet::new()).await;
        let task = tokio::spawn(ctl.run(rx, opts));
        Ok(Arc::new(Self {
            me,
            replicas,
            live,
            roles,
            task,
            _liveliness: liveliness,
            _control: control,
        }))
    }

    pub fn server_id(&self) -> &str {
        &self.me
    }

    /// The live servers this server sees now.
    pub fn live(&self) -> Vec<String> {
        self.live.lock().iter().cloned().collect()
    }

    /// The owners of `site` as this server sees them, primary first.
    pub fn owners(&self, site: &str) -> Vec<String> {
        owners(site, self.live.lock().iter(), self.replicas)
    }

    /// The sites this server has declared, with their roles.
    pub fn roles(&self) -> BTreeMap<String, SiteRole> {
        self.roles.lock().clone()
    }
}

struct Controller {
    me: String,
    replicas: usize,
    extra_sites: Vec<String>,
    live: Arc<Mutex<BTreeSet<String>>>,
    roles: Arc<Mutex<BTreeMap<String, SiteRole>>>,
    server: Arc<Server>,
    manager: Arc<ModelManager>,
    tx: mpsc::UnboundedSender<Event>,
}

impl Controller {
    /// The one event loop: every reconciliation runs here, one at a time.
    async fn run(self, mut rx: mpsc::UnboundedReceiver<Event>, opts: ShardOptions) {
        let tx = self.tx.clone();
        let rescan = tokio::spawn(async move {
            let mut t = tokio::time::interval(opts.rescan_interval);
            t.tick().await;
            loop {
                t.tick().await;
                if tx.send(Event::Rescan).is_err() {
                    break;
                }
            }
        });
        while let Some(first) = rx.recv().await {
            let membership = matches!(first, Event::Joined(_) | Event::Left(_));
            if membership {
                // Let a burst of joins and leaves arrive, then reconcile once.
                tokio::time::sleep(opts.settle).await;
            }
            let mut events = vec![first];
            while let Ok(e) = rx.try_recv() {
                events.push(e);
            }
            let mut reload = BTreeSet::new();
            let mut drained = Vec::new();
            let mut live_changed = false;
            for e in events {
                match e {
                    Event::Joined(id) => live_changed |= self.live.lock().insert(id),
                    Event::Left(id) if id != self.me => {
                        live_changed |= self.live.lock().remove(&id)
                    }
                    Event::Left(_) => {}
                    Event::Changed(c) => {
                        reload.insert(c.site);
                    }
                    Event::Rescan => {}
                    Event::Drained(site) => drained.push(site),
                }
            }
            for site in drained {
                if !self.roles.lock().contains_key(&site) {
                    let (m, s) = (self.manager.clone(), site);
                    let _ = tokio::task::spawn_blocking(move || m.unload(&s)).await;
                }
            }
            if live_changed {
                tracing::info!(live = ?*self.live.lock(), "live servers changed");
            }
            self.reconcile(&reload).await;
        }
        rescan.abort();
    }

    /// Brings this server's declarations and models in line with the live
    /// set; the sites in `reload` changed in the registry (re-read them,
    /// and owners serve their active version).
    async fn reconcile(&self, reload: &BTreeSet<String>) {
        let manager = self.manager.clone();
        let mut sites: BTreeSet<String> =
            match tokio::task::spawn_blocking(move || manager.registry_sites()).await {
                Ok(s) => s.into_iter().collect(),
                Err(e) => {
                    tracing::error!(error = %e, "cannot list the registry's sites");
                    return;
                }
            };
        sites.extend(self.extra_sites.iter().cloned());
        sites.extend(self.roles.lock().keys().cloned());
        sites.extend(reload.iter().cloned());
        let live = self.live.lock().clone();
        for site in sites {
            let want = role_of(&self.me, &owners(&site, live.iter(), self.replicas));
            let have = self.roles.lock().get(&site).copied();
            let changed = reload.contains(&site);
            match (have, want) {
                (_, Some(role)) => {
                    if have.is_none() || changed {
                        // Load before declaring: a new owner answers with its model.
                        self.load(&site).await;
                    }
                    if have != Some(role) {
                        match self.server.set_site_role(&site, Some(role)).await {
                            Ok(()) => {
                                tracing::info!(site = %site, ?role, "serving site");
                                self.roles.lock().insert(site.clone(), role);
                            }
                            Err(e) => {
                                tracing::error!(site = %site, error = %e, "cannot declare the site's keys")
                            }
                        }
                    }
                }
                (Some(_), None) => {
                    if changed {
                        self.reread(&site).await;
                    }
                    if let Err(e) = self.server.set_site_role(&site, None).await {
                        tracing::error!(site = %site, error = %e, "cannot undeclare the site's keys");
                    }
                    self.roles.lock().remove(&site);
                    tracing::info!(site = %site, "site handed over");
                    self.unload_when_drained(&site);
                }
                (None, None) => {
                    if changed {
                        // Keep this server's view (its admin API) current.
                        self.reread(&site).await;
                        // E.g. activated through this server's admin API:
                        // the owners serve it, this server need not hold it.
                        self.unload_when_drained(&site);
                    }
                }
            }
        }
    }

    async fn reread(&self, site: &str) {
        let (manager, s) = (self.manager.clone(), site.to_string());
        match tokio::task::spawn_blocking(move || manager.reread(&s)).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!(site, error = %e, "cannot re-read the site"),
            Err(e) => tracing::error!(site, error = %e, "re-read task failed"),
        }
    }

    async fn load(&self, site: &str) {
        let (manager, s) = (self.manager.clone(), site.to_string());
        match tokio::task::spawn_blocking(move || manager.serve_active(&s)).await {
            Ok(Ok(version)) => tracing::debug!(site, ?version, "site model ready"),
            Ok(Err(e)) => {
                tracing::error!(site, error = %e, "cannot load the site's model; serving it without one")
            }
            Err(e) => tracing::error!(site, error = %e, "model load task failed"),
        }
    }

    /// Drops the site's model once its queued requests are answered (at
    /// most 10 s later), unless this server owns the site again by then
    /// (decided in the event loop, so it never races a new claim).
    fn unload_when_drained(&self, site: &str) {
        let (manager, tx, site) = (self.manager.clone(), self.tx.clone(), site.to_string());
        tokio::spawn(async move {
            let started = tokio::time::Instant::now();
            while manager
                .service()
                .site(&site)
                .is_some_and(|s| s.queued() > 0)
                && started.elapsed() < Duration::from_secs(10)
            {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            let _ = tx.send(Event::Drained(site));
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("server-{i}")).collect()
    }

    #[test]
    fn owners_are_stable_distinct_and_capped() {
        let live = ids(3);
        let o = owners("cafe", live.iter(), 2);
        assert_eq!(o.len(), 2);
        assert_ne!(o[0], o[1]);
        // Same answer whatever the order the live set is given in.
        let rev: Vec<String> = live.iter().rev().cloned().collect();
        assert_eq!(owners("cafe", rev.iter(), 2), o);
        assert_eq!(owners("cafe", live.iter(), 5).len(), 3);
        assert!(owners("cafe", live.iter(), 0).is_empty());
        assert!(owners("cafe", [].iter(), 2).is_empty());
        // A fixed value: every server (and every release) must agree.
        // (`printf 'cafe\0server-0' | sha256sum`: a43a77e05f98cfd1...)
        assert_eq!(rendezvous_weight("cafe", "server-0"), 0xa43a77e05f98cfd1);
        assert_ne!(
            rendezvous_weight("cafe", "server-0"),
            rendezvous_weight("cafe", "server-1")
        );
        assert_eq!(role_of(&o[0], &o), Some(SiteRole::Primary));
        assert_eq!(role_of(&o[1], &o), Some(SiteRole::Replica));
        assert_eq!(role_of("nobody", &o), None);
    }

    #[test]
    fn a_server_leaving_moves_only_its_own_sites() {
        let live = ids(4);
        let sites: Vec<String> = (0..200).map(|i| format!("site-{i}")).collect();
        let before: Vec<Vec<String>> = sites.iter().map(|s| owners(s, live.iter(), 2)).collect();
        let gone = &live[2];
        let rest: Vec<String> = live.iter().filter(|s| *s != gone).cloned().collect();
        for (site, b) in sites.iter().zip(&before) {
            let after = owners(site, rest.iter(), 2);
            assert_eq!(after.len(), 2);
            // Surviving owners keep the site, in the same order.
            let kept: Vec<&String> = b.iter().filter(|s| *s != gone).collect();
            assert_eq!(
                kept,
                after.iter().take(kept.len()).collect::<Vec<_>>(),
                "{site}"
            );
            if !b.contains(gone) {
                assert_eq!(&after, b, "{site} moved though its owners stayed");
            }
        }
    }

    #[test]
    fn load_spreads_over_servers() {
        let live = ids(3);
        let mut primary = BTreeMap::<String, usize>::new();
        let mut held = BTreeMap::<String, usize>::new();
        for i in 0..600 {
            let o = owners(&format!("site-{i}"), live.iter(), 2);
            *primary.entry(o[0].clone()).or_default() += 1;
            for s in o {
                *held.entry(s).or_default() += 1;
            }
        }
        // 600 sites, 3 servers: 200 primaries and 400 copies each on average.
        for s in &live {
            assert!((150..=250).contains(&primary[s]), "{primary:?}");
            assert!((340..=460).contains(&held[s]), "{held:?}");
        }
    }
}
