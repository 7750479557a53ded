//! Launching a run: its namespace ([`namespace`]), its services ([`services`]) and its
//! nodes as processes or threads ([`nodes`]).

pub mod namespace;
pub mod nodes;
pub mod services;
pub mod supervise;
