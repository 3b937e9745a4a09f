//! Tether's server: the zenoh node that hosts policies and certifies every
//! reply ([`serve`], through the `certificate` crate), the training hub that drives the
//! learner loop from sim workers over zenoh ([`hub`], its queue's order in
//! [`admission`]), health and metrics
//! ([`http`], [`state`]), the run store behind the dashboard ([`runs`],
//! [`dashboard`]), the portal glue ([`portal`]), the quick start
//! ([`quickstart`]), the benchmarks ([`bench`], [`portal_load`]) and the
//! allocator's one setting ([`allocator`]).

pub mod admission;
pub mod allocator;
pub mod bench;
pub mod dashboard;
pub mod http;
pub mod hub;
pub mod journal;
pub mod portal;
pub mod portal_load;
pub mod quickstart;
pub mod runs;
pub mod serve;
pub mod state;
