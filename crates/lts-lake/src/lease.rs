//! The site lock of a lake on object storage: a lease object, taken with a conditional put.
//!
//! An object store has no `flock`, and lts runs no lock service. The lock of site `S` is the
//! object `_lts/locks/S.lock`:
//! - a writer takes it by creating the object with `If-None-Match: *`; only one create wins;
//! - while it holds it, a thread rewrites the object every third of the lease time with
//!   `If-Match` on the version it last wrote, so the object's ETag keeps changing;
//! - a waiter that sees the same ETag for a whole lease time (on its own monotonic clock, so
//!   clocks of different machines never matter) takes the lease over from the dead holder with
//!   `If-Match` on that ETag; of several waiters, one wins;
//! - the holder deletes the object when it is done.
//!
//! A killed holder so blocks the site for one lease time (`LTS_LEASE_S`, default 30 s).

use std::sync::mpsc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use deltalake::logstore::ObjectStoreRef;
use object_store::path::Path as StorePath;
use object_store::{ObjectStoreExt, PutMode, PutOptions, PutPayload, UpdateVersion};

use crate::error::{LakeError, Result};

/// How long a holder's lease lasts without a renewal, unless `LTS_LEASE_S` says.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(30);

/// The lease time: `LTS_LEASE_S` seconds (at least 0.3), else [`DEFAULT_LEASE`].
pub(crate) fn lease_time() -> Duration {
    std::env::var("LTS_LEASE_S")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.3)
        .map(Duration::from_secs_f64)
        .unwrap_or(DEFAULT_LEASE)
}

/// A held lease; dropping it stops the renewals and deletes the lease object.
pub(crate) struct Lease {
    stop: Option<mpsc::Sender<()>>,
    renewer: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for Lease {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lease").finish_non_exhaustive()
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        // Closing the channel wakes the renewer, which deletes the object and ends.
        drop(self.stop.take());
        if let Some(t) = self.renewer.take() {
            let _ = t.join();
        }
    }
}

/// The lease object's text: who holds it and a counter, so every write has a new ETag.
fn body(holder: &str, token: &str, count: u64) -> PutPayload {
    let v = serde_json::json!({
        "holder": holder,
        "token": token,
        "renewal": count,
        "at": chrono::Utc::now().to_rfc3339(),
    });
    PutPayload::from(Bytes::from(v.to_string()))
}

fn store_err(location: &str, e: object_store::Error) -> LakeError {
    LakeError::Location {
        location: location.to_owned(),
        message: format!("site lock: {e}"),
    }
}

