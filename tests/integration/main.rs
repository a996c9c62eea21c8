//! The integration tests, in one binary: one link of the library and OpenCV, and the
//! pipeline runs that several tests read (the sample, tabb1) made once and shared
//! ([`common::sample_run`], [`common::tabb1_run`]).

mod common;

mod architecture;
mod calibrate;
mod classical;
mod cli;
mod frontend;
mod fuzz;
mod golden;
mod motion;
mod other_labs;
mod poses;
mod projective;
mod render;
mod report;
mod robustness;
mod runner;
