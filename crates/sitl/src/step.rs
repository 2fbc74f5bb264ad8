//! `tern step`: attitude steps against any MAVLink vehicle.
#![allow(missing_docs)]

/// Arguments of `tern step`.
#[derive(clap::Args, Debug)]
pub struct StepArgs {}

/// Runs `tern step`.
pub fn main(_a: StepArgs) -> std::process::ExitCode {
    std::process::ExitCode::from(1)
}