/// Takes the lease at `path` in `store` for `ttl` at a time, waiting up to `limit` while a live
/// holder keeps it.
pub(crate) fn acquire(
    store: ObjectStoreRef,
    path: &str,
    site: &lts_core::SiteId,
    limit: Duration,
    ttl: Duration,
) -> Result<Lease> {
    let location = path.to_owned();
    let path = StorePath::from(path);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| LakeError::Io {
            path: location.clone(),
            source: e,
        })?;
    let token = uuid::Uuid::new_v4().to_string();
    let holder = format!(
        "pid {} on {} since {}",
        std::process::id(),
        hostname(),
        chrono::Utc::now().to_rfc3339()
    );
    let start = Instant::now();
    let mut told = false;
    // The ETag last seen on the object, and since when.
    let mut seen: Option<(String, Instant)> = None;
    let version = loop {
        let create = PutOptions::from(PutMode::Create);
        match rt.block_on(store.put_opts(&path, body(&holder, &token, 0), create)) {
            Ok(r) => break r,
            Err(object_store::Error::AlreadyExists { .. }) => {}
            Err(e) => return Err(store_err(&location, e)),
        }
        let current = match rt.block_on(async {
            let got = store.get(&path).await?;
            let meta = got.meta.clone();
            Ok::<_, object_store::Error>((got.bytes().await?, meta))
        }) {
            Ok(c) => c,
            // Released between our create and our read: try again at once.
            Err(object_store::Error::NotFound { .. }) => continue,
            Err(e) => return Err(store_err(&location, e)),
        };
        let (bytes, meta) = current;
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let holder_now = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v.get("holder").and_then(|h| h.as_str()).map(str::to_owned))
            .unwrap_or(text);
        let etag = meta.e_tag.clone().unwrap_or_default();
        let since = match &seen {
            Some((e, t)) if *e == etag => *t,
            _ => {
                seen = Some((etag.clone(), Instant::now()));
                Instant::now()
            }
        };
        if since.elapsed() >= ttl && !etag.is_empty() {
            // Not renewed for a whole lease time: its holder is gone. Take it over, if no other
            // waiter did first.
            let update = PutOptions::from(PutMode::Update(UpdateVersion {
                e_tag: Some(etag),
                version: meta.version.clone(),
            }));
            match rt.block_on(store.put_opts(&path, body(&holder, &token, 0), update)) {
                Ok(r) => {
                    tracing::warn!("site {site}: took over the lock of {holder_now} (not renewed)");
                    break r;
                }
                Err(object_store::Error::Precondition { .. })
                | Err(object_store::Error::NotFound { .. }) => {
                    seen = None;
                    continue;
                }
                Err(e) => return Err(store_err(&location, e)),
            }
        }
        if start.elapsed() >= limit {
            return Err(LakeError::Locked {
                site: site.clone(),
                holder: holder_now,
            });
        }
        if !told {
            tracing::info!("site {site} is locked by {holder_now}; waiting");
            told = true;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let (stop, stopped) = mpsc::channel::<()>();
    let renewer = std::thread::Builder::new()
        .name("lts-lease".into())
        .spawn(move || {
            let mut last = UpdateVersion {
                e_tag: version.e_tag,
                version: version.version,
            };
            let mut count = 0;
            while let Err(mpsc::RecvTimeoutError::Timeout) = stopped.recv_timeout(ttl / 3) {
                count += 1;
                let update = PutOptions::from(PutMode::Update(last.clone()));
                match rt.block_on(store.put_opts(&path, body(&holder, &token, count), update)) {
                    Ok(r) => {
                        last = UpdateVersion {
                            e_tag: r.e_tag,
                            version: r.version,
                        }
                    }
                    // Another writer holds it now: ours ran out (this process stalled for a
                    // whole lease time). Say so; there is nothing left to renew or delete.
                    Err(object_store::Error::Precondition { .. }) => {
                        // A renewal whose reply was lost leaves the object ours with an ETag we
                        // never saw: adopt it.
                        let current = rt.block_on(async {
                            let got = store.get(&path).await?;
                            let meta = got.meta.clone();
                            Ok::<_, object_store::Error>((got.bytes().await?, meta))
                        });
                        if let Ok((b, meta)) = current
                            && String::from_utf8_lossy(&b).contains(&token)
                        {
                            last = UpdateVersion {
                                e_tag: meta.e_tag,
                                version: meta.version,
                            };
                            continue;
                        }
                        tracing::error!(
                            "{location}: the site lock was taken over (not renewed for a whole lease time)"
                        );
                        return;
                    }
                    Err(object_store::Error::NotFound { .. }) => {
                        tracing::error!(
                            "{location}: the site lock was taken over (not renewed for a whole lease time)"
                        );
                        return;
                    }
                    // A failed request (the store unreachable for a moment): try again at the
                    // next renewal; the lease lasts a whole lease time since the last one.
                    Err(e) => {
                        tracing::warn!("{location}: could not renew the site lock: {e}; retrying")
                    }
                }
            }
            // Released: delete the object, unless someone else holds it by now.
            let ours = rt
                .block_on(async { store.get(&path).await?.bytes().await })
                .map(|b| String::from_utf8_lossy(&b).contains(&token))
                .unwrap_or(false);
            if ours && let Err(e) = rt.block_on(store.delete(&path)) {
                tracing::warn!("{location}: could not delete the site lock: {e}");
            }
        })
        .map_err(|e| LakeError::Io {
            path: "lease thread".into(),
            source: e,
        })?;
    Ok(Lease {
        stop: Some(stop),
        renewer: Some(renewer),
    })
}

/// This machine's name, for the holder note.
fn hostname() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| {
            std::fs::read_to_string("/etc/hostname")
                .ok()
                .map(|s| s.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown host".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    const PATH: &str = "_lts/locks/a.lock";

    fn memory() -> ObjectStoreRef {
        Arc::new(object_store::memory::InMemory::new())
    }

    fn site() -> lts_core::SiteId {
        lts_core::SiteId::new("a").unwrap()
    }

    #[test]
    fn one_holder_at_a_time_and_release_frees_it() {
        let store = memory();
        let ttl = Duration::from_millis(400);
        let held = acquire(store.clone(), PATH, &site(), Duration::ZERO, ttl).unwrap();
        // Renewed while held: a waiter that waits several lease times still does not get it.
        let second = acquire(store.clone(), PATH, &site(), ttl * 4, ttl);
        assert!(
            matches!(second, Err(LakeError::Locked { .. })),
            "{second:?}"
        );
        drop(held);
        let again = acquire(store.clone(), PATH, &site(), Duration::ZERO, ttl);
        assert!(again.is_ok(), "{again:?}");
    }

    #[test]
    fn a_lease_nobody_renews_is_taken_over() {
        let store = memory();
        let path = StorePath::from(PATH);
        // A holder that died: its object stays and is never rewritten.
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(store.put(&path, body("dead", "t", 0))).unwrap();
        let ttl = Duration::from_millis(500);
        let start = Instant::now();
        let held = acquire(store.clone(), PATH, &site(), Duration::from_secs(10), ttl);
        assert!(held.is_ok(), "{held:?}");
        assert!(start.elapsed() >= ttl);
        drop(held);
        let gone = rt.block_on(store.head(&path));
        assert!(matches!(gone, Err(object_store::Error::NotFound { .. })));
    }
}
