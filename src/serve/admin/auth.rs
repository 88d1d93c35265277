//! Bearer tokens for the mutating endpoints.
//!
//! Tokens are compared in constant time (over their sha256 digests, so the
//! length is not leaked either) and never logged; only a token's *name* is
//! recorded, e.g. as `uploaded_by`.

use axum::http::HeaderMap;
use sha2::{Digest, Sha256};
use std::net::SocketAddr;
use subtle::ConstantTimeEq;

use super::error::ApiError;
use crate::serve::config::Token;

/// The set of accepted tokens.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    digests: Vec<(String, [u8; 32])>,
}

#[derive(Debug, thiserror::Error)]
pub enum BindError {
    #[error("refusing to serve the admin API on non-loopback address {0} without a bearer token: set FUSIONLOC_ADMIN_TOKEN or [[admin.tokens]] in the config")]
    NoTokenOnPublicAddress(SocketAddr),
    #[error("admin token '{0}' is empty")]
    EmptyToken(String),
}

impl Tokens {
    pub fn new(tokens: &[Token]) -> Result<Self, BindError> {
        let mut digests = Vec::with_capacity(tokens.len());
        for t in tokens {
            if t.token.is_empty() {
                return Err(BindError::EmptyToken(t.name.clone()));
            }
            digests.push((t.name.clone(), Sha256::digest(t.token.as_bytes()).into()));
        }
        Ok(Self { digests })
    }

    pub fn is_empty(&self) -> bool {
        self.digests.is_empty()
    }

    /// Refuses a non-loopback address when no token is configured.
    pub fn check_bind(&self, addr: SocketAddr) -> Result<(), BindError> {
        if self.is_empty() && !addr.ip().is_loopback() {
            return Err(BindError::NoTokenOnPublicAddress(addr));
        }
        Ok(())
    }

    /// The name of the token presented in `Authorization: Bearer ...`.
    /// With no tokens configured (loopback only), every caller is `anonymous`.
    pub fn authorize(&self, headers: &HeaderMap) -> Result<String, ApiError> {
        if self.is_empty() {
            return Ok("anonymous".to_string());
        }
        let value = headers
            .get(axum::http::header::AUTHORIZATION)
            .ok_or_else(|| ApiError::Unauthorized("missing Authorization: Bearer token".into()))?
            .to_str()
            .map_err(|_| ApiError::Unauthorized("malformed Authorization header".into()))?;
        let presented = value
            .strip_prefix("Bearer ")
            .ok_or_else(|| ApiError::Unauthorized("Authorization must be 'Bearer <token>'".into()))?
            .trim();
        let digest: [u8; 32] = Sha256::digest(presented.as_bytes()).into();
        let mut found: Option<&str> = None;
        // Compare against every token so timing does not reveal which one matched.
        for (name, d) in &self.digests {
            if bool::from(d.ct_eq(&digest)) && found.is_none() {
                found = Some(name);
            }
        }
        found
            .map(str::to_string)
            .ok_or_else(|| ApiError::Unauthorized("invalid bearer token".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_authorize_by_name_and_refuse_others() {
        let t = Tokens::new(&[Token {
            name: "ops".into(),
            token: "s3cret".into(),
        }])
        .unwrap();
        let mut h = HeaderMap::new();
        assert!(t.authorize(&h).is_err());
        h.insert("authorization", "Bearer s3cret".parse().unwrap());
        assert_eq!(t.authorize(&h).unwrap(), "ops");
        h.insert("authorization", "Bearer s3cres".parse().unwrap());
        assert!(t.authorize(&h).is_err());
        h.insert("authorization", "Basic s3cret".parse().unwrap());
        assert!(t.authorize(&h).is_err());
        assert!(!format!(
            "{:?}",
            Token {
                name: "a".into(),
                token: "zzz".into()
            }
        )
        .contains("zzz"));
    }

    #[test]
    fn public_bind_needs_a_token() {
        let none = Tokens::default();
        assert!(none.check_bind("127.0.0.1:8080".parse().unwrap()).is_ok());
        assert!(none.check_bind("0.0.0.0:8080".parse().unwrap()).is_err());
        let some = Tokens::new(&[Token {
            name: "a".into(),
            token: "b".into(),
        }])
        .unwrap();
        assert!(some.check_bind("0.0.0.0:8080".parse().unwrap()).is_ok());
    }
}
