//! FusionLoc's wire formats, without a transport: [`proto`] (the protobuf
//! protocol robots speak, its Zenoh key space and the one id rule) and
//! [`ros`] (ROS 2 message types, CDR, MCAP bags, REP-2011 type hashes and
//! rmw_zenoh's keys, attachments and liveliness tokens). Sits on
//! `fusionloc-sensor` only; nothing here opens a session or a socket.

pub mod proto;
pub mod ros;

// `crate::sensor::...` inside this crate.
use fusionloc_sensor::sensor;
