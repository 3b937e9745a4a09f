pub mod learner;
pub mod serve;
pub mod trust_region;
