//! A run that spans hosts: the topology's `[hosts.<name>]` sections, which host runs what, and
//! the report an actor host sends the learner host at its end, so the learner host reconciles
//! remote actors from their own counts (docs/hosts.md).

use crate::ledger::LifeLedger;
use crate::reports::ActorReport;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What a host runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// The replay server and the learner: batches and priorities stay in this host's shared
    /// memory, so the two are never split.
    Learner,
    /// The actors named in `actors`.
    Actors,
}

/// One `[hosts.<name>]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostConfig {
    pub roles: Vec<Role>,
    /// The actor indices this host runs (with the role "actors").
    #[serde(default)]
    pub actors: Vec<usize>,
    /// The learner host's Zenoh endpoint, which the actor hosts connect to
    /// (`tcp/<address>:<port>`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub endpoint: Option<String>,
    /// Where the learner host listens, when not on `endpoint` itself (e.g. `tcp/0.0.0.0:7447`
    /// behind a NAT or on several interfaces).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub listen: Option<String>,
}

impl HostConfig {
    pub fn has(&self, role: Role) -> bool {
        self.roles.contains(&role)
    }
}

/// The hosts of a topology, by name (empty: everything on this host).
pub type Hosts = BTreeMap<String, HostConfig>;

/// A `[hosts]` section that cannot run: the field, its value and what was expected (the
/// topology's `ConfigError::Invalid` carries the same three).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("field `{field}`: value {value}, expected {expected}")]
pub struct InvalidHosts {
    pub field: String,
    pub value: String,
    pub expected: String,
}

fn invalid(field: String, value: impl std::fmt::Display, expected: &str) -> InvalidHosts {
    InvalidHosts {
        field,
        value: value.to_string(),
        expected: expected.to_string(),
    }
}

/// A host name goes into channel names (`<run>.<host>`), file names and namespace names.
fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 32
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// `tcp/<address>:<port>` with a port: the only transport the bridge is built with.
fn valid_endpoint(endpoint: &str) -> bool {
    endpoint
        .strip_prefix("tcp/")
        .and_then(|rest| rest.rsplit_once(':'))
        .is_some_and(|(address, port)| !address.is_empty() && port.parse::<u16>().is_ok())
}

/// Exactly one host has the learner role and an endpoint; every actor index below `count`
/// runs on exactly one host that has the actors role.
pub fn validate(hosts: &Hosts, actor_count: usize) -> Result<(), InvalidHosts> {
    if hosts.is_empty() {
        return Ok(());
    }
    let mut owner: Vec<Option<&str>> = vec![None; actor_count];
    for (name, host) in hosts {
        let field = |f: &str| format!("hosts.{name}.{f}");
        if !valid_name(name) {
            return Err(invalid(
                format!("hosts.{name}"),
                format!("{name:?}"),
                "a host name of 1–32 ASCII letters, digits, '-' or '_'",
            ));
        }
        if host.roles.is_empty() {
            return Err(invalid(
                field("roles"),
                "[]",
                "one or both of \"learner\" and \"actors\"",
            ));
        }
        if host.has(Role::Actors) == host.actors.is_empty() {
            return Err(invalid(
                field("actors"),
                format!("{:?}", host.actors),
                "the actor indices of a host with the role \"actors\" (and none without it)",
            ));
        }
        for &actor in &host.actors {
            let Some(slot) = owner.get_mut(actor) else {
                return Err(invalid(
                    field("actors"),
                    actor,
                    &format!("an actor index below actors.count = {actor_count}"),
                ));
            };
            if let Some(other) = slot.replace(name) {
                return Err(invalid(
                    field("actors"),
                    actor,
                    &format!("an actor no other host runs (hosts.{other} runs it too)"),
                ));
            }
        }
        for (key, value) in [("endpoint", &host.endpoint), ("listen", &host.listen)] {
            if let Some(endpoint) = value {
                if !valid_endpoint(endpoint) {
                    return Err(invalid(
                        field(key),
                        format!("{endpoint:?}"),
                        "a Zenoh TCP endpoint \"tcp/<address>:<port>\"",
                    ));
                }
            }
        }
    }
    let learners: Vec<&String> = hosts
        .iter()
        .filter(|(_, h)| h.has(Role::Learner))
        .map(|(n, _)| n)
        .collect();
    if learners.len() != 1 {
        return Err(invalid(
            "hosts".into(),
            format!(
                "{} hosts with the role \"learner\" ({learners:?})",
                learners.len()
            ),
            "exactly one (the replay server and the learner share its memory)",
        ));
    }
    let learner = &hosts[learners[0]];
    if learner.endpoint.is_none() {
        return Err(invalid(
            format!("hosts.{}.endpoint", learners[0]),
            "none",
            "the learner host's Zenoh endpoint, which the actor hosts connect to",
        ));
    }
    if let Some(actor) = owner.iter().position(Option::is_none) {
        return Err(invalid(
            "hosts".into(),
            format!("no host runs actor {actor}"),
            &format!("every actor index below actors.count = {actor_count} on one host"),
        ));
    }
    Ok(())
}

