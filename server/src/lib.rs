pub mod learner;
pub mod trust_region;
