//! A run across hosts (`[hosts.<name>]` in the topology; docs/hosts.md).
//!
//! * The **learner host**'s launcher is the usual one ([`crate::launch`]) with a bridge beside
//!   the replay server, and only its own actors; at the end it waits for each actor host's
//!   report and reconciles the remote actors from it.
//! * An **actor host**'s launcher ([`run_actor_host`], `shmrl host --name H`) runs its bridge and
//!   its actors, restarts an actor that crashes, stops them when the learner's final status
//!   reaches it, and hands its actors' own counts to its bridge, which carries them over.
//! * `shmrl run` of such a topology on one machine ([`run_in_namespaces`]) puts every host in a
//!   network namespace of its own, joined by veth links, and runs each host's launcher there.

use crate::folder::{LaunchOptions, RunFolder, RunOutcome};
use crate::procs::{check_actors, Placement, Proc};
use crate::progress::Progress;
use crate::watch::Watch;
use anyhow::{anyhow, bail, Context, Result};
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
use std::process::{Child, Command, Stdio};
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
    let mut bridge = Proc::spawn(
        "bridge",
        &opts.bin_dir.join("bridge"),
        args,
        Placement::default(),
        folder.logs.join("bridge.log"),
        Vec::new(),
    )?;
    let mut actors = Vec::new();
    for &i in &host.actors {
        let cpus = &topology.actors.cpus;
        let placement = Placement {
            cpu: (!cpus.is_empty()).then(|| cpus[i % cpus.len()]),
            nice: topology.actors.nice,
        };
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

/// The network namespaces of one machine's hosts, removed (with their links) on drop.
pub struct Namespaces {
    /// (host, namespace), the learner host's first.
    names: Vec<(String, String)>,
    endpoint: String,
}

fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .context("running ip (iproute2; deploy/setup installs it)")?;
    if !out.status.success() {
        bail!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// The IPv4 address of a `tcp/<address>:<port>` endpoint.
fn endpoint_address(field: &str, endpoint: &str) -> Result<std::net::Ipv4Addr> {
    endpoint
        .strip_prefix("tcp/")
        .and_then(|rest| rest.rsplit_once(':'))
        .and_then(|(address, _)| address.parse().ok())
        .ok_or_else(|| {
            anyhow!(
                "{field} = {endpoint:?}: one machine's namespaces need an IPv4 address there \
                 (e.g. \"tcp/169.254.77.1:7447\")"
            )
        })
}

impl Namespaces {
    /// One namespace per host; the learner host's holds a Linux bridge with the endpoint's
    /// address on a /24, and each actor host a veth link into it with the next addresses.
    pub fn create(topology: &Topology, tag: &str) -> Result<Namespaces> {
        // SAFETY: geteuid only reads this process's user id.
        if unsafe { libc::geteuid() } != 0 {
            bail!("network namespaces need root (ip netns add)");
        }
        let Some((learner, host)) = learner_host(&topology.hosts) else {
            bail!("the topology has no [hosts] to put in namespaces");
        };
        let field = format!("hosts.{learner}.endpoint");
        let address = endpoint_address(&field, host.endpoint.as_deref().expect("validated"))?;
        let mut names: Vec<(String, String)> =
            vec![(learner.to_string(), format!("{tag}-{learner}"))];
        names.extend(
            topology
                .hosts
                .keys()
                .filter(|n| n.as_str() != learner)
                .map(|n| (n.clone(), format!("{tag}-{n}"))),
        );
        let namespaces = Namespaces {
            names,
            endpoint: host.endpoint.clone().expect("validated"),
        };
        for (_, ns) in &namespaces.names {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
            ip(&["netns", "add", ns])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        let learner_ns = namespaces.names[0].1.clone();
        let cidr = |a: std::net::Ipv4Addr| format!("{a}/24");
        ip(&[
            "-n",
            &learner_ns,
            "link",
            "add",
            "shmrl-br",
            "type",
            "bridge",
        ])?;
        ip(&[
            "-n",
            &learner_ns,
            "addr",
            "add",
            &cidr(address),
            "dev",
            "shmrl-br",
        ])?;
        ip(&["-n", &learner_ns, "link", "set", "shmrl-br", "up"])?;
        for (k, (name, ns)) in namespaces.names.iter().enumerate().skip(1) {
            let [a, b, c, d] = address.octets();
            let last = u8::try_from(u32::from(d) + k as u32)
                .ok()
                .filter(|&x| x < 255)
                .ok_or_else(|| {
                    anyhow!("{field}: no room after {address} in its /24 for host {name}")
                })?;
            let own = std::net::Ipv4Addr::new(a, b, c, last);
            let (outer, inner) = (format!("{tag}l{k}"), format!("{tag}a{k}"));
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ])?;
            ip(&["link", "set", &outer, "netns", &learner_ns])?;
            ip(&["link", "set", &inner, "netns", ns])?;
            ip(&[
                "-n",
                &learner_ns,
                "link",
                "set",
                &outer,
                "master",
                "shmrl-br",
            ])?;
            ip(&["-n", &learner_ns, "link", "set", &outer, "up"])?;
            ip(&["-n", ns, "addr", "add", &cidr(own), "dev", &inner])?;
            ip(&["-n", ns, "link", "set", &inner, "up"])?;
        }
        Ok(namespaces)
    }
}

impl Namespaces {
    /// The namespace of `host` (a name under `[hosts]`).
    pub fn namespace(&self, host: &str) -> &str {
        self.names
            .iter()
            .find(|(h, _)| h == host)
            .map(|(_, ns)| ns.as_str())
            .unwrap_or_else(|| panic!("no namespace for host {host:?}"))
    }

    /// The learner host's Zenoh endpoint.
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        for (_, ns) in &self.names {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

/// `shmrl run` of a topology with hosts: each host's launcher in a network namespace of its
/// own (root only), the learner host's in the foreground, the actor hosts' logs in
/// `hosts/<name>.log`; the namespaces are removed at the end.
pub(crate) fn run_in_namespaces(opts: &LaunchOptions, topology: &Topology) -> Result<RunOutcome> {
    // SAFETY: geteuid only reads this process's user id.
    if unsafe { libc::geteuid() } != 0 {
        bail!(
            "{}: a topology with [hosts] run on one machine puts each host in a network \
             namespace, which needs root (run it as root); on separate machines start each \
             host with `shmrl host {} --name <host> --run-id <id>` (docs/hosts.md)",
            opts.topology_path.display(),
            opts.topology_path.display()
        );
    }
    let run_id = opts.run_id.clone().unwrap_or_else(|| {
        format!(
            "{}-s{}-{}",
            topology.run.name,
            topology.run.seed,
            crate::folder::timestamp()
        )
    });
    let tag = format!("sh{}", std::process::id() % 100_000);
    let namespaces = Namespaces::create(topology, &tag)?;
    let hosts_dir = opts.runs_dir.join(&run_id).join("hosts");
    std::fs::create_dir_all(&hosts_dir)
        .with_context(|| format!("creating {}", hosts_dir.display()))?;
    let shmrl = opts.bin_dir.join("shmrl");
    let start = |host: &str, ns: &str, foreground: bool| -> Result<Child> {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", ns])
            .arg(&shmrl)
            .arg("host")
            .arg(&opts.topology_path)
            .args(["--name", host, "--run-id", &run_id])
            .arg("--runs-dir")
            .arg(&opts.runs_dir)
            .arg("--bin-dir")
            .arg(&opts.bin_dir);
        for set in &opts.overrides {
            cmd.args(["--set", set]);
        }
        if !opts.plots {
            cmd.arg("--no-plots");
        }
        if !opts.show_progress || !foreground {
            cmd.arg("--quiet");
        }
        if !foreground {
            let log = hosts_dir.join(format!("{host}.log"));
            let out = std::fs::File::create(&log)
                .with_context(|| format!("creating {}", log.display()))?;
            cmd.stdin(Stdio::null())
                .stdout(out.try_clone()?)
                .stderr(out);
        } else {
            // The learner host's summary is read from its folder, not its stdout.
            cmd.stdout(Stdio::null());
        }
        cmd.spawn()
            .with_context(|| format!("starting host {host} in namespace {ns}"))
    };
    let mut actor_hosts = Vec::new();
    for (name, ns) in &namespaces.names[1..] {
        actor_hosts.push((name.clone(), start(name, ns, false)?));
    }
    let (learner, learner_ns) = &namespaces.names[0];
    let learner_status = start(learner, learner_ns, true)?.wait()?;
    let mut failures = Vec::new();
    for (name, mut child) in actor_hosts {
        let status = child.wait()?;
        if !status.success() {
            failures.push(format!(
                "host {name} ({status}; its log: {})",
                hosts_dir.join(format!("{name}.log")).display()
            ));
        }
    }
    drop(namespaces);
    let run_dir = opts.runs_dir.join(&run_id);
    let summary: serde_json::Value =
        reports::read(&run_dir.join("summary.json"))?.ok_or_else(|| {
            anyhow!(
                "the learner host wrote no {}/summary.json",
                run_dir.display()
            )
        })?;
    if !learner_status.success() {
        failures.insert(0, format!("the learner host ({learner_status})"));
    }
    if !failures.is_empty() {
        bail!("run {run_id} failed: {}", failures.join("; "));
    }
    Ok(RunOutcome { run_dir, summary })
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
