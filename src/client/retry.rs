//! The client's retry policy: when a server dies or a site moves between
//! servers (sharding, docs/OPERATIONS.md), a request can time out or be
//! answered "try again"; [`RobotClient::relocalize_retrying`] sends it
//! again, with backoff, within one overall deadline.
//!
//! What is retried ([`RetryPolicy::is_retryable`]): no answer in time
//! ([`ClientError::Timeout`]), a transport failure (e.g. Zenoh's own
//! `Timeout` error reply, or no route while a site is being handed over),
//! and the server statuses that say "not now": `OVERLOADED`,
//! `SHUTTING_DOWN` and `NO_ACTIVE_MODEL` (a server that just took a site
//! over and is still loading it). Never retried: a definitive answer (a
//! pose, LOW_CONFIDENCE, or an error about the request itself such as
//! `INVALID_SCAN`, `UNDECODABLE_IMAGE`, `UNKNOWN_SITE`,
//! `DEADLINE_EXCEEDED`, `INTERNAL`), a reply that does not decode, and a bad
//! id. Each attempt is a new request with a fresh `request_id`, so a late
//! reply to an earlier attempt is never taken for the answer to a later one.

use super::{ClientError, Relocalization, RequestOptions, RobotClient};
use crate::proto::Status;
use crate::sensor::{ImageFormat, LaserScan};
use std::time::{Duration, Instant};

/// How [`RobotClient::relocalize_retrying`] retries (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// Attempts after the first one (0: no retries).
    pub retries: u32,
    /// Wait before the first retry; doubled after each retry up to
    /// `max_backoff`. Each wait is drawn uniformly from half to all of it
    /// (jitter: robots that failed together do not retry together).
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
    /// Overall budget from the first send: no retry starts after it, and
    /// each retry's timeout is cut to what is left of it (the first
    /// attempt always waits its full `timeout`).
    pub deadline: Duration,
}

impl Default for RetryPolicy {
    /// 3 retries, 50 ms doubling to at most 1 s, within 10 s.
    fn default() -> Self {
        Self {
            retries: 3,
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(1),
            deadline: Duration::from_secs(10),
        }
    }
}

impl RetryPolicy {
    /// One attempt, no retry.
    pub fn none() -> Self {
        Self {
            retries: 0,
            ..Self::default()
        }
    }

    /// The default backoff with `retries` retries within `deadline`.
    pub fn new(retries: u32, deadline: Duration) -> Self {
        Self {
            retries,
            deadline,
            ..Self::default()
        }
    }

    /// Whether an attempt that failed with `e` may be sent again.
    pub fn is_retryable(e: &ClientError) -> bool {
        match e {
            ClientError::Timeout(_) | ClientError::Transport(_) => true,
            ClientError::Server { status, .. } => matches!(
                status,
                Status::Overloaded | Status::ShuttingDown | Status::NoActiveModel
            ),
            ClientError::InvalidId(_) | ClientError::BadReply(_) => false,
        }
    }

    /// The longest wait before retry number `retry` (1 = the first retry).
    pub fn backoff(&self, retry: u32) -> Duration {
        let doublings = retry.saturating_sub(1).min(20);
        self.initial_backoff
            .saturating_mul(1u32 << doublings)
            .min(self.max_backoff)
    }
}

/// The outcome of [`RobotClient::relocalize_retrying`].
#[derive(Debug)]
pub struct Retried {
    /// The last attempt's result.
    pub result: Result<Relocalization, ClientError>,
    /// Requests sent (1 + retries).
    pub attempts: u32,
    /// Why each retried attempt failed, in order.
    pub failed_attempts: Vec<ClientError>,
}

impl RobotClient {
    /// [`RobotClient::relocalize_with`], retried per `policy`: each attempt
    /// waits at most `timeout` (cut to the policy's deadline).
    pub async fn relocalize_retrying(
        &self,
        image: &[u8],
        format: ImageFormat,
        scan: &LaserScan,
        timeout: Duration,
        opts: RequestOptions,
        policy: &RetryPolicy,
    ) -> Retried {
        let start = Instant::now();
        let mut failed_attempts = Vec::new();
        let mut attempts = 0u32;
        loop {
            let left = policy.deadline.saturating_sub(start.elapsed());
            let this_timeout = if attempts == 0 {
                timeout
            } else {
                timeout.min(left)
            };
            attempts += 1;
            let r = self
                .relocalize_with(image, format, scan, this_timeout, opts)
                .await;
            let e = match r {
                Ok(r) => {
                    return Retried {
                        result: Ok(r),
                        attempts,
                        failed_attempts,
                    }
                }
                Err(e) => e,
            };
            let retry = attempts; // the retry this would be
            let wait = policy
                .backoff(retry)
                .mul_f64(0.5 + rand::random::<f64>() * 0.5);
            let left = policy.deadline.saturating_sub(start.elapsed());
            if retry > policy.retries || !RetryPolicy::is_retryable(&e) || wait >= left {
                return Retried {
                    result: Err(e),
                    attempts,
                    failed_attempts,
                };
            }
            tracing::debug!(robot = %self.robot(), attempt = attempts, error = %e, "retrying");
            failed_attempts.push(e);
            tokio::time::sleep(wait).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_transient_failures_are_retried() {
        let server = |status| ClientError::Server {
            status,
            message: String::new(),
        };
        assert!(RetryPolicy::is_retryable(&ClientError::Timeout(
            Duration::from_secs(1)
        )));
        assert!(RetryPolicy::is_retryable(&ClientError::Transport(
            "query failed: Timeout".into()
        )));
        for s in [
            Status::Overloaded,
            Status::ShuttingDown,
            Status::NoActiveModel,
        ] {
            assert!(RetryPolicy::is_retryable(&server(s)), "{s:?}");
        }
        for s in [
            Status::InvalidScan,
            Status::UndecodableImage,
            Status::MalformedMessage,
            Status::UnknownSite,
            Status::DeadlineExceeded,
            Status::Internal,
            Status::PayloadTooLarge,
        ] {
            assert!(!RetryPolicy::is_retryable(&server(s)), "{s:?}");
        }
        assert!(!RetryPolicy::is_retryable(&ClientError::BadReply(
            "x".into()
        )));
    }

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let p = RetryPolicy {
            retries: 10,
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_millis(300),
            deadline: Duration::from_secs(5),
        };
        let b: Vec<u128> = (1..=5).map(|i| p.backoff(i).as_millis()).collect();
        assert_eq!(b, vec![50, 100, 200, 300, 300]);
        assert_eq!(p.backoff(u32::MAX), Duration::from_millis(300));
        assert_eq!(RetryPolicy::none().retries, 0);
    }
}
