//! The address the view listens on: `host:port`, loopback by default.

use std::net::{SocketAddr, ToSocketAddrs};

/// The default: loopback only, so nobody else on the network sees the run.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8750";

/// A resolved listen address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ListenAddr {
    /// As the user wrote it (shown in the URL).
    pub text: String,
    /// What it resolved to (the first is bound).
    pub addrs: Vec<SocketAddr>,
}

#[derive(Debug, thiserror::Error)]
pub enum AddrError {
    #[error("live view address {text:?} is not host:port ({source})")]
    Invalid {
        text: String,
        source: std::io::Error,
    },
    #[error("live view address {text:?} resolves to no address")]
    Nothing { text: String },
}

impl ListenAddr {
    /// Parses and resolves `host:port` (an IPv6 host in brackets: `[::1]:8750`).
    pub fn parse(text: &str) -> Result<Self, AddrError> {
        let addrs: Vec<SocketAddr> = text
            .to_socket_addrs()
            .map_err(|source| AddrError::Invalid {
                text: text.to_string(),
                source,
            })?
            .collect();
        if addrs.is_empty() {
            return Err(AddrError::Nothing {
                text: text.to_string(),
            });
        }
        Ok(Self {
            text: text.to_string(),
            addrs,
        })
    }

    /// Whether every address it resolves to is a loopback address.
    pub fn is_loopback(&self) -> bool {
        self.addrs.iter().all(|a| a.ip().is_loopback())
    }

    /// The page's URL for a person to open.
    pub fn url(&self) -> String {
        format!("http://{}/", self.text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_loopback() {
        let a = ListenAddr::parse(DEFAULT_ADDR).unwrap();
        assert!(a.is_loopback());
        assert_eq!(a.url(), "http://127.0.0.1:8750/");
        assert!(ListenAddr::parse("[::1]:9000").unwrap().is_loopback());
    }

    #[test]
    fn any_address_is_not_loopback() {
        assert!(!ListenAddr::parse("0.0.0.0:8750").unwrap().is_loopback());
        assert!(!ListenAddr::parse("192.0.2.7:80").unwrap().is_loopback());
    }

    #[test]
    fn bad_addresses_are_named() {
        for bad in ["8750", "127.0.0.1", "127.0.0.1:99999", "localhost:port"] {
            let e = ListenAddr::parse(bad).unwrap_err();
            assert!(e.to_string().contains(bad), "{e}");
        }
    }
}
