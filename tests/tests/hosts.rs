//! Two hosts on one machine: network namespaces made by the test, joined by a veth pair with
//! link-local addresses of their own (nothing outside this machine is addressed). The learner
//! host runs the replay server, the learner and its bridge; the actor host runs 2 actors and
//! its bridge, under its own channel namespace, so every row crosses Zenoh over the veth link.
//! Needs root (`ip netns`), as CI has.

use shmrl_tests::{binary, learn_baselines, read_json, root, run_topology, scratch, shmrl, u};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const QUICK: &str = "tests/topologies/quick.toml";

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().unwrap_or_else(|e| {
        panic!("ip {args:?}: {e} (the two-host tests need iproute2 and root, as CI has)")
    });
    assert!(
        out.status.success(),
        "ip {args:?}: {} (the two-host tests need root, as CI has)",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two namespaces and the link between them; removed on drop (the veth pair goes with them).
struct TwoHosts {
    learner_ns: String,
    actor_ns: String,
    learner_addr: String,
    link_in_actor_ns: String,
}

impl TwoHosts {
    fn new(tag: &str) -> TwoHosts {
        let id = std::process::id() % 10_000;
        let hosts = TwoHosts {
            learner_ns: format!("shmrl-{tag}-{id}-l"),
            actor_ns: format!("shmrl-{tag}-{id}-a"),
            learner_addr: "169.254.77.1".into(),
            link_in_actor_ns: format!("sha{id}"),
        };
        let (vl, va) = (format!("shl{id}"), hosts.link_in_actor_ns.clone());
        for ns in [&hosts.learner_ns, &hosts.actor_ns] {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
            ip(&["netns", "add", ns]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        ip(&["link", "add", &vl, "type", "veth", "peer", "name", &va]);
        ip(&["link", "set", &vl, "netns", &hosts.learner_ns]);
        ip(&["link", "set", &va, "netns", &hosts.actor_ns]);
        ip(&[
            "-n",
            &hosts.learner_ns,
            "addr",
            "add",
            "169.254.77.1/30",
            "dev",
            &vl,
        ]);
        ip(&[
            "-n",
            &hosts.actor_ns,
            "addr",
            "add",
            "169.254.77.2/30",
            "dev",
            &va,
        ]);
        ip(&["-n", &hosts.learner_ns, "link", "set", &vl, "up"]);
        ip(&["-n", &hosts.actor_ns, "link", "set", &va, "up"]);
        hosts
    }

    /// Starts `binary args` inside namespace `ns`, its output into `log`.
    fn spawn(&self, ns: &str, name: &str, args: &[String], log: &Path) -> Child {
        let out = std::fs::File::create(log).unwrap();
        Command::new("ip")
            .args(["netns", "exec", ns])
            .arg(binary(name))
            .args(args)
            .current_dir(root())
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap()
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for ns in [&self.learner_ns, &self.actor_ns] {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

fn interrupt(child: &Child) {
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
}

/// Waits for `child` up to `patience`; kills it and fails past that.
fn finish(mut child: Child, what: &str, patience: Duration, log: &Path) {
    let deadline = Instant::now() + patience;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(
                status.success(),
                "{what} ended with {status}:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
            return;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!(
                "{what} still running after {patience:?}:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn replay_json(learner_dir: &Path) -> serde_json::Value {
    read_json(&learner_dir.join("replay.json"))
}

/// The rows an actor life has counted as published in its ledger (word 6 of the file, see
/// `proto/src/ledger.rs`).
fn ledger_rows(path: &Path) -> u64 {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    u64::from_ne_bytes(bytes[48..56].try_into().unwrap())
}

fn process_args(run_id: &str, run_dir: &Path, shape: &Path, sets: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "--run-id",
        run_id,
        "--topology",
        QUICK,
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--shape",
        shape.to_str().unwrap(),
    ]
    .map(String::from)
    .to_vec();
    for set in sets {
        args.extend(["--set".to_string(), set.to_string()]);
    }
    args
}

#[test]
fn actors_on_another_host_train_the_learner_over_zenoh_and_every_row_is_counted() {
    let hosts = TwoHosts::new("pair");
    let dir = scratch("two-hosts");
    let (learner_dir, actor_dir): (PathBuf, PathBuf) = (dir.join("learner"), dir.join("actors"));
    for d in [&learner_dir, &actor_dir] {
        std::fs::create_dir_all(d.join("logs")).unwrap();
    }
    let shape = dir.join("shape.json");
    std::fs::write(
        &shape,
        r#"{"env_id": "quadrotor", "obs_dim": 9, "action_dim": 2, "discrete_actions": null}"#,
    )
    .unwrap();
    let run = format!("two-hosts-{}", std::process::id());
    let sets = ["run.learner_updates=4000"];
    let endpoint = format!("tcp/{}:7447", hosts.learner_addr);
    let lns = hosts.learner_ns.clone();
    let ans = hosts.actor_ns.clone();
    let log = |d: &Path, name: &str| d.join("logs").join(format!("{name}.log"));

    let common = process_args(&run, &learner_dir, &shape, &sets);
    let replay = hosts.spawn(&lns, "replay-server", &common, &log(&learner_dir, "replay"));
    let learner = hosts.spawn(&lns, "learner", &common, &log(&learner_dir, "learner"));
    let bridge_args =
        |side: &str, host: &str, run_dir: &Path, endpoint_flag: &str| -> Vec<String> {
            [
                "--run-id",
                &run,
                "--host",
                host,
                "--side",
                side,
                "--actors",
                "0,1",
                endpoint_flag,
                &endpoint,
                "--run-dir",
                run_dir.to_str().unwrap(),
            ]
            .map(String::from)
            .to_vec()
        };
    let learner_bridge = hosts.spawn(
        &lns,
        "bridge",
        &bridge_args("learner", "learner", &learner_dir, "--listen"),
        &log(&learner_dir, "bridge"),
    );
    let actor_bridge = hosts.spawn(
        &ans,
        "bridge",
        &bridge_args("actors", "actors", &actor_dir, "--connect"),
        &log(&actor_dir, "bridge"),
    );
    let actor_run = format!("{run}.actors");
    let actors: Vec<Child> = (0..2)
        .map(|i| {
            let mut args = process_args(&actor_run, &actor_dir, &shape, &sets);
            args.extend(["--index".to_string(), i.to_string()]);
            hosts.spawn(
                &ans,
                "actor",
                &args,
                &log(&actor_dir, &format!("actor-{i}")),
            )
        })
        .collect();

    // Once training runs, the link goes down for 5 s: the actors must pause (their ledgers stop
    // counting chunks) and go on when it is back, losing nothing.
    let metrics = learner_dir.join("metrics.csv");
    let deadline = Instant::now() + Duration::from_secs(120);
    while !std::fs::read_to_string(&metrics)
        .unwrap_or_default()
        .contains("losses/qf1_loss")
    {
        assert!(Instant::now() < deadline, "the learner never trained");
        std::thread::sleep(Duration::from_millis(50));
    }
    let published = || -> u64 {
        (0..2)
            .map(|i| ledger_rows(&actor_dir.join(format!("ledger/actor-{i}-life-0.bin"))))
            .sum()
    };
    ip(&["-n", &ans, "link", "set", &hosts.link_in_actor_ns, "down"]);
    std::thread::sleep(Duration::from_millis(1500));
    let cut_early = published();
    std::thread::sleep(Duration::from_millis(3500));
    let cut_late = published();
    ip(&["-n", &ans, "link", "set", &hosts.link_in_actor_ns, "up"]);
    assert_eq!(
        cut_early, cut_late,
        "the actors went on publishing while the link was down"
    );

    finish(
        learner,
        "the learner",
        Duration::from_secs(180),
        &log(&learner_dir, "learner"),
    );
    for (i, actor) in actors.into_iter().enumerate() {
        interrupt(&actor);
        let name = format!("actor-{i}");
        finish(
            actor,
            &name,
            Duration::from_secs(30),
            &log(&actor_dir, &name),
        );
    }
    for (child, name, d) in [
        (actor_bridge, "bridge", &actor_dir),
        (learner_bridge, "bridge", &learner_dir),
        (replay, "replay", &learner_dir),
    ] {
        interrupt(&child);
        finish(child, name, Duration::from_secs(30), &log(d, name));
    }

    let learner = read_json(&learner_dir.join("learner.json"));
    assert_eq!(u(&learner, "updates"), 4000, "{learner}");
    assert_eq!(learner["stop_reason"], "learner_updates 4000 reached");
    assert!(
        u(&replay_json(&learner_dir), "total_inserted") > cut_late,
        "the actors went on after the link came back"
    );
    let replay = replay_json(&learner_dir);
    let carried = read_json(&actor_dir.join("bridge-actors.json"));
    let delivered = read_json(&learner_dir.join("bridge-learner.json"));
    let mut rows = 0;
    let mut bytes = 0;
    for i in 0..2 {
        let report = read_json(&actor_dir.join(format!("actor-{i}.json")));
        let ingest = &replay["actors"][i];
        // Counted on each side apart: what the remote actor published is what the replay
        // server received from it, through both bridges.
        assert_eq!(
            u(&report, "published"),
            u(ingest, "received"),
            "actor {i}: {report} / {ingest}"
        );
        assert_eq!(report["acknowledged"], true, "actor {i}: {report}");
        assert_eq!(
            u(&carried["transitions"][i], "rows"),
            u(&report, "published")
        );
        assert_eq!(
            u(&delivered["transitions"][i], "rows"),
            u(&report, "published")
        );
        assert!(u(&report, "published") > 0);
        // The learner's weights reached the remote actors.
        assert!(u(&report, "weight_updates") > 0, "actor {i}: {report}");
        rows += u(&carried["transitions"][i], "rows");
        bytes += u(&carried["transitions"][i], "bytes");
    }
    assert_eq!(u(&replay, "total_inserted"), rows);
    assert!(u(&delivered, "episodes") > 0, "{delivered}");
    // The remote actors' episodes reached the learner, with the weight version they acted on.
    let csv = std::fs::read_to_string(&metrics).unwrap();
    for i in 0..2 {
        assert!(
            csv.contains(&format!("charts/weight_staleness/actor-{i}")),
            "no weight staleness of remote actor {i} in metrics.csv"
        );
    }
    eprintln!(
        "two hosts: {rows} rows over the veth link, {:.1} bytes a row on the wire (payload of \
         the Zenoh values), {} weight broadcasts to the actor host; {cut_late} rows published \
         when the link went down for 5 s, none lost",
        bytes as f64 / rows as f64,
        u(&carried, "weights")
    );
}

/// `shmrl run` of a topology with `[hosts]`: the launcher makes one network namespace per host
/// itself (a bridge in the learner host's, a veth link to the actor host's), runs each host's
/// launcher in its own, and removes them at the end. The remote actors must train the learner
/// as well as local ones do (tests/topologies/learn.toml, processes.rs), and the learner host's
/// summary must reconcile them from their host's own counts, carried over the link.
#[test]
fn a_two_host_topology_learns_across_the_link_and_its_summary_reconciles_the_remote_actors() {
    let (random, zero) = learn_baselines();
    let (summary, run_dir) = run_topology(
        "learn-two-hosts",
        "tests/topologies/learn-two-hosts.toml",
        &[],
    );
    assert_eq!(summary["reconciled"], true, "{summary}");
    assert_eq!(summary["lost"], 0);
    assert_eq!(
        summary["budget_reached"], true,
        "{}",
        summary["stop_reason"]
    );
    assert_eq!(u(&summary, "env_steps"), 20_000);
    let a1 = &summary["hosts"]["a1"];
    assert_eq!(a1["report_received"], true, "{a1}");
    assert_eq!(a1["learner_finished"], true, "{a1}");
    let bridge = &summary["hosts"]["learner"]["bridge"];
    let mut received = 0;
    for (i, actor) in summary["actors"].as_array().unwrap().iter().enumerate() {
        // Counted apart: the ledger on the actor host against the replay server's count.
        assert_eq!(actor["host"], "a1", "{actor}");
        assert_eq!(actor["reconciled"], true, "{actor}");
        assert_eq!(u(actor, "published"), u(actor, "received"), "{actor}");
        assert_eq!(u(actor, "published"), 10_000, "{actor}");
        assert_eq!(actor["acknowledged"], true, "{actor}");
        assert!(u(actor, "weight_updates") > 0, "{actor}");
        assert_eq!(actor["lives"][0]["ended"], "exit status: 0");
        assert_eq!(u(&bridge["transitions"][i], "rows"), u(actor, "received"));
        received += u(actor, "received");
    }
    assert_eq!(u(&summary["replay"], "total_inserted"), received);
    // The actor host's own folder, beside the learner host's.
    let host_dir = run_dir.join("hosts").join("a1");
    let host_bridge = read_json(&host_dir.join("bridge-a1.json"));
    assert_eq!(
        host_bridge["host_report_acknowledged"], true,
        "{host_bridge}"
    );
    assert!(u(&host_bridge, "weights") > 0);
    // The same learning check as the local run (processes.rs).
    let learned = summary["eval"]["success_rate"].as_f64().unwrap();
    assert!(
        learned >= random.max(zero) + 0.15,
        "learned {learned} across hosts vs random {random}, zero {zero}"
    );
    // The namespaces are gone.
    let netns = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let left = String::from_utf8_lossy(&netns.stdout).to_string();
    assert!(!left.contains("-a1"), "namespaces left behind: {left}");
}

#[test]
fn an_unknown_host_a_host_without_actors_and_a_run_without_root_are_refused_with_the_reason() {
    let topology = "tests/topologies/learn-two-hosts.toml";
    for form in [&[topology][..], &["--topology", topology][..]] {
        let args = [&["host"][..], form, &["--name", "a2", "--run-id", "r"][..]].concat();
        let out = shmrl(&args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(
                r#"--name "a2": the topology has no [hosts.a2] (it has ["a1", "learner"])"#
            ),
            "{args:?}: {err}"
        );
    }
    let out = shmrl(&[
        "run",
        topology,
        "--set",
        "hosts.a1.actors=[0]",
        "--runs-dir",
        scratch("host-refused").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("field `hosts`: value no host runs actor 1, expected every actor index below actors.count = 2 on one host"),
        "{err}"
    );
    // As another user, `shmrl run` of hosts on one machine cannot make namespaces: it says so
    // before it starts anything.
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(binary("shmrl"))
        .args(["run", topology, "--runs-dir", "/tmp/shmrl-not-root"])
        .current_dir(root())
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("setpriv (util-linux)");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("puts each host in a network namespace, which needs root")
            && err.contains("shmrl host tests/topologies/learn-two-hosts.toml --name <host>"),
        "{err}"
    );
    assert!(!Path::new("/tmp/shmrl-not-root").exists());
}
