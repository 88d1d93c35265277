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

impl ReceivedFile {
    /// The file's bytes, read once, with the sha256 computed while it was
    /// received (the temporary file is removed).
    pub async fn into_model(self) -> std::io::Result<crate::serve::models::ReceivedModel> {
        let bytes = tokio::fs::read(&self.path).await?;
        #[cfg(test)]
        crate::passes::record("read", bytes.len());
        Ok(crate::serve::models::ReceivedModel::hashed(
            bytes.into(),
            self.sha256,
        ))
    }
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
    /// The first bytes are not what the body must start with (see
    /// [`SafetensorsPrefix`]); nothing more was read.
    #[error("not a safetensors file: {0}")]
    NotSafetensors(String),
}

/// Checks, as bytes arrive, that a body starts as a safetensors file does:
/// the header's length (u64, little endian, at most [`Self::MAX_HEADER`]
/// and under the body limit), then the header, a JSON object. An upload of
/// anything else is refused after its first bytes instead of after
/// hundreds of megabytes (the header is buffered, nothing else).
#[derive(Debug, Default)]
pub struct SafetensorsPrefix {
    buf: Vec<u8>,
    /// 8 + the header's length, once known.
    need: Option<usize>,
    done: bool,
}

impl SafetensorsPrefix {
    /// Largest header accepted (ours are a few KiB; safetensors allows 100 MB).
    pub const MAX_HEADER: u64 = 16 << 20;

    /// Takes the next bytes of the body; `Err` says why it is no
    /// safetensors file.
    pub fn feed(&mut self, chunk: &[u8], max_body: u64) -> Result<(), String> {
        let mut chunk = chunk;
        while !self.done && !chunk.is_empty() {
            let want = self.need.unwrap_or(8);
            let take = (want - self.buf.len()).min(chunk.len());
            self.buf.extend_from_slice(&chunk[..take]);
            chunk = &chunk[take..];
            if self.need.is_none() && self.buf.len() == 8 {
                let mut len = [0u8; 8];
                len.copy_from_slice(&self.buf);
                let n = u64::from_le_bytes(len);
                if !(2..=Self::MAX_HEADER).contains(&n) || n.saturating_add(8) > max_body {
                    return Err(format!(
                        "its first 8 bytes give a header of {n} bytes (a safetensors header is 2 to {} bytes, within the body)",
                        Self::MAX_HEADER
                    ));
                }
                self.need = Some(8 + n as usize);
            }
            if self.buf.get(8).is_some_and(|&b| b != b'{') {
                return Err("its header does not start with '{' (a JSON object)".into());
            }
            if Some(self.buf.len()) == self.need {
                serde_json::from_slice::<serde_json::Map<String, serde_json::Value>>(
                    &self.buf[8..],
                )
                .map_err(|e| format!("its header is not a JSON object: {e}"))?;
                self.done = true;
                self.buf = Vec::new();
            }
        }
        Ok(())
    }

    /// At the end of the body: `Err` if it ended inside the header.
    pub fn finish(&self) -> Result<(), String> {
        if self.done {
            Ok(())
        } else {
            Err(format!(
                "the body ended after {} bytes, inside the header",
                self.buf.len()
            ))
        }
    }
}

