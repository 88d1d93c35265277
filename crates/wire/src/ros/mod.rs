//! ROS 2 interop shared by the bag importer/writer and the ROS 2 transport:
//! the message types ([`msg`]) with their ROS names and `.msg` definitions,
//! the CDR wire format ([`cdr`]), conversions to and from the crate's own
//! sensor types ([`convert`]), an MCAP bag writer ([`bag`]), REP-2011 type
//! hashes ([`typehash`]) and rmw_zenoh's key, attachment and liveliness
//! conventions ([`rmw`]; no Zenoh here, the transports declare them).
//!
//! Each submodule is a namespace (nothing is re-exported here).
//!
//! Frames follow REP 103/105: `map` (the site's map frame), `odom`,
//! `base_link` (the robot frame of docs/DATASET.md: x forward, y left) and
//! the sensors' frames below it.

pub mod bag;
pub mod cdr;
pub mod convert;
pub mod msg;
pub mod rmw;
pub mod tf;
pub mod typehash;