/// The name and section of the host with the learner role (hosts validated, not empty).
pub fn learner_host(hosts: &Hosts) -> Option<(&str, &HostConfig)> {
    hosts
        .iter()
        .find(|(_, h)| h.has(Role::Learner))
        .map(|(n, h)| (n.as_str(), h))
}

/// The host that runs `actor` (None: a topology without hosts).
pub fn host_of(hosts: &Hosts, actor: usize) -> Option<&str> {
    hosts
        .iter()
        .find(|(_, h)| h.actors.contains(&actor))
        .map(|(n, _)| n.as_str())
}

/// The actors the learner host does not run, in index order.
pub fn remote_actors(hosts: &Hosts) -> Vec<usize> {
    let Some((learner, _)) = learner_host(hosts) else {
        return Vec::new();
    };
    let mut actors: Vec<usize> = hosts
        .iter()
        .filter(|(n, _)| n.as_str() != learner)
        .flat_map(|(_, h)| h.actors.iter().copied())
        .collect();
    actors.sort_unstable();
    actors
}

/// The channel namespace of an actor host's processes in run `run_id`: two hosts that share
/// one `/dev/shm` (network namespaces of one machine) never meet in shared memory.
pub fn host_run_id(run_id: &str, host: &str) -> String {
    format!("{run_id}.{host}")
}

/// The file an actor host writes at its end in its own folder, and its bridge carries to the
/// learner host byte for byte.
pub const HOST_REPORT: &str = "host-report.json";

/// Where the learner host keeps the report of host `name` (in its run folder).
pub fn received_host_report(run_dir: &std::path::Path, name: &str) -> std::path::PathBuf {
    run_dir.join("hosts").join(format!("{name}.json"))
}

/// What an actor host tells the learner host at its end: each of its actors' lives as their
/// ledgers counted them, how the host's launcher saw each life end, and the last life's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostReport {
    pub host: String,
    pub actors: Vec<RemoteActor>,
    /// Whether the host stopped because the learner said it had finished (false: interrupted
    /// on its own, or an actor failed).
    pub learner_finished: bool,
    pub failure: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteActor {
    pub id: usize,
    pub ledgers: Vec<LifeLedger>,
    pub ended: Vec<String>,
    pub report: Option<ActorReport>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(roles: &[Role], actors: &[usize], endpoint: Option<&str>) -> HostConfig {
        HostConfig {
            roles: roles.to_vec(),
            actors: actors.to_vec(),
            endpoint: endpoint.map(String::from),
            listen: None,
        }
    }

    fn two_hosts() -> Hosts {
        Hosts::from([
            (
                "learner".to_string(),
                host(&[Role::Learner], &[], Some("tcp/10.0.0.1:7447")),
            ),
            ("a1".to_string(), host(&[Role::Actors], &[0, 1], None)),
        ])
    }

    fn error(hosts: &Hosts, count: usize) -> String {
        validate(hosts, count).unwrap_err().to_string()
    }

    #[test]
    fn hosts_name_who_runs_what_and_refuse_what_cannot_run() {
        let hosts = two_hosts();
        validate(&hosts, 2).unwrap();
        assert_eq!(learner_host(&hosts).unwrap().0, "learner");
        assert_eq!(host_of(&hosts, 1), Some("a1"));
        assert_eq!(remote_actors(&hosts), vec![0, 1]);
        validate(&Hosts::new(), 2).unwrap();

        assert_eq!(
            error(&hosts, 3),
            "field `hosts`: value no host runs actor 2, expected every actor index below \
             actors.count = 3 on one host"
        );
        let mut twice = hosts.clone();
        twice.get_mut("learner").unwrap().roles.push(Role::Actors);
        twice.get_mut("learner").unwrap().actors = vec![1];
        assert!(error(&twice, 2).contains("an actor no other host runs"));
        let mut no_endpoint = hosts.clone();
        no_endpoint.get_mut("learner").unwrap().endpoint = None;
        assert!(error(&no_endpoint, 2).starts_with("field `hosts.learner.endpoint`: value none"));
        let mut bad = hosts.clone();
        bad.get_mut("a1").unwrap().listen = Some("udp/10.0.0.2".into());
        assert_eq!(
            error(&bad, 2),
            "field `hosts.a1.listen`: value \"udp/10.0.0.2\", expected a Zenoh TCP endpoint \
             \"tcp/<address>:<port>\""
        );
        let mut two_learners = hosts.clone();
        two_learners
            .get_mut("a1")
            .unwrap()
            .roles
            .push(Role::Learner);
        assert!(error(&two_learners, 2).starts_with("field `hosts`: value 2 hosts"));
        let mut idle = hosts.clone();
        idle.get_mut("a1").unwrap().actors.clear();
        assert!(error(&idle, 2).starts_with("field `hosts.a1.actors`: value []"));
        let mut out_of_range = hosts;
        out_of_range.get_mut("a1").unwrap().actors = vec![0, 1, 5];
        assert!(error(&out_of_range, 2).contains("below actors.count = 2"));
    }
}
