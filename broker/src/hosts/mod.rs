//! The swarm across hosts over zenoh (issue 15; docs/hosts.md): the hosts file and the
//! placement ([`file`]), what broker and daemons say ([`protocol`]), zenoh's lease and the daemons' heartbeat
//! ([`link`]), the `mlcd host` daemon
//! ([`daemon`]) and the broker's side of a run ([`remote`]). The samples themselves cross
//! in `mlcd_agents::gateway`. [`hook`] is all `mlcd run` calls, with or without the cargo
//! feature `hosts`.

#[cfg(feature = "hosts")]
pub mod daemon;
#[cfg(feature = "hosts")]
pub mod file;
#[cfg(feature = "hosts")]
pub mod link;
#[cfg(feature = "hosts")]
pub mod protocol;
#[cfg(feature = "hosts")]
pub mod remote;

/// The calls `mlcd run` and `mlcd host` make; without the `hosts` feature they refuse.
pub mod hook {
    use crate::error::CliError;
    use mlcd_agents::RunSpec;
    use mlcd_common::formation::Formation;
    use std::path::Path;

    /// The broker's side of a run across hosts.
    #[cfg(feature = "hosts")]
    pub type Remote = super::remote::Remote;
    /// The broker's side of a run across hosts (this build has none).
    #[cfg(not(feature = "hosts"))]
    pub type Remote = std::convert::Infallible;

    /// `--hosts FILE`: reads the file, places the nodes, shakes hands with every host and
    /// starts the run there and the broker's gateway. `None` without `--hosts`.
    #[cfg(feature = "hosts")]
    pub fn start(hosts: Option<&Path>, f: &Formation, spec: &RunSpec) -> Result<Option<Remote>, CliError> {
        let Some(path) = hosts else { return Ok(None) };
        let file = super::file::HostsFile::read(path)?;
        let sites = file.place(f)?;
        let mut r = Remote::connect(file, sites)?;
        r.spawn(spec)?;
        Ok(Some(r))
    }

    /// `--hosts FILE` in a build without the `hosts` feature: refused.
    #[cfg(not(feature = "hosts"))]
    pub fn start(hosts: Option<&Path>, _f: &Formation, _spec: &RunSpec) -> Result<Option<Remote>, CliError> {
        match hosts {
            None => Ok(None),
            Some(p) => Err(CliError::bad(anyhow::anyhow!(
                "--hosts {}: this mlcd was built without the `hosts` feature (zenoh)",
                p.display()
            ))),
        }
    }

    /// A remote node that failed (not a fault: an error exit), or physics' host lost: the
    /// run then ends.
    pub fn failure(r: &Option<Remote>) -> Option<String> {
        #[cfg(feature = "hosts")]
        return r.as_ref().and_then(|r| r.failure());
        #[cfg(not(feature = "hosts"))]
        return r.as_ref().map(|r| match *r {});
    }

    /// A node's name and, with `--hosts`, its host: `agent-20 on host b`.
    pub fn where_runs(r: &Option<Remote>, kind: mlcd_agents::NodeKind) -> String {
        #[cfg(feature = "hosts")]
        if let Some(h) = r.as_ref().and_then(|r| r.host_name(kind)) {
            return format!("{} on host {h}", kind.node_name());
        }
        #[cfg(not(feature = "hosts"))]
        let _ = r.as_ref().map(|r| match *r {});
        kind.node_name()
    }

    /// Hands the fleet the hosts' nodes: `--kill`, `--stop`, `--chaos`, the watchdog and the
    /// restarts reach them through their daemons; their deaths come back as faults.
    pub fn attach(r: &Option<Remote>, fleet: &mut crate::launch::nodes::Fleet) {
        #[cfg(feature = "hosts")]
        if let Some(r) = r {
            fleet.attach_remote(Box::new(r.orders()), &r.kinds());
        }
        #[cfg(not(feature = "hosts"))]
        let _ = (r.as_ref().map(|r| match *r {}), fleet);
    }

    /// After the broker's STOP: tells the hosts the run is over.
    pub fn end(r: &Option<Remote>) {
        #[cfg(feature = "hosts")]
        if let Some(r) = r {
            r.end();
        }
        #[cfg(not(feature = "hosts"))]
        let _ = r.as_ref().map(|r| match *r {});
    }

    /// After the run: waits for the hosts' parts to end and copies their nodes' profiles
    /// into `out/profile/`; the hosts that did not report within the guard.
    pub fn finish(r: &mut Option<Remote>, out: &Path) -> Vec<String> {
        #[cfg(feature = "hosts")]
        return r.as_mut().map(|r| r.finish(out, std::time::Duration::from_secs(15))).unwrap_or_default();
        #[cfg(not(feature = "hosts"))]
        return r.as_mut().map(|r| match *r {}).unwrap_or_else(|| {
            let _ = out;
            Vec::new()
        });
    }

    /// `runtime.hosts` of `summary.json` (`None` on one host).
    pub fn summary(r: &Option<Remote>, f: &Formation) -> Option<crate::output::summary::HostsSummary> {
        #[cfg(feature = "hosts")]
        return r.as_ref().map(|r| r.summary(f));
        #[cfg(not(feature = "hosts"))]
        return r.as_ref().map(|r| {
            let _ = f;
            match *r {}
        });
    }

    /// issue 15 latency: dense agent → site and the planner's site (`None` on one host).
    pub fn hop_sites(r: &Option<Remote>) -> Option<(Vec<usize>, usize)> {
        #[cfg(feature = "hosts")]
        return r.as_ref().map(|r| (r.sites.agent.clone(), r.sites.planner));
        #[cfg(not(feature = "hosts"))]
        return r.as_ref().map(|r| match *r {});
    }

    /// How many node processes the hosts run (0 on one host).
    pub fn nodes(r: &Option<Remote>) -> usize {
        #[cfg(feature = "hosts")]
        return r.as_ref().map_or(0, |r| r.nodes.iter().map(Vec::len).sum());
        #[cfg(not(feature = "hosts"))]
        return r.as_ref().map_or(0, |r| match *r {});
    }

    /// `mlcd host`.
    pub fn host(args: &crate::cli::HostArgs) -> crate::error::CmdResult {
        #[cfg(feature = "hosts")]
        return super::daemon::run(args);
        #[cfg(not(feature = "hosts"))]
        return Err(CliError::bad(anyhow::anyhow!(
            "mlcd host{}: this mlcd was built without the `hosts` feature (zenoh)",
            args.name.as_deref().map(|n| format!(" --name {n}")).unwrap_or_default()
        )));
    }
}
