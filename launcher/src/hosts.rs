//! A run across hosts (`[hosts.<name>]` in the topology; docs/hosts.md).
//!
//! * The **learner host**'s launcher is the usual one ([`crate::launch`]) with a bridge beside
//!   the replay server, and only its own actors; at the end it waits for each actor host's
//!   report and reconciles the remote actors from it.
//! * An **actor host**'s launcher ([`run_actor_host`], `shmrl host --name H`) runs its bridge and
//!   its actors, restarts an actor that crashes, stops them when the learner's final status
//!   reaches it, and hands its actors' own counts to its bridge, which carries them over.
//! * `shmrl run` of such a topology on one machine ([`crate::namespaces`]) puts every host in a
//!   network namespace of its own, joined by veth links, and runs each host's launcher there.

use crate::folder::{LaunchOptions, RunFolder, RunOutcome};
use crate::procs::{check_actors, Placement};
use crate::progress::Progress;
use crate::watch::Watch;
use anyhow::{bail, Result};
use shmrl_proto::channels::latest;
use shmrl_proto::hosts::{
    host_of, learner_host, received_host_report, remote_actors, HostReport, RemoteActor, Role,
    HOST_REPORT,
};
use shmrl_proto::ledger::read_lives;
use shmrl_proto::reports::{self, ActorReport};
use shmrl_proto::shape::RunShape;
use shmrl_proto::Topology;
use std::path::Path;
use std::time::{Duration, Instant};

/// How long the learner host waits, after its learner stopped, for the actor hosts' reports:
/// their actors first wait for the replay server to count their last chunks, and a report
/// crosses the link in well under a second.
pub(crate) const HOST_REPORTS_PATIENCE: Duration = Duration::from_secs(60);

/// An actor host whose learner host has sent neither statistics nor status for this long has
/// lost it (the learner host's bridge resends both every second).
const LEARNER_HOST_SILENCE: Duration = Duration::from_secs(30);

/// Which part of a run across hosts this launcher runs.
pub(crate) enum Part {
    /// The learner host: the usual launcher, with a bridge.
    LearnerHost,
    /// An actor host of this name.
    ActorHost(String),
    /// Every host, each in a network namespace of this machine.
    AllInNamespaces,
}

pub(crate) fn part(opts: &LaunchOptions, topology: &Topology) -> Result<Part> {
    let Some(name) = &opts.host else {
        return Ok(Part::AllInNamespaces);
    };
    let Some(host) = topology.hosts.get(name) else {
        bail!(
            "--name {name:?}: the topology has no [hosts.{name}] (it has {:?})",
            topology.hosts.keys().collect::<Vec<_>>()
        );
    };
    if opts.run_id.is_none() {
        bail!(
            "--run-id is needed with --name: every host of one run must use the same run id \
             (shmrl run prints one, or choose your own)"
        );
    }
    Ok(match host.has(Role::Learner) {
        true => Part::LearnerHost,
        false => Part::ActorHost(name.clone()),
    })
}

/// The actors this launcher starts itself: all of them, or the learner host's own.
pub(crate) fn local_actors(topology: &Topology) -> Vec<usize> {
    match learner_host(&topology.hosts) {
        None => (0..topology.actors.count).collect(),
        Some((_, host)) => host.actors.clone(),
    }
}

/// The learner host's bridge arguments and the actor hosts it serves; None without remote
/// actors.
pub(crate) fn learner_bridge_args(
    topology: &Topology,
    folder: &RunFolder,
) -> Option<(Vec<String>, Vec<String>)> {
    let (name, host) = learner_host(&topology.hosts)?;
    let remote = remote_actors(&topology.hosts);
    if remote.is_empty() {
        return None;
    }
    let listen = host.listen.as_ref().or(host.endpoint.as_ref())?;
    let args = bridge_args(
        &folder.run_id,
        name,
        "learner",
        &remote,
        ("--listen", listen),
    )
    .into_iter()
    .chain(["--run-dir".to_string(), folder.dir.display().to_string()])
    .collect();
    let hosts = topology
        .hosts
        .iter()
        .filter(|(n, h)| n.as_str() != name && h.has(Role::Actors))
        .map(|(n, _)| n.clone())
        .collect();
    Some((args, hosts))
}

