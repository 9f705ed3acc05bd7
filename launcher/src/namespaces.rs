//! `shmrl run` of a topology with `[hosts]` on one machine: every host in a network namespace
//! of its own, joined by veth links to a Linux bridge device in the learner host's, and each
//! host's launcher (`shmrl host`) run inside its namespace (docs/hosts.md).

use crate::folder::{LaunchOptions, RunOutcome};
use anyhow::{anyhow, bail, Context, Result};
use shmrl_proto::hosts::learner_host;
use shmrl_proto::reports;
use shmrl_proto::Topology;
use std::process::{Child, Command, Stdio};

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
