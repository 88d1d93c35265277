//! Receiving an upload: the body streams into a temporary file while its
//! sha256 is computed, so memory use does not grow with the upload's size,
//! a slow or stalled sender is cut off, and the size limit is enforced as
//! bytes arrive. Self-contained: any handler that gets a byte stream can call
//! [`body_to_file`].

use bytes::Bytes;
use futures_util::{Stream, StreamExt};
use sha2::{Digest, Sha256};
use std::path::Path;
use std::time::{Duration, Instant};
use tempfile::TempPath;
use tokio::io::AsyncWriteExt;

/// Limits on receiving one body.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// Most bytes accepted.
    pub max_bytes: u64,
    /// Longest wait for the next chunk.
    pub idle_timeout: Duration,
    /// Longest time the whole body may take.
    pub total_timeout: Duration,
}

/// A body received completely: the temporary file (deleted when dropped),
/// its size and hex sha256.
#[derive(Debug)]
pub struct ReceivedFile {
    pub path: TempPath,
    pub size: u64,
    pub sha256: String,
}

#[derive(Debug, thiserror::Error)]
pub enum BodyError {
    #[error("the body is larger than the {0} bytes allowed")]
    TooLarge(u64),
    #[error("no data for {0:?} while receiving the body")]
    Idle(Duration),
    #[error("the body took longer than {0:?} to arrive")]
    Slow(Duration),
    #[error("cannot read the body: {0}")]
    Read(String),
    #[error("cannot store the body: {0}")]
    Io(#[from] std::io::Error),
}

/// Streams `body` into a new temporary file in `dir` (created if missing),
/// hashing as it goes. On any error the file is removed.
pub async fn body_to_file<S, E>(
    body: S,
    dir: &Path,
    limits: BodyLimits,
) -> Result<ReceivedFile, BodyError>
where
    S: Stream<Item = Result<Bytes, E>>,
    E: std::fmt::Display,
{
    tokio::fs::create_dir_all(dir).await?;
    let dir = dir.to_path_buf();
    let tmp = tokio::task::spawn_blocking(move || {
        tempfile::Builder::new()
            .prefix(crate::fsutil::TMP_PREFIX)
            .suffix(".upload")
            .tempfile_in(dir)
    })
    .await
    .map_err(|e| BodyError::Io(std::io::Error::other(e.to_string())))??;
    let (file, path) = tmp.into_parts();
    let mut file = tokio::fs::File::from_std(file);
    let mut hasher = Sha256::new();
    let mut size = 0u64;
    let start = Instant::now();
    futures_util::pin_mut!(body);
    loop {
        let left = limits.total_timeout.saturating_sub(start.elapsed());
        if left.is_zero() {
            return Err(BodyError::Slow(limits.total_timeout));
        }
        let wait = limits.idle_timeout.min(left);
        let next = match tokio::time::timeout(wait, body.next()).await {
            Ok(n) => n,
            Err(_) if wait < limits.idle_timeout => {
                return Err(BodyError::Slow(limits.total_timeout))
            }
            Err(_) => return Err(BodyError::Idle(limits.idle_timeout)),
        };
        let Some(chunk) = next else { break };
        let chunk = chunk.map_err(|e| BodyError::Read(e.to_string()))?;
        size += chunk.len() as u64;
        if size > limits.max_bytes {
            return Err(BodyError::TooLarge(limits.max_bytes));
        }
        hasher.update(&chunk);
        file.write_all(&chunk).await?;
    }
    file.flush().await?;
    drop(file);
    Ok(ReceivedFile {
        path,
        size,
        sha256: hex::encode(hasher.finalize()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> BodyLimits {
        BodyLimits {
            max_bytes: 100,
            idle_timeout: Duration::from_millis(200),
            total_timeout: Duration::from_secs(5),
        }
    }

    fn chunks(parts: &[&'static [u8]]) -> impl Stream<Item = Result<Bytes, String>> {
        futures_util::stream::iter(
            parts
                .iter()
                .map(|p| Ok(Bytes::from_static(p)))
                .collect::<Vec<_>>(),
        )
    }

    #[tokio::test]
    async fn streams_hashes_and_enforces_limits() {
        let dir = tempfile::tempdir().unwrap();
        let f = body_to_file(chunks(&[b"hello ", b"world"]), dir.path(), limits())
            .await
            .unwrap();
        assert_eq!(f.size, 11);
        assert_eq!(f.sha256, crate::registry::sha256_hex(b"hello world"));
        assert_eq!(std::fs::read(&f.path).unwrap(), b"hello world");
        let p = f.path.to_path_buf();
        drop(f);
        assert!(!p.exists(), "the temporary file is removed with its handle");

        let big: &'static [u8] = &[7u8; 60];
        let e = body_to_file(chunks(&[big, big]), dir.path(), limits())
            .await
            .unwrap_err();
        assert!(matches!(e, BodyError::TooLarge(100)), "{e}");
        // A sender that stops half way.
        let stalled = chunks(&[b"abc"]).chain(futures_util::stream::pending());
        let e = body_to_file(stalled, dir.path(), limits())
            .await
            .unwrap_err();
        assert!(matches!(e, BodyError::Idle(_)), "{e}");
        let failing = futures_util::stream::iter(vec![
            Ok(Bytes::from_static(b"x")),
            Err("reset".to_string()),
        ]);
        assert!(matches!(
            body_to_file(failing, dir.path(), limits()).await,
            Err(BodyError::Read(_))
        ));
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "nothing left behind"
        );
    }
}