fn bridge_args(
    run_id: &str,
    host: &str,
    side: &str,
    actors: &[usize],
    (flag, endpoint): (&str, &str),
) -> Vec<String> {
    let actors: Vec<String> = actors.iter().map(usize::to_string).collect();
    [
        "--run-id",
        run_id,
        "--host",
        host,
        "--side",
        side,
        "--actors",
        &actors.join(","),
        flag,
        endpoint,
    ]
    .map(String::from)
    .to_vec()
}

/// Waits until every host in `hosts` has sent its report into the run folder, or `patience`
/// is spent (then the summary names what is missing).
pub(crate) fn await_host_reports(run_dir: &Path, hosts: &[String], patience: Duration) {
    let deadline = Instant::now() + patience;
    let missing = || -> Vec<&String> {
        hosts
            .iter()
            .filter(|h| !received_host_report(run_dir, h).exists())
            .collect()
    };
    while !missing().is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let left = missing();
    if !left.is_empty() {
        tracing::warn!("no report from the actor host(s) {left:?} within {patience:?}");
    }
}

/// The remote actor `id`'s lives from its host's report: (ledgers, how each life ended, its
/// last report), or None when the report never arrived.
pub(crate) fn remote_actor(
    run_dir: &Path,
    topology: &Topology,
    id: usize,
) -> Result<Option<RemoteActor>> {
    let Some(host) = host_of(&topology.hosts, id) else {
        return Ok(None);
    };
    let report: Option<HostReport> = reports::read(&received_host_report(run_dir, host))?;
    Ok(report.and_then(|r| r.actors.into_iter().find(|a| a.id == id)))
}

/// Whether actor `id` runs on another host than the learner's.
pub(crate) fn is_remote(topology: &Topology, id: usize) -> bool {
    match learner_host(&topology.hosts) {
        None => false,
        Some((learner, _)) => host_of(&topology.hosts, id) != Some(learner),
    }
}

