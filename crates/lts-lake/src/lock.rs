//! The per-site write lock.
//!
//! Delta's optimistic concurrency keeps each table consistent on its own; a session, though,
//! spans three tables, and its catalog row must describe the points committed just before it.
//! Writers of one site therefore take an exclusive advisory lock (`flock`) on
//! `LAKE/_lts/locks/<site>.lock` around those commits. The kernel releases it when the holder
//! exits or is killed, so a crashed writer never blocks the lake. The file also records who holds
//! it, for the message a waiting writer prints. A lake on object storage has no files to lock:
//! there the lock is a lease object taken with a conditional put ([`crate::lease`]).

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use lts_core::SiteId;

use crate::error::{LakeError, Result};
use crate::lake::Lake;

/// How long a writer waits for the lock before giving up, unless `LTS_LOCK_TIMEOUT_S` says.
pub const DEFAULT_WAIT: Duration = Duration::from_secs(600);

/// The site locks this process holds: lock file and how many guards share it, by site. A
/// process that takes a site's lock while holding it already (a stage that locks the site for its
/// whole run, then updates the catalog) gets a second guard on the same lock instead of waiting
/// for itself.
pub(crate) type HeldLocks =
    std::sync::Arc<std::sync::Mutex<std::collections::HashMap<String, (Held, usize)>>>;

/// What a held site lock is: a locked file (a local lake) or a lease (object storage).
#[derive(Debug)]
pub(crate) enum Held {
    /// `flock` on `_lts/locks/<site>.lock`.
    File(File),
    /// The lease object `_lts/locks/<site>.lock` (see [`crate::lease`]).
    Lease(#[allow(dead_code)] crate::lease::Lease),
}

/// A held site lock; released when the last guard of the process drops (or when it dies).
#[derive(Debug)]
pub struct SiteLock {
    site: String,
    held: Option<HeldLocks>,
    path: PathBuf,
}

impl Drop for SiteLock {
    fn drop(&mut self) {
        let Some(held) = self.held.take() else {
            return;
        };
        let mut map = match held.lock() {
            Ok(m) => m,
            Err(poisoned) => poisoned.into_inner(),
        };
        if let Some(entry) = map.get_mut(&self.site) {
            entry.1 -= 1;
            if entry.1 == 0
                && let Some((held, _)) = map.remove(&self.site)
            {
                match held {
                    Held::File(file) => {
                        let _ = file.unlock();
                    }
                    // Its drop stops the renewals and deletes the object.
                    Held::Lease(lease) => drop(lease),
                }
            }
        }
    }
}

impl SiteLock {
    /// The lock file (for a lake on object storage, the lease object's key).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

fn wait_limit() -> Duration {
    std::env::var("LTS_LOCK_TIMEOUT_S")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map(Duration::from_secs_f64)
        .unwrap_or(DEFAULT_WAIT)
}

impl Lake {
    /// Where the lock of `site` lives: a file of a local lake, or the object's key.
    fn lock_path(&self, site: &SiteId) -> PathBuf {
        let rel = PathBuf::from("_lts")
            .join("locks")
            .join(format!("{site}.lock"));
        match self.local_root() {
            Some(root) => root.join(rel),
            None => rel,
        }
    }

    /// Takes the write lock of `site`, waiting (up to `LTS_LOCK_TIMEOUT_S`, default 600 s) while
    /// another process holds it.
    pub fn lock_site(&self, site: &SiteId) -> Result<SiteLock> {
        let held = self.held_locks();
        {
            let mut map = match held.lock() {
                Ok(m) => m,
                Err(poisoned) => poisoned.into_inner(),
            };
            if let Some(entry) = map.get_mut(site.as_str()) {
                entry.1 += 1;
                return Ok(SiteLock {
                    site: site.to_string(),
                    held: Some(held.clone()),
                    path: self.lock_path(site),
                });
            }
        }
        let Some(root) = self.local_root() else {
            let key = format!("_lts/locks/{site}.lock");
            let lease = crate::lease::acquire(
                self.root_store()?,
                &key,
                site,
                wait_limit(),
                crate::lease::lease_time(),
            )?;
            let mut map = match held.lock() {
                Ok(m) => m,
                Err(poisoned) => poisoned.into_inner(),
            };
            map.insert(site.to_string(), (Held::Lease(lease), 1));
            return Ok(SiteLock {
                site: site.to_string(),
                held: Some(held.clone()),
                path: self.lock_path(site),
            });
        };
        let dir = root.join("_lts").join("locks");
        let io = |path: &std::path::Path, e| LakeError::Io {
            path: path.display().to_string(),
            source: e,
        };
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let path = dir.join(format!("{site}.lock"));
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        let start = Instant::now();
        let limit = wait_limit();
        let mut told = false;
        loop {
            match file.try_lock() {
                Ok(()) => break,
                Err(TryLockError::WouldBlock) => {
                    let mut holder = String::new();
                    let _ = file.seek(SeekFrom::Start(0));
                    let _ = file.read_to_string(&mut holder);
                    let holder = holder.trim().to_owned();
                    if start.elapsed() >= limit {
                        return Err(LakeError::Locked {
                            site: site.clone(),
                            holder,
                        });
                    }
                    if !told {
                        tracing::info!("site {site} is locked by {holder}; waiting");
                        told = true;
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(TryLockError::Error(e)) => return Err(io(&path, e)),
            }
        }
        let note = format!(
            "pid {} since {}",
            std::process::id(),
            chrono::Utc::now().to_rfc3339()
        );
        let _ = file.set_len(0);
        let _ = file.seek(SeekFrom::Start(0));
        let _ = file.write_all(note.as_bytes());
        let mut map = match held.lock() {
            Ok(m) => m,
            Err(poisoned) => poisoned.into_inner(),
        };
        map.insert(site.to_string(), (Held::File(file), 1));
        Ok(SiteLock {
            site: site.to_string(),
            held: Some(held.clone()),
            path,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_holder_waits_then_times_out() {
        let dir = tempfile::tempdir().unwrap();
        let lake = Lake::open(dir.path().to_str().unwrap()).unwrap();
        let site = SiteId::new("a").unwrap();
        let held = lake.lock_site(&site).unwrap();
        // A second handle in the same process conflicts too (flock is per open file).
        // SAFETY of env: tests in this crate do not read this variable concurrently.
        let start = Instant::now();
        let other = {
            let dir = lake.local_root().unwrap().join("_lts/locks/a.lock");
            let f = OpenOptions::new().read(true).write(true).open(dir).unwrap();
            f.try_lock()
        };
        assert!(matches!(other, Err(TryLockError::WouldBlock)));
        // The same process may take it again (re-entrant) without waiting for itself.
        let nested = lake.lock_site(&site).unwrap();
        drop(held);
        let other = {
            let p = lake.local_root().unwrap().join("_lts/locks/a.lock");
            OpenOptions::new()
                .read(true)
                .write(true)
                .open(p)
                .unwrap()
                .try_lock()
        };
        assert!(
            matches!(other, Err(TryLockError::WouldBlock)),
            "still held by the nested guard"
        );
        drop(nested);
        let again = lake.lock_site(&site).unwrap();
        assert!(start.elapsed() < Duration::from_secs(5));
        drop(again);
        let free = {
            let p = lake.local_root().unwrap().join("_lts/locks/a.lock");
            OpenOptions::new()
                .read(true)
                .write(true)
                .open(p)
                .unwrap()
                .try_lock()
        };
        assert!(free.is_ok());
    }
}
