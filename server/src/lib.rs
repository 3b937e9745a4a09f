pub mod bench;
pub mod http;
pub mod hub;
pub mod learner;
pub mod serve;
pub mod state;
pub mod trust_region;