/// One actor host's part of the run: its bridge, its actors, until the learner has finished.
pub(crate) fn run_actor_host(
    opts: &LaunchOptions,
    topology: &Topology,
    shape: &RunShape,
    name: &str,
) -> Result<RunOutcome> {
    let run_id = opts.run_id.clone().expect("checked by `part`");
    let host = &topology.hosts[name];
    let (_, learner) = learner_host(&topology.hosts).expect("validated");
    let endpoint = learner.endpoint.as_deref().expect("validated");
    let local_run = shmrl_proto::hosts::host_run_id(&run_id, name);
    let dir = opts.runs_dir.join(&run_id).join("hosts").join(name);
    let folder = RunFolder::at(dir.clone(), local_run.clone(), topology, shape)?;
    let watch = Watch::connect(&local_run, "host-launcher")?;
    let mut args = bridge_args(
        &run_id,
        name,
        "actors",
        &host.actors,
        ("--connect", endpoint),
    );
    args.extend(["--run-dir".to_string(), dir.display().to_string()]);
    let mut bridge = folder.spawn_bridge(opts, args)?;
    let mut actors = Vec::new();
    for &i in &host.actors {
        let placement = Placement::actor(topology, i);
        let extra = ["--index".to_string(), i.to_string()];
        actors.push(folder.spawn(
            opts,
            (&format!("actor-{i}"), "actor"),
            &extra,
            placement,
            Vec::new(),
        )?);
    }
    let mut progress = Progress::new(topology, false);
    progress.note(&format!(
        "host {name} of run {run_id}: actors {:?}, connecting to the learner host at {endpoint}",
        host.actors
    ));
    let started = Instant::now();
    let mut heard: Option<Instant> = None;
    let mut learner_finished = false;
    let failure = loop {
        if !watch.node.wait(Duration::from_millis(50)) {
            progress.note("Ctrl-C: stopping this host's actors cleanly");
            break None;
        }
        if let Some(s) = latest(&watch.learner_status) {
            heard = Some(Instant::now());
            if s.finished != 0 {
                learner_finished = true;
                break None;
            }
        }
        if latest(&watch.replay_stats).is_some() {
            heard = Some(Instant::now());
        }
        if let Some(at) = heard {
            if at.elapsed() > LEARNER_HOST_SILENCE {
                break Some(format!(
                    "the learner host has been silent for {LEARNER_HOST_SILENCE:?}"
                ));
            }
        }
        if let Some(status) = bridge.poll() {
            break Some(format!(
                "the bridge failed ({status}):\n{}",
                bridge.log_tail()
            ));
        }
        if let Some(failure) = check_actors(&mut actors, &mut progress)? {
            break Some(failure);
        }
    };
    for actor in &actors {
        actor.signal(libc::SIGINT);
    }
    for actor in actors.iter_mut() {
        actor.stop(Duration::from_secs(20));
    }
    let mut remote = Vec::new();
    for (&id, actor) in host.actors.iter().zip(&actors) {
        let report: Option<ActorReport> = reports::read(&dir.join(format!("actor-{id}.json")))?;
        remote.push(RemoteActor {
            id,
            ledgers: read_lives(&dir, id)?,
            ended: actor.ended.clone(),
            report,
        });
    }
    let report = HostReport {
        host: name.to_string(),
        actors: remote,
        learner_finished,
        failure: failure.clone(),
    };
    reports::write(&dir.join(HOST_REPORT), &report)?;
    // The bridge offers the report to the learner host until it is acknowledged.
    bridge.stop(Duration::from_secs(30));
    let bridge_report: Option<serde_json::Value> =
        reports::read(&dir.join(format!("bridge-{name}.json")))?;
    let summary = serde_json::json!({
        "run_id": run_id,
        "host": name,
        "wall_seconds": started.elapsed().as_secs_f64(),
        "learner_finished": learner_finished,
        "actors": report.actors,
        "bridge": bridge_report,
    });
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    if let Some(f) = failure {
        bail!("host {name} of run {run_id} failed: {f}");
    }
    Ok(RunOutcome {
        run_dir: dir,
        summary,
    })
}

/// A host's actors as the summary lists them: which host runs each.
pub(crate) fn host_names(topology: &Topology) -> Vec<Option<String>> {
    (0..topology.actors.count)
        .map(|i| host_of(&topology.hosts, i).map(String::from))
        .collect()
}

/// `summary.json`'s `hosts`: each host's roles and actors, whether an actor host's report
/// arrived (and what it said of its end), and what the learner host's bridge carried; null
/// for a run on one host.
pub(crate) fn hosts_summary(run_dir: &Path, topology: &Topology) -> Result<serde_json::Value> {
    let Some((learner, _)) = learner_host(&topology.hosts) else {
        return Ok(serde_json::Value::Null);
    };
    let mut out = serde_json::Map::new();
    for (name, host) in &topology.hosts {
        let mut line = serde_json::json!({ "roles": host.roles, "actors": host.actors });
        if name == learner {
            let bridge: Option<serde_json::Value> =
                reports::read(&run_dir.join(format!("bridge-{name}.json")))?;
            line["bridge"] = serde_json::json!(bridge);
        } else {
            let report: Option<HostReport> = reports::read(&received_host_report(run_dir, name))?;
            line["report_received"] = serde_json::json!(report.is_some());
            if let Some(r) = report {
                line["learner_finished"] = serde_json::json!(r.learner_finished);
                line["failure"] = serde_json::json!(r.failure);
            }
        }
        out.insert(name.clone(), line);
    }
    Ok(serde_json::Value::Object(out))
}
