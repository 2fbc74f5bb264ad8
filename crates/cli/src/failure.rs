//! Why a `tern` command failed, and so its exit code: the one place the binary maps an
//! error to one ([`exit`]).

use std::process::ExitCode;
use tern_sitl::SitlError;

/// A command's failure.
#[derive(Debug)]
pub enum Failure {
    /// What the user gave is refused (a scenario, a flag, a file's contents): exit 2.
    Input(String),
    /// The run did not complete (a file not written, a flight that failed, the machine):
    /// exit 1.
    Run(String),
    /// Already said where it belongs (a report that printed its own verdict): exit 1,
    /// nothing more on stderr.
    Quiet,
}

impl Failure {
    /// Bad input, said as `e` says it.
    pub fn input(e: impl std::fmt::Display) -> Self {
        Self::Input(e.to_string())
    }

    /// A failed run, said as `e` says it.
    pub fn run(e: impl std::fmt::Display) -> Self {
        Self::Run(e.to_string())
    }

    /// The process exit code.
    pub fn code(&self) -> u8 {
        match self {
            Self::Input(_) => 2,
            Self::Run(_) | Self::Quiet => 1,
        }
    }
}

impl From<SitlError> for Failure {
    fn from(e: SitlError) -> Self {
        match e.exit_code() {
            2 => Self::Input(e.to_string()),
            _ => Self::Run(e.to_string()),
        }
    }
}

/// What a command returns.
pub type Outcome = Result<(), Failure>;

/// The process's exit: success, or the failure on stderr and its code.
pub fn exit(r: Outcome) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            match &f {
                Failure::Input(m) | Failure::Run(m) => eprintln!("error: {m}"),
                Failure::Quiet => {}
            }
            ExitCode::from(f.code())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_is_two_and_the_rest_one() {
        assert_eq!(Failure::input("x").code(), 2);
        assert_eq!(Failure::run("x").code(), 1);
        assert_eq!(Failure::Quiet.code(), 1);
        assert_eq!(Failure::from(SitlError::Input("x".into())).code(), 2);
        assert_eq!(Failure::from(SitlError::Flight("x".into())).code(), 1);
        let io = SitlError::io("bind")(std::io::Error::other("taken"));
        assert!(matches!(Failure::from(io), Failure::Run(m) if m == "bind: taken"));
    }
}
