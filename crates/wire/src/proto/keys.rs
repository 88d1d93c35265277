//! The Zenoh key space (docs/PROTOCOL.md) and the ids robots put in it: one
//! validator ([`validate_id`]) and the [`SiteId`] / [`RobotId`] newtypes that
//! the registry, the service and the client all use.

/// First chunk of every FusionLoc key.
pub const PREFIX: &str = "fusionloc";
/// Key expression matching every server's liveliness token.
pub const SERVER_TOKENS: &str = "fusionloc/@server/*";
/// Key expression of every site's control messages between sharded servers
/// (`fusionloc/@control/site/<site>`; a chunk starting with `@` is never
/// matched by a robot-side `*`).
pub const SITE_CONTROL: &str = "fusionloc/@control/site/*";

/// Longest site or robot id accepted, bytes.
pub const MAX_ID_LEN: usize = 64;

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum KeyError {
    #[error("id is empty")]
    Empty,
    #[error("id is {0} bytes long, more than {MAX_ID_LEN}")]
    TooLong(usize),
    #[error("id {0:?} may only contain ASCII letters, digits, '-' and '_'")]
    BadChar(String),
    #[error("key {0:?} is not fusionloc/<site>/<robot>/<request|relocalize>")]
    BadShape(String),
}

/// Site, robot and server ids: 1 to 64 ASCII letters, digits, `-` or `_`.
/// This keeps them single, literal key-expression chunks (no `*`, `$`, `@`, `/`).
pub fn validate_id(id: &str) -> Result<(), KeyError> {
    if id.is_empty() {
        return Err(KeyError::Empty);
    }
    if id.len() > MAX_ID_LEN {
        return Err(KeyError::TooLong(id.len()));
    }
    if !id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
    {
        return Err(KeyError::BadChar(id.to_string()));
    }
    Ok(())
}

/// An id as an error message may echo it: an absurdly long (untrusted) one
/// cut after `MAX_ID_LEN + 1` characters, with `...`.
pub fn shown_id(id: &str) -> String {
    let mut shown: String = id.chars().take(MAX_ID_LEN + 1).collect();
    if shown.len() < id.len() {
        shown.push_str("...");
    }
    shown
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub struct $name(String);

        impl $name {
            /// Validates `id` ([`validate_id`]).
            pub fn new(id: impl Into<String>) -> Result<Self, KeyError> {
                let id = id.into();
                validate_id(&id)?;
                Ok(Self(id))
            }

            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl std::borrow::Borrow<str> for $name {
            fn borrow(&self) -> &str {
                &self.0
            }
        }

        impl std::str::FromStr for $name {
            type Err = KeyError;
            fn from_str(s: &str) -> Result<Self, KeyError> {
                Self::new(s)
            }
        }
    };
}

id_type!(
    /// A site id, valid as a key chunk (see [`validate_id`]).
    SiteId
);
id_type!(
    /// A robot id, valid as a key chunk (see [`validate_id`]).
    RobotId
);

/// `fusionloc/<site>/<robot>/request`: where a robot publishes requests.
pub fn request_key(site: &str, robot: &str) -> String {
    format!("{PREFIX}/{site}/{robot}/request")
}

/// `fusionloc/<site>/<robot>/pose`: where the server publishes responses.
pub fn pose_key(site: &str, robot: &str) -> String {
    format!("{PREFIX}/{site}/{robot}/pose")
}

/// `fusionloc/<site>/<robot>/relocalize`: the query form of a request.
pub fn query_key(site: &str, robot: &str) -> String {
    format!("{PREFIX}/{site}/{robot}/relocalize")
}

/// `fusionloc/@server/<id>`: a server's liveliness token.
pub fn server_token_key(server_id: &str) -> String {
    format!("{PREFIX}/@server/{server_id}")
}

/// `fusionloc/@control/site/<site>`: where a sharded server announces a
/// change to a site's models (a JSON `serve::SiteChange`).
pub fn site_control_key(site: &str) -> String {
    format!("{PREFIX}/@control/site/{site}")
}

/// The server id of a liveliness token key `fusionloc/@server/<id>`.
pub fn parse_server_token_key(key: &str) -> Option<&str> {
    let id = key.strip_prefix(PREFIX)?.strip_prefix("/@server/")?;
    validate_id(id).ok().map(|_| id)
}

/// Splits `fusionloc/<site>/<robot>/<leaf>` into validated `(site, robot)`.
pub fn parse_robot_key<'a>(key: &'a str, leaf: &str) -> Result<(&'a str, &'a str), KeyError> {
    let bad = || KeyError::BadShape(key.chars().take(200).collect());
    let mut it = key.split('/');
    let (Some(p), Some(site), Some(robot), Some(l), None) =
        (it.next(), it.next(), it.next(), it.next(), it.next())
    else {
        return Err(bad());
    };
    if p != PREFIX || l != leaf {
        return Err(bad());
    }
    validate_id(site)?;
    validate_id(robot)?;
    Ok((site, robot))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_and_keys() {
        assert!(validate_id("cafe-1_B").is_ok());
        assert_eq!(validate_id(""), Err(KeyError::Empty));
        assert!(validate_id("a*").is_err());
        assert!(validate_id("@x").is_err());
        assert!(validate_id("a/b").is_err());
        assert!(validate_id(&"x".repeat(65)).is_err());
        assert_eq!(
            parse_robot_key("fusionloc/s1/r2/request", "request"),
            Ok(("s1", "r2"))
        );
        assert!(parse_robot_key("fusionloc/s1/r2/pose", "request").is_err());
        assert!(parse_robot_key("fusionloc/s1/r2/request/x", "request").is_err());
        assert!(parse_robot_key("fusionloc/s$1/r2/request", "request").is_err());
        assert!(parse_robot_key("other/s1/r2/request", "request").is_err());
        assert_eq!(request_key("a", "b"), "fusionloc/a/b/request");
        assert_eq!(SiteId::new("cafe").unwrap().as_str(), "cafe");
        assert_eq!(RobotId::new(""), Err(KeyError::Empty));
        assert!("a b".parse::<SiteId>().is_err());
    }
}
