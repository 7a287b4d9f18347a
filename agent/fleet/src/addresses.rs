//! Server lists (`host:port`, comma-separated, optionally `dns:///host:port`) and their
//! resolution: an IP address is one server, a name one server per address it resolves to.
use anyhow::{bail, Context, Result};
use std::sync::Arc;

/// Looks up a `host:port` name: the `ip:port` addresses it names now (e.g. the ready pods of a
/// Kubernetes headless service). Called again on every reconnection and every
/// `FleetOptions::refresh`; tests inject their own.
pub type Resolver = Arc<dyn Fn(&str) -> std::io::Result<Vec<String>> + Send + Sync>;

/// The system's resolver (getaddrinfo), addresses sorted and deduplicated.
pub fn system_resolver() -> Resolver {
    Arc::new(|hostport: &str| {
        use std::net::ToSocketAddrs;
        let mut v: Vec<String> = hostport.to_socket_addrs()?.map(|a| a.to_string()).collect();
        v.sort();
        v.dedup();
        Ok(v)
    })
}

/// One entry of `--servers`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ServerEntry {
    /// An IP address and port: one server, for the whole run.
    Addr(String),
    /// A host name and port: one server per address it resolves to, followed as that changes.
    Name(String),
}

/// Parses `--servers` (comma-separated `host:port`, optionally `dns:///host:port`).
pub fn parse_servers(list: &str) -> Result<Vec<ServerEntry>> {
    let mut out = Vec::new();
    for entry in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let hostport = entry.strip_prefix("dns:///").unwrap_or(entry);
        let Some((host, port)) = hostport.rsplit_once(':') else {
            bail!("--servers: {entry:?} is not host:port (e.g. 127.0.0.1:50051 or envs.default.svc:50051)");
        };
        port.parse::<u16>()
            .with_context(|| format!("--servers: port of {entry:?} must be a number 1..65535"))?;
        if host.is_empty() {
            bail!("--servers: {entry:?} has no host (e.g. 127.0.0.1:50051)");
        }
        if host.parse::<std::net::IpAddr>().is_ok() || host.starts_with('[') {
            out.push(ServerEntry::Addr(hostport.to_string()));
        } else {
            out.push(ServerEntry::Name(hostport.to_string()));
        }
    }
    if out.is_empty() {
        bail!("--servers: give at least one host:port");
    }
    Ok(out)
}

/// Expands `--servers`: each entry is `host:port`; a host name that resolves to several
/// addresses (a Kubernetes headless service) becomes one server per address.
pub fn resolve_servers(list: &str) -> Result<Vec<String>> {
    let resolver = system_resolver();
    let mut out = Vec::new();
    for entry in parse_servers(list)? {
        match entry {
            ServerEntry::Addr(a) => out.push(a),
            ServerEntry::Name(hp) => {
                let v =
                    resolver(&hp).with_context(|| format!("--servers: cannot resolve {hp:?}"))?;
                if v.is_empty() {
                    bail!("--servers: {hp:?} resolves to no address");
                }
                out.extend(v);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolves_lists_and_names() {
        let v = resolve_servers("127.0.0.1:5000, 127.0.0.1:5001").unwrap();
        assert_eq!(v, vec!["127.0.0.1:5000", "127.0.0.1:5001"]);
        let v = resolve_servers("localhost:5000").unwrap();
        assert!(v.iter().all(|a| a.ends_with(":5000")), "{v:?}");
        assert!(!v.is_empty());
        assert!(resolve_servers("nohostport").is_err());
        assert!(resolve_servers("127.0.0.1:notaport").is_err());
        assert!(resolve_servers("").is_err());
        assert_eq!(
            parse_servers("dns:///envs.svc:50051,[::1]:7,10.0.0.1:8").unwrap(),
            vec![
                ServerEntry::Name("envs.svc:50051".into()),
                ServerEntry::Addr("[::1]:7".into()),
                ServerEntry::Addr("10.0.0.1:8".into()),
            ]
        );
        assert!(parse_servers(":5000").is_err());
    }
}