/// Streams `body` into a new temporary file in `dir` (created if missing),
/// hashing as it goes, and (with `check`) refusing it at its first bytes
/// when they are no safetensors header. On any error the file is removed.
pub async fn body_to_file<S, E>(
    body: S,
    dir: &Path,
    limits: BodyLimits,
    mut check: Option<SafetensorsPrefix>,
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
        if let Some(c) = &mut check {
            c.feed(&chunk, limits.max_bytes)
                .map_err(BodyError::NotSafetensors)?;
        }
        hasher.update(&chunk);
        file.write_all(&chunk).await?;
    }
    if let Some(c) = &check {
        c.finish().map_err(BodyError::NotSafetensors)?;
    }
    file.flush().await?;
    drop(file);
    #[cfg(test)]
    crate::passes::record("hash", size as usize);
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
        let f = body_to_file(chunks(&[b"hello ", b"world"]), dir.path(), limits(), None)
            .await
            .unwrap();
        assert_eq!(f.size, 11);
        assert_eq!(f.sha256, crate::registry::sha256_hex(b"hello world"));
        assert_eq!(std::fs::read(&f.path).unwrap(), b"hello world");
        let p = f.path.to_path_buf();
        drop(f);
        assert!(!p.exists(), "the temporary file is removed with its handle");

        let big: &'static [u8] = &[7u8; 60];
        let e = body_to_file(chunks(&[big, big]), dir.path(), limits(), None)
            .await
            .unwrap_err();
        assert!(matches!(e, BodyError::TooLarge(100)), "{e}");
        // A sender that stops half way.
        let stalled = chunks(&[b"abc"]).chain(futures_util::stream::pending());
        let e = body_to_file(stalled, dir.path(), limits(), None)
            .await
            .unwrap_err();
        assert!(matches!(e, BodyError::Idle(_)), "{e}");
        let failing = futures_util::stream::iter(vec![
            Ok(Bytes::from_static(b"x")),
            Err("reset".to_string()),
        ]);
        assert!(matches!(
            body_to_file(failing, dir.path(), limits(), None).await,
            Err(BodyError::Read(_))
        ));
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "nothing left behind"
        );
    }

    /// A safetensors header of `json` (length, then the bytes).
    fn header(json: &str) -> Vec<u8> {
        let mut v = (json.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(json.as_bytes());
        v
    }

    #[test]
    fn the_safetensors_prefix_is_checked_as_bytes_arrive() {
        let max = 1 << 30;
        // A real header, fed one byte at a time, then tensor bytes.
        let mut ok = header(r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}  "#);
        ok.extend_from_slice(&[0, 0, 128, 63]);
        let mut c = SafetensorsPrefix::default();
        for b in &ok {
            c.feed(std::slice::from_ref(b), max).unwrap();
        }
        c.finish().unwrap();
        // Random bytes: refused at the 8th byte (absurd length) or the 9th.
        let mut c = SafetensorsPrefix::default();
        assert!(c.feed(&[0xff; 8], max).unwrap_err().contains("header of"));
        let mut c = SafetensorsPrefix::default();
        let mut junk = 100u64.to_le_bytes().to_vec();
        junk.push(b'x');
        assert!(c.feed(&junk, max).unwrap_err().contains("'{'"));
        // The same when the 9th byte comes inside a larger first chunk.
        let mut c = SafetensorsPrefix::default();
        junk.extend_from_slice(&[b'y'; 40]);
        assert!(c.feed(&junk, max).unwrap_err().contains("'{'"));
        // A header longer than the body may be.
        let mut c = SafetensorsPrefix::default();
        assert!(c.feed(&header("{}"), 9).is_err());
        // Not JSON inside the braces; the body ending inside the header.
        let mut c = SafetensorsPrefix::default();
        assert!(c.feed(&header("{nope}"), max).unwrap_err().contains("JSON"));
        let mut c = SafetensorsPrefix::default();
        c.feed(&header(r#"{"a":1}"#)[..10], max).unwrap();
        assert!(c.finish().is_err());
    }

    #[tokio::test]
    async fn a_body_that_is_no_safetensors_file_stops_at_its_first_bytes() {
        let dir = tempfile::tempdir().unwrap();
        // The stream never ends: only the first chunk can have been read.
        let endless = futures_util::stream::iter(std::iter::repeat_with(|| {
            Ok::<_, String>(Bytes::from_static(&[0x5a; 64]))
        }));
        let lim = BodyLimits {
            max_bytes: 1 << 40,
            idle_timeout: Duration::from_secs(5),
            total_timeout: Duration::from_secs(5),
        };
        let e = body_to_file(endless, dir.path(), lim, Some(SafetensorsPrefix::default()))
            .await
            .unwrap_err();
        assert!(matches!(e, BodyError::NotSafetensors(_)), "{e}");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "no file left"
        );
    }
}
