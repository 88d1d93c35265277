//! The fleet server.

pub mod admin;
