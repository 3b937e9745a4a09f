//! The simulator's integration tests, one binary with a module per subject
//! (each test binary links the whole simulator and its planners, so one link
//! instead of nine).

mod cli;
mod common;
mod contacts_and_shield;
mod held_out;
mod maps;
mod perturbations;
mod planners;
mod suite;
mod terminations;
mod world;
