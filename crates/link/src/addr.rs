//! Endpoint strings in the `udpin:` / `udpout:` style of MAVProxy and pymavlink.

use std::net::{SocketAddr, ToSocketAddrs};

/// A UDP endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    /// Listen here (bind) and answer whoever talks to us.
    In(SocketAddr),
    /// Send there (a peer that listens).
    Out(SocketAddr),
}

impl Endpoint {
    /// The address either way.
    pub fn addr(&self) -> SocketAddr {
        match self {
            Endpoint::In(a) | Endpoint::Out(a) => *a,
        }
    }
}

/// Why an endpoint was refused.
#[derive(Debug, thiserror::Error)]
pub enum AddrError {
    /// The host did not resolve, or the port is not one.
    #[error("{text}: {source}")]
    Resolve {
        /// The endpoint as given.
        text: String,
        /// What the resolver said.
        source: std::io::Error,
    },
    /// It resolved to no address at all.
    #[error("{0}: no address")]
    NoAddress(String),
}

/// Parses `udpin:HOST:PORT`, `udpout:HOST:PORT` or `udp:HOST:PORT` (= in). A bare
/// `HOST:PORT` takes `default_in` to choose.
pub fn parse(s: &str, default_in: bool) -> Result<Endpoint, AddrError> {
    let (kind, rest) = match s.split_once(':') {
        Some(("udpin", r)) | Some(("udp", r)) => (Some(true), r),
        Some(("udpout", r)) => (Some(false), r),
        _ => (None, s),
    };
    let addr = rest
        .to_socket_addrs()
        .map_err(|source| AddrError::Resolve {
            text: s.to_string(),
            source,
        })?
        .find(|a| a.is_ipv4())
        .or_else(|| rest.to_socket_addrs().ok().and_then(|mut i| i.next()))
        .ok_or_else(|| AddrError::NoAddress(s.to_string()))?;
    Ok(if kind.unwrap_or(default_in) {
        Endpoint::In(addr)
    } else {
        Endpoint::Out(addr)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_three_styles() {
        assert_eq!(
            parse("udpin:0.0.0.0:18570", false).unwrap(),
            Endpoint::In("0.0.0.0:18570".parse().unwrap())
        );
        assert_eq!(
            parse("udpout:127.0.0.1:14550", true).unwrap(),
            Endpoint::Out("127.0.0.1:14550".parse().unwrap())
        );
        assert_eq!(
            parse("127.0.0.1:9", false).unwrap(),
            Endpoint::Out("127.0.0.1:9".parse().unwrap())
        );
        assert!(matches!(
            parse("udpout:nonsense", true),
            Err(AddrError::Resolve { .. })
        ));
    }
}
