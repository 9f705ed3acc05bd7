//! Real actor, replay-server and learner processes over real iceoryx2 shared memory.

use shmrl_tests::{binary, learn_baselines, read_json, run_topology, scratch, shmrl, u};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const QUICK: &str = "tests/topologies/quick.toml";

/// The shared-memory leak check compares /dev/shm before and after its run, so no other test
/// of this file may create segments meanwhile: it holds this lock exclusively, the others share.
static SHARED_MEMORY: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn shared_memory_shared() -> std::sync::RwLockReadGuard<'static, ()> {
    SHARED_MEMORY.read().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn counts_reconcile_weights_advance_and_nan_is_refused() {
    let _shm = shared_memory_shared();
    // Actor 1 corrupts every 5th chunk with a NaN reward.
    let (summary, run_dir) = run_topology(
        "reconcile",
        QUICK,
        &["--actor-args", "1:--inject-nan-every,5"],
    );
    let actors = summary["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 2);
    for a in actors {
        let (published, received, refused) = (u(a, "published"), u(a, "received"), u(a, "refused"));
        assert!(published > 0, "{a}");
        assert_eq!(published, received + refused, "actor {a}");
        assert_eq!(a["lost"].as_i64(), Some(0), "{a}");
        assert_eq!(a["acknowledged"], true, "{a}");
        assert_eq!(u(a, "gap_chunks"), 0, "{a}");
        // A tanh policy plus clamped exploration never leaves the action box.
        assert_eq!(u(a, "clipped_actions"), 0, "{a}");
        // Weights were broadcast every 20 updates over 1500 updates: many versions reached it.
        assert!(u(a, "weight_version") > 10, "weights did not advance: {a}");
        assert!(u(a, "weight_updates") > 5, "{a}");
    }
    // NaN rows are refused one by one; every other row of actor 1 is kept.
    let report = read_json(&run_dir.join("actor-1.json"));
    let injected = u(&report, "nan_chunks_injected");
    assert!(injected > 0);
    assert_eq!(
        u(&actors[1], "refused"),
        injected,
        "one refused row per corrupted chunk"
    );
    assert_eq!(u(&actors[0], "refused"), 0);
    let total: u64 = actors.iter().map(|a| u(a, "received")).sum();
    assert_eq!(u(&summary["replay"], "total_inserted"), total);
    assert_eq!(u(&summary, "learner_updates"), 1500);
    assert_eq!(summary["stop_reason"], "learner_updates 1500 reached");
    assert_eq!(summary["budget_reached"], true);
    // The run leaves its artefacts.
    for f in [
        "metrics.csv",
        "checkpoints/best.safetensors",
        "checkpoints/best.json",
        "checkpoints/last.safetensors",
        "learner.json",
        "replay.json",
        "trajectories.json",
    ] {
        assert!(run_dir.join(f).exists(), "{f} missing");
    }
    assert_eq!(u(&summary["eval"], "episodes"), 20);
    // The last policy is evaluated on the same final seeds, each rate with its standard error.
    let last = &summary["eval_last"];
    assert_eq!(u(last, "episodes"), 20, "{last}");
    assert_eq!(last["checkpoint"], "checkpoints/last");
    let p = last["success_rate"].as_f64().unwrap();
    let se = last["success_rate_se"].as_f64().unwrap();
    assert!((se - (p * (1.0 - p) / 20.0).sqrt()).abs() < 1e-12, "{last}");
    // Uniform replay: no priorities travel.
    let learner = read_json(&run_dir.join("learner.json"));
    assert_eq!(u(&learner, "priority_messages_sent"), 0);
    assert_eq!(u(&summary["replay"]["priority_updates"], "messages"), 0);
    // The loop's parts cover its training time (the parts are laps of one clock) and the math
    // is one of them.
    let parts = &learner["loop_seconds"];
    let total: f64 = ["update", "batches", "bookkeeping", "telemetry", "waiting"]
        .iter()
        .map(|part| {
            parts[part]
                .as_f64()
                .unwrap_or_else(|| panic!("{part} in {parts}"))
        })
        .sum();
    let train = learner["train_seconds"].as_f64().unwrap();
    assert!(
        total <= train && total > 0.95 * train,
        "{total} of {train}: {parts}"
    );
    assert!(parts["update"].as_f64().unwrap() > 0.0, "{parts}");
    let share = summary["learner_outside_update_share"].as_f64().unwrap();
    assert!((0.0..1.0).contains(&share), "{share}");
}

#[test]
fn an_n_step_run_stops_on_its_env_step_budget_with_one_row_per_step() {
    let _shm = shared_memory_shared();
    // Each env's last steps never fill a 3-step window: the actor writes them as shorter rows
    // when it reaches its budget, so the rows the learner waits for do arrive.
    let (summary, run_dir) = run_topology(
        "nstep-budget",
        QUICK,
        &[
            "--set",
            "run.learner_updates=0",
            "--set",
            "run.env_steps=3000",
            "--set",
            "algorithm.n_step=3",
        ],
    );
    assert_eq!(
        summary["stop_reason"], "env_steps 3000 reached",
        "{summary}"
    );
    assert_eq!(summary["budget_reached"], true);
    let mut stepped = 0;
    for i in 0..2 {
        let report = read_json(&run_dir.join(format!("actor-{i}.json")));
        assert_eq!(u(&report, "published"), u(&report, "env_steps"), "{report}");
        stepped += u(&report, "env_steps");
    }
    assert_eq!(stepped, 3000);
    assert_eq!(u(&summary["replay"], "total_inserted"), 3000);
    // 3000 rows after learning_starts 1000, one update per row.
    assert_eq!(u(&summary, "learner_updates"), 2000);
}

#[test]
fn prioritized_replay_priorities_come_back_and_reconcile() {
    let _shm = shared_memory_shared();
    // A ring smaller than the run's transitions, so slots are overwritten while their batches
    // are in flight and some updates arrive stale; β anneals to 1 within the run.
    let (summary, run_dir) = run_topology(
        "per",
        QUICK,
        &[
            "--set",
            "replay.sampler=prioritized",
            "--set",
            "replay.capacity=2000",
            "--set",
            "replay.beta_steps=500",
            "--set",
            "run.learner_updates=1000",
        ],
    );
    for a in summary["actors"].as_array().unwrap() {
        assert!(u(a, "published") > 0, "{a}");
        assert_eq!(u(a, "published"), u(a, "received") + u(a, "refused"), "{a}");
        assert_eq!(a["lost"].as_i64(), Some(0), "{a}");
    }
    let total: u64 = summary["actors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| u(a, "received"))
        .sum();
    assert_eq!(u(&summary["replay"], "total_inserted"), total);
    assert!(total > 2000, "the ring wrapped: {total} inserted");
    assert_eq!(u(&summary, "learner_updates"), 1000);

    let learner = read_json(&run_dir.join("learner.json"));
    let replay = read_json(&run_dir.join("replay.json"));
    assert_eq!(replay["sampler"], "prioritized");
    assert_eq!(replay["beta"].as_f64(), Some(1.0), "β annealed to 1");
    // One message per update, one entry per batch row (batch 64).
    let sent = u(&learner, "priority_updates_sent");
    assert_eq!(u(&learner, "priority_messages_sent"), 1000);
    assert_eq!(sent, 1000 * 64);
    assert_eq!(learner["priorities_acknowledged"], true);
    let p = &replay["priority_updates"];
    assert_eq!(u(p, "messages"), 1000);
    assert_eq!(u(p, "messages_refused"), 0);
    assert_eq!(u(p, "refused"), 0);
    assert_eq!(u(p, "applied") + u(p, "stale"), sent, "{p}");
    assert!(u(p, "applied") > sent / 2, "{p}");
    assert_eq!(summary["replay"]["priority_updates"], *p);
}

#[test]
fn malformed_topology_names_the_field() {
    let _shm = shared_memory_shared();
    let dir = scratch("malformed");
    let cases = [
        ("[actors]\ncount = 0\n", "actors.count", "0"),
        (
            "[learner]\nbatch_size = 64\nlearning_starts = 10\n",
            "learner.learning_starts",
            "10",
        ),
        ("[actors]\ncuont = 2\n", "cuont", ""),
        ("[replay]\ncapacity = \"big\"\n", "capacity", "big"),
    ];
    let base = std::fs::read_to_string(shmrl_tests::root().join(QUICK)).unwrap();
    for (i, (extra, field, value)) in cases.iter().enumerate() {
        // Replace any section the case redefines, so TOML stays valid.
        let section = extra.lines().next().unwrap();
        let mut text = String::new();
        let mut skip = false;
        for line in base.lines() {
            if line.starts_with('[') {
                skip = line == section;
            }
            if !skip {
                text.push_str(line);
                text.push('\n');
            }
        }
        text.push_str(extra);
        let path = dir.join(format!("bad-{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = shmrl(&[
            "run",
            path.to_str().unwrap(),
            "--quiet",
            "--runs-dir",
            dir.to_str().unwrap(),
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "case {i} should fail");
        assert!(
            stderr.contains(field) && stderr.contains(value),
            "case {i}: {stderr}"
        );
    }
    // An env parameter out of range is named too (the env crate validates its own section).
    let out = shmrl(&[
        "run",
        QUICK,
        "--quiet",
        "--runs-dir",
        dir.to_str().unwrap(),
        "--set",
        "env.mass_kg=-1",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("mass_kg") && stderr.contains("-1"),
        "{stderr}"
    );
}

#[test]
fn a_replay_server_without_the_run_shape_names_the_flag_and_an_actor_of_another_shape_is_refused() {
    let _shm = shared_memory_shared();
    let dir = scratch("no-shape");
    let out = Command::new(binary("replay-server"))
        .args(["--run-id", "no-shape", "--topology", QUICK])
        .current_dir(shmrl_tests::root())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("--shape") && stderr.contains("replay server"),
        "{stderr}"
    );

    // A shape of the quadrotor handed to an actor whose override gives another observation.
    let shape = dir.join("shape.json");
    let out = shmrl(&["shape", QUICK, "--out", shape.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = Command::new(binary("actor"))
        .args(["--run-id", "no-shape", "--topology", QUICK, "--index", "0"])
        .args(["--shape", shape.to_str().unwrap()])
        .args(["--set", "env.id=half-cheetah"])
        .current_dir(shmrl_tests::root())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("\"quadrotor\"") && stderr.contains("\"half-cheetah\""),
        "{stderr}"
    );
}

#[test]
fn actor_with_another_run_spec_is_refused_naming_both() {
    let _shm = shared_memory_shared();
    let dir = scratch("spec-mismatch");
    let run_id = format!("spec-mismatch-{}", std::process::id());
    let topology = shmrl_tests::root().join(QUICK);
    let shape = dir.join("shape.json");
    let out = shmrl(&["shape", QUICK, "--out", shape.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut replay = Command::new(binary("replay-server"))
        .args([
            "--run-id",
            &run_id,
            "--topology",
            topology.to_str().unwrap(),
            "--shape",
            shape.to_str().unwrap(),
        ])
        .args(["--run-dir", dir.to_str().unwrap()])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let out = Command::new(binary("actor"))
        .args([
            "--run-id",
            &run_id,
            "--topology",
            topology.to_str().unwrap(),
            "--index",
            "0",
        ])
        .args(["--set", "algorithm.actor_hidden=[32]"])
        .output()
        .unwrap();
    unsafe { libc::kill(replay.id() as i32, libc::SIGINT) };
    let deadline = Instant::now() + Duration::from_secs(10);
    while replay.try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = replay.kill();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "the actor must refuse to run: {stderr}"
    );
    assert!(stderr.contains("run spec mismatch"), "{stderr}");
    assert!(
        stderr.contains("policy_hidden=[32]"),
        "names the actor's spec: {stderr}"
    );
    assert!(
        stderr.contains("policy_hidden=[64, 64]"),
        "names the replay server's spec: {stderr}"
    );
    // Nothing reached the buffer.
    let report = read_json(&dir.join("replay.json"));
    assert_eq!(u(&report, "total_inserted"), 0);
}

fn iceoryx_segments() -> std::collections::BTreeSet<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("iox2_"))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn ctrl_c_stops_cleanly_with_checkpoint_summary_and_no_shared_memory_left() {
    let _shm = SHARED_MEMORY.write().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx_segments();
    let dir = scratch("ctrl-c");
    let runs = dir.join("runs");
    let mut launcher = spawn_quick_run(
        "ctrl-c",
        &runs,
        &["run.learner_updates=1000000"],
        Stdio::piped(),
    );
    let run_dir = runs.join("ctrl-c");
    // Wait until the learner is training (its first metrics rows appear every 100 updates).
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let rows = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap_or_default();
        if rows.contains("losses/qf1_loss") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the learner never started updating"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(launcher.id() as i32, libc::SIGINT) };
    let status = launcher.wait().unwrap();
    assert!(status.success(), "launcher exit after Ctrl-C: {status}");
    let summary = read_json(&run_dir.join("summary.json"));
    assert_eq!(summary["stop_reason"], "interrupted (Ctrl-C)");
    assert!(u(&summary, "learner_updates") >= 100);
    for a in summary["actors"].as_array().unwrap() {
        assert_eq!(u(a, "published"), u(a, "received") + u(a, "refused"), "{a}");
    }
    for f in [
        "checkpoints/last.safetensors",
        "checkpoints/best.safetensors",
        "learner.json",
    ] {
        assert!(run_dir.join(f).exists(), "{f} missing after Ctrl-C");
    }
    let after = iceoryx_segments();
    let left: Vec<_> = after.difference(&before).collect();
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// Ctrl-Z and `fg` (SIGSTOP, SIGCONT) ask for nothing: every process of a run stopped and
/// continued in turn, the run goes on to its budget, and its rows reconcile.
#[test]
fn a_run_stopped_and_continued_goes_on_to_its_budget() {
    let _shm = shared_memory_shared();
    let (launcher, run_dir) = start_training_run("stop-cont", &["run.learner_updates=6000"]);
    let mut pids = vec![launcher.id()];
    pids.extend(children(launcher.id()));
    for pid in pids {
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(300));
        unsafe { libc::kill(pid as i32, libc::SIGCONT) };
        std::thread::sleep(Duration::from_millis(100));
    }
    let summary = finish(launcher, &run_dir);
    assert_eq!(
        summary["stop_reason"], "learner_updates 6000 reached",
        "{summary}"
    );
    assert_eq!(u(&summary, "learner_updates"), 6000);
    for a in summary["actors"].as_array().unwrap() {
        assert_eq!(u(a, "published"), u(a, "received") + u(a, "refused"), "{a}");
        assert_eq!(u(a, "restarts"), 0, "{a}");
    }
}

/// The children of `pid` (every thread's), from /proc.
fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        let list = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        out.extend(list.split_whitespace().map(|c| c.parse::<u32>().unwrap()));
    }
    out
}

/// Inodes of the sockets `pid` holds open.
fn socket_inodes(pid: u32) -> std::collections::BTreeSet<u64> {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| {
            d.flatten()
                .filter_map(|fd| std::fs::read_link(fd.path()).ok())
                .filter_map(|link| {
                    let l = link.to_string_lossy().into_owned();
                    l.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok()
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Inodes of every TCP and UDP socket (v4 and v6) on the machine.
fn internet_socket_inodes() -> std::collections::BTreeSet<u64> {
    let mut out = std::collections::BTreeSet::new();
    for table in ["tcp", "tcp6", "udp", "udp6"] {
        let text = std::fs::read_to_string(format!("/proc/net/{table}")).unwrap_or_default();
        for line in text.lines().skip(1) {
            if let Some(inode) = line.split_whitespace().nth(9) {
                out.insert(inode.parse().unwrap_or(0));
            }
        }
    }
    out.remove(&0);
    out
}

/// `shmrl run` of the quick topology as `run_id` in `runs`, with `sets` as `--set` overrides,
/// in the background; stderr piped (for a failure message) or dropped.
fn spawn_quick_run(
    run_id: &str,
    runs: &std::path::Path,
    sets: &[&str],
    stderr: Stdio,
) -> std::process::Child {
    let mut command = Command::new(binary("shmrl"));
    command
        .args(["run", QUICK, "--quiet", "--no-plots", "--run-id", run_id])
        .args(["--runs-dir", runs.to_str().unwrap()]);
    for set in sets {
        command.args(["--set", set]);
    }
    command
        .current_dir(shmrl_tests::root())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .unwrap()
}

/// Starts `shmrl run` of the quick topology as `run_id` with a budget it will not reach, and
/// waits until its learner trains; returns the launcher and the run folder.
fn start_long_run(run_id: &str) -> (std::process::Child, std::path::PathBuf) {
    start_training_run(run_id, &["run.learner_updates=1000000"])
}

/// Starts `shmrl run` of the quick topology as `run_id` with `sets`, and waits until its
/// learner trains; returns the launcher and the run folder.
fn start_training_run(run_id: &str, sets: &[&str]) -> (std::process::Child, std::path::PathBuf) {
    let runs = scratch(run_id).join("runs");
    let launcher = spawn_quick_run(run_id, &runs, sets, Stdio::null());
    let run_dir = runs.join(run_id);
    let deadline = Instant::now() + Duration::from_secs(90);
    while !std::fs::read_to_string(run_dir.join("metrics.csv"))
        .unwrap_or_default()
        .contains("losses/qf1_loss")
    {
        assert!(
            Instant::now() < deadline,
            "{run_id}: the learner never started"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    (launcher, run_dir)
}

/// Deterministic mode: two runs with one seed, run at the same time (so the machine
/// interleaves their processes differently), write byte-identical checkpoints and evaluations.
#[test]
fn two_deterministic_runs_with_one_seed_write_byte_identical_checkpoints() {
    let _shm = shared_memory_shared();
    let runs = scratch("deterministic").join("runs");
    let sets = [
        "run.learner_updates=0",
        "run.env_steps=4000",
        "run.deterministic=true",
    ];
    let ids = ["deterministic-a", "deterministic-b"];
    let launchers: Vec<_> = ids
        .iter()
        .map(|id| spawn_quick_run(id, &runs, &sets, Stdio::inherit()))
        .collect();
    for (mut launcher, id) in launchers.into_iter().zip(ids) {
        assert!(launcher.wait().unwrap().success(), "{id} failed");
    }
    let summaries: Vec<_> = ids
        .iter()
        .map(|id| read_json(&runs.join(id).join("summary.json")))
        .collect();
    for (summary, id) in summaries.iter().zip(ids) {
        assert_eq!(summary["reconciled"], true, "{id}");
        assert_eq!(u(summary, "env_steps"), 4000, "{id}");
        // learning_starts 1000, one update per row after it.
        assert_eq!(u(summary, "learner_updates"), 3000, "{id}");
    }
    assert_eq!(summaries[0]["eval"], summaries[1]["eval"]);
    assert_eq!(summaries[0]["eval_last"], summaries[1]["eval_last"]);
    assert_same_checkpoints(&runs, ids);
}

/// `last`, `best` and the optimiser state of two runs, byte for byte.
fn assert_same_checkpoints(runs: &std::path::Path, ids: [&str; 2]) {
    for file in [
        "last.safetensors",
        "best.safetensors",
        "last.optimizer.safetensors",
    ] {
        let [a, b] =
            ids.map(|id| std::fs::read(runs.join(id).join("checkpoints").join(file)).unwrap());
        assert!(a == b, "{file} differs between {} and {}", ids[0], ids[1]);
    }
}

/// Deterministic mode across a crash: a run whose every process is killed (`kill -9`, no
/// shutdown path) after a consistent cut, then resumed with `shmrl run --resume`, writes the
/// same checkpoints byte for byte as the same run left alone beside it.
#[test]
fn a_deterministic_run_killed_and_resumed_equals_the_uninterrupted_run_byte_for_byte() {
    let _shm = shared_memory_shared();
    let runs = scratch("deterministic-resume").join("runs");
    let sets = [
        "run.learner_updates=0",
        "run.env_steps=4000",
        "run.deterministic=true",
        "run.deterministic_cut_every=1000",
    ];
    let ids = ["det-whole", "det-killed"];
    let whole = spawn_quick_run(ids[0], &runs, &sets, Stdio::inherit());
    let mut killed = spawn_quick_run(ids[1], &runs, &sets, Stdio::null());
    let dir = runs.join(ids[1]);
    let deadline = Instant::now() + Duration::from_secs(120);
    let cut = loop {
        if let Ok(rows) = shmrl_proto::cuts::latest_common(&dir) {
            if rows >= 2000 {
                break rows;
            }
        }
        assert!(
            Instant::now() < deadline && killed.try_wait().unwrap().is_none(),
            "no consistent cut at 2000 rows or more before the run ended"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let processes = children(killed.id());
    assert_eq!(processes.len(), 4, "replay server, learner, 2 actors");
    for pid in processes.into_iter().chain([killed.id()]) {
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    }
    killed.wait().unwrap();
    assert!(
        !dir.join("summary.json").exists(),
        "the run was killed before its end"
    );
    assert!(whole.wait_with_output().unwrap().status.success());

    let out = shmrl(&[
        "run",
        "--resume",
        dir.to_str().unwrap(),
        "--quiet",
        "--no-plots",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let [alone, resumed] = ids.map(|id| read_json(&runs.join(id).join("summary.json")));
    assert_eq!(
        resumed["stop_reason"], "env_steps 4000 reached",
        "{resumed}"
    );
    assert_eq!(u(&resumed, "learner_updates"), 3000);
    assert_eq!(u(&resumed["resumed"], "inserted_before"), cut, "{resumed}");
    assert_eq!(
        u(&resumed["resumed"], "session"),
        2,
        "the killed session counts"
    );
    assert_eq!(
        u(&resumed["resumed"], "transitions_restored"),
        cut,
        "the cut's snapshot holds every row before it"
    );
    assert_eq!(resumed["reconciled"], true, "{resumed}");
    for actor in resumed["actors"].as_array().unwrap() {
        let lives = actor["lives"].as_array().unwrap();
        assert_eq!(lives.len(), 2, "{actor}");
        assert_eq!(lives[0]["finished"], false, "{actor}");
        assert_eq!(lives[1]["finished"], true, "{actor}");
        assert_eq!(
            u(&lives[1], "received"),
            u(&lives[1], "published"),
            "{actor}"
        );
    }
    assert_eq!(alone["eval"], resumed["eval"]);
    assert_eq!(alone["eval_last"], resumed["eval_last"]);
    assert_same_checkpoints(&runs, ids);
}

#[test]
fn shared_memory_of_a_crashed_run_is_cleaned_by_the_next_run() {
    let _shm = SHARED_MEMORY.write().unwrap_or_else(|e| e.into_inner());
    let before = iceoryx_segments();
    let (mut launcher, _) = start_long_run("crashed");
    // A crash of the whole run: every process killed at once, none cleaning up.
    for pid in children(launcher.id()) {
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    }
    launcher.kill().unwrap();
    launcher.wait().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let stale: std::collections::BTreeSet<String> =
        iceoryx_segments().difference(&before).cloned().collect();
    assert!(
        !stale.is_empty(),
        "a killed run leaves shared memory behind"
    );
    // The next run, under another id, starts, learns and ends as usual, and removes them.
    let (summary, _) = run_topology("after-crash", QUICK, &[]);
    assert_eq!(summary["reconciled"], true, "{summary}");
    let left: Vec<_> = stale.intersection(&iceoryx_segments()).cloned().collect();
    assert!(left.is_empty(), "stale shared memory not cleaned: {left:?}");
}

#[test]
fn a_killed_launcher_takes_its_processes_down_cleanly() {
    let _shm = shared_memory_shared();
    let (mut launcher, run_dir) = start_long_run("kill-launcher");
    let pids = children(launcher.id());
    assert_eq!(pids.len(), 4, "replay server, learner, 2 actors: {pids:?}");
    // The live counters of the running topology, from its own channels.
    let out = shmrl(&["status", "kill-launcher", "--json", "--every", "0.5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let status: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(status["run_id"], "kill-launcher");
    assert!(
        u(&status, "updates") > 0 && u(&status, "total_inserted") > 0,
        "{status}"
    );
    assert_eq!(u(&status, "capacity"), 50_000);
    assert!(
        status["updates_per_second"].as_f64().unwrap() > 0.0,
        "{status}"
    );
    let actors = status["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 2, "{status}");
    let received: u64 = actors.iter().map(|a| u(a, "received")).sum();
    assert!(received <= u(&status, "total_inserted"), "{status}");
    // An actor acts on weights the learner broadcast, so its version is at most the learner's
    // — the learner's as published later: within one sample the actors' episodes can be newer
    // than the learner's last status.
    let later = shmrl(&["status", "kill-launcher", "--json", "--every", "0.5"]);
    assert!(later.status.success());
    let later: serde_json::Value = serde_json::from_slice(&later.stdout).unwrap();
    for a in actors {
        assert!(
            u(a, "weight_version") <= u(&later, "weight_version"),
            "{a} against the learner's {}",
            later["weight_version"]
        );
    }
    launcher.kill().unwrap();
    launcher.wait().unwrap();
    // Orphans would train on for a million updates; each process gets SIGINT instead and
    // leaves through its own shutdown path.
    let deadline = Instant::now() + Duration::from_secs(120);
    let alive = |pid: &u32| std::path::Path::new(&format!("/proc/{pid}")).exists();
    while pids.iter().any(alive) {
        assert!(
            Instant::now() < deadline,
            "processes left running after the launcher died: {:?}",
            pids.iter().filter(|p| alive(p)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    for f in [
        "learner.json",
        "replay.json",
        "checkpoints/last.safetensors",
    ] {
        assert!(
            run_dir.join(f).exists(),
            "{f} missing: not a clean shutdown"
        );
    }
    let report = read_json(&run_dir.join("learner.json"));
    assert!(u(&report, "updates") < 1_000_000, "{report}");
}

#[test]
fn an_actor_killed_mid_run_is_restarted_each_life_reconciles_and_a_neighbour_run_is_untouched() {
    use shmrl_proto::ledger::{ledger_path, read_life};
    let _shm = shared_memory_shared();
    let dir = scratch("kill-actor");
    let runs = dir.join("runs");
    let launcher = spawn_quick_run(
        "kill-actor",
        &runs,
        &["run.learner_updates=4000"],
        Stdio::piped(),
    );
    // A second run on the machine at the same time, under another run id: it must never see
    // the first run's data (its channels are named by run id).
    let neighbour = std::thread::spawn(|| run_topology("kill-actor-neighbour", QUICK, &[]));
    let run_dir = runs.join("kill-actor");
    // Kill actor 0 once its first life has sent a few dozen chunks and the learner trains.
    let first_life = ledger_path(&run_dir, 0, 0);
    let deadline = Instant::now() + Duration::from_secs(90);
    let victim = loop {
        let training = std::fs::read_to_string(run_dir.join("metrics.csv"))
            .unwrap_or_default()
            .contains("losses/qf1_loss");
        match read_life(&first_life) {
            Ok(l) if training && l.chunks >= 40 => break l,
            _ => {}
        }
        assert!(Instant::now() < deadline, "actor 0 never got going");
        std::thread::sleep(Duration::from_millis(50));
    };
    // Meanwhile: the run's shared memory is its owner's alone, and no process of it holds an
    // internet socket.
    let pids = [vec![launcher.id()], children(launcher.id())].concat();
    assert_eq!(
        pids.len(),
        5,
        "launcher, replay server, learner, 2 actors: {pids:?}"
    );
    let internet = internet_socket_inodes();
    for &pid in &pids {
        let held: Vec<_> = socket_inodes(pid)
            .intersection(&internet)
            .copied()
            .collect();
        assert!(
            held.is_empty(),
            "process {pid} holds internet sockets {held:?}"
        );
    }
    for segment in iceoryx_segments() {
        let Ok(meta) = std::fs::metadata(format!("/dev/shm/{segment}")) else {
            continue;
        };
        // iceoryx2's machine-wide node-id counter is writable by every user by design (any
        // user's node draws a unique id from it); it holds that counter and no run data.
        if segment.ends_with(".global_mgmt") {
            assert!(meta.len() <= 64, "{segment}: {} bytes", meta.len());
            continue;
        }
        let mode = std::os::unix::fs::PermissionsExt::mode(&meta.permissions());
        assert_eq!(mode & 0o077, 0, "/dev/shm/{segment} has mode {mode:o}");
    }
    assert_eq!(unsafe { libc::kill(victim.pid as i32, libc::SIGKILL) }, 0);
    let out = launcher.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = read_json(&run_dir.join("summary.json"));
    assert_eq!(summary["budget_reached"], true, "{summary}");
    assert_eq!(summary["reconciled"], true, "{summary}");
    let actors = summary["actors"].as_array().unwrap();
    let killed = &actors[0];
    assert_eq!(u(killed, "restarts"), 1, "{killed}");
    let lives = killed["lives"].as_array().unwrap();
    assert_eq!(lives.len(), 2, "{killed}");
    let (dead, second) = (&lives[0], &lives[1]);
    assert_eq!(dead["ended"], "signal: 9 (SIGKILL)", "{dead}");
    assert_eq!(dead["finished"], false);
    assert!(u(dead, "published_chunks") >= victim.chunks, "{dead}");
    // Each side counted apart: what the dead life published and what the server took from it
    // differ by its loss, which is never negative and at most what can be in flight (the
    // subscriber's queue and the chunk being sent).
    let lost_chunks = dead["lost_chunks"].as_i64().unwrap();
    let queue = shmrl_proto::channels::TRANSITION_QUEUE as i64;
    assert!((0..=queue + 1).contains(&lost_chunks), "{dead}");
    assert_eq!(
        u(dead, "published") as i64,
        (u(dead, "received") + u(dead, "refused")) as i64 + dead["lost"].as_i64().unwrap()
    );
    assert_eq!(second["ended"], "exit status: 0", "{second}");
    assert_eq!(second["finished"], true);
    assert!(
        u(second, "received") > 0,
        "the second life sent rows: {second}"
    );
    assert_eq!(second["lost"].as_i64(), Some(0), "{second}");
    // The actor's line is the sum of its lives; the untouched actor has one life and no loss.
    assert_eq!(
        u(killed, "received"),
        u(dead, "received") + u(second, "received")
    );
    assert_eq!(killed["lost"], dead["lost"]);
    assert_eq!(u(&actors[1], "restarts"), 0);
    assert_eq!(actors[1]["lost"].as_i64(), Some(0));
    let received: u64 = actors.iter().map(|a| u(a, "received")).sum();
    assert_eq!(u(&summary["replay"], "total_inserted"), received);
    assert_eq!(summary["lost"], killed["lost"]);
    let (other, _) = neighbour.join().unwrap();
    assert_eq!(other["reconciled"], true, "{other}");
    let others = other["actors"].as_array().unwrap();
    assert!(others
        .iter()
        .all(|a| u(a, "restarts") == 0 && a["lost"] == 0));
    let received: u64 = others.iter().map(|a| u(a, "received")).sum();
    assert_eq!(u(&other["replay"], "total_inserted"), received);
    assert_eq!(u(&other["replay"], "refused_wrong_spec"), 0);
    assert_eq!(u(&summary["replay"], "refused_wrong_spec"), 0);
}

#[test]
fn a_learner_killed_mid_run_resumes_from_its_last_checkpoint_and_the_run_reaches_its_budget() {
    let _shm = shared_memory_shared();
    let runs = scratch("kill-learner").join("runs");
    let launcher = spawn_quick_run(
        "kill-learner",
        &runs,
        &["run.learner_updates=3000", "learner.checkpoint_every=500"],
        Stdio::piped(),
    );
    let run_dir = runs.join("kill-learner");
    let checkpoints = run_dir.join("checkpoints");
    let deadline = Instant::now() + Duration::from_secs(90);
    while !checkpoints.join("last.optimizer.safetensors").exists() {
        assert!(
            Instant::now() < deadline,
            "no checkpoint with optimiser state"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    let saved = u(&read_json(&checkpoints.join("last.json")), "updates");
    let summary = kill_and_finish(launcher, "learner", &run_dir);
    assert_eq!(
        summary["stop_reason"], "learner_updates 3000 reached",
        "{summary}"
    );
    assert_eq!(
        summary["learner_lives_ended"],
        serde_json::json!(["signal: 9 (SIGKILL)", "exit status: 0"])
    );
    assert_eq!(summary["learner_life"], 1);
    assert_eq!(u(&summary, "learner_updates"), 3000);
    // the second life went on from the last checkpoint the first one saved
    let resumed = u(&summary, "learner_resumed_from_updates");
    assert!(
        resumed >= saved && resumed.is_multiple_of(500) && resumed < 3000,
        "{resumed}, {saved}"
    );
    // nothing the actors sent was lost while the learner was down, and they act on the new
    // life's weights (its versions count from 2^32)
    assert_eq!(summary["reconciled"], true, "{summary}");
    assert_eq!(summary["lost"], 0, "{summary}");
    for actor in summary["actors"].as_array().unwrap() {
        assert!(u(actor, "weight_version") > 1 << 32, "{actor}");
    }
    // one learning curve across both lives: one header, updates past the resume point
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(csv.matches("wall_s,updates,env_steps").count(), 1);
    assert_eq!(last_logged_updates(&run_dir), 3000);
}

/// The pid of the launcher's child whose program is `name`.
fn child_named(launcher: u32, name: &str) -> u32 {
    children(launcher)
        .into_iter()
        .find(|pid| {
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let argv0 = cmdline.split(|&b| b == 0).next().unwrap_or_default();
            argv0.ends_with(format!("/{name}").as_bytes())
        })
        .unwrap_or_else(|| panic!("{name} is a child of the launcher"))
}

/// Kills the launcher's child `name` with SIGKILL, waits for the run to end successfully, and
/// returns its summary.
fn kill_and_finish(
    launcher: std::process::Child,
    name: &str,
    run_dir: &std::path::Path,
) -> serde_json::Value {
    let child = child_named(launcher.id(), name);
    unsafe { libc::kill(child as i32, libc::SIGKILL) };
    finish(launcher, run_dir)
}

/// Waits for the run to end successfully and returns its summary.
fn finish(launcher: std::process::Child, run_dir: &std::path::Path) -> serde_json::Value {
    let out = launcher.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    read_json(&run_dir.join("summary.json"))
}

#[test]
fn a_killed_replay_server_restarts_from_its_snapshot_and_every_row_is_received_or_counted_lost() {
    let _shm = shared_memory_shared();
    let runs = scratch("kill-replay").join("runs");
    let sets = [
        "run.learner_updates=0",
        "run.env_steps=16000",
        "replay.snapshot_every_seconds=1",
    ];
    let launcher = spawn_quick_run("kill-replay", &runs, &sets, Stdio::piped());
    let run_dir = runs.join("kill-replay");
    let deadline = Instant::now() + Duration::from_secs(90);
    while !(run_dir.join("replay").join("snapshot.bin").exists()
        && std::fs::read_to_string(run_dir.join("metrics.csv"))
            .unwrap_or_default()
            .contains("losses/qf1_loss"))
    {
        assert!(Instant::now() < deadline, "no snapshot and no training");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(700));
    // The kill must land mid-run: a learner already at its budget's 15 000 updates would end
    // the run inside the restart's backoff, and the test would not test a restart.
    let updates_before_kill = last_logged_updates(&run_dir);
    assert!(
        updates_before_kill < 7500,
        "the learner was at {updates_before_kill} of 15000 updates before the kill"
    );
    let summary = kill_and_finish(launcher, "replay-server", &run_dir);
    assert_eq!(
        summary["stop_reason"], "env_steps 16000 reached",
        "{summary}"
    );
    assert_eq!(
        summary["replay_lives_ended"],
        serde_json::json!(["signal: 9 (SIGKILL)", "exit status: 0"])
    );
    assert_eq!(u(&summary, "env_steps"), 16000);
    // The learner went on sampling from the restarted server up to the budget's updates.
    assert_eq!(u(&summary, "learner_updates"), 15000, "{summary}");
    let restored = &summary["replay"]["restored"];
    assert!(u(restored, "rows") > 0, "{restored}");
    // What the dead server got after its last snapshot, and what was sent while none listened,
    // is lost: counted by the new server from the sequence gaps, and equal to what each
    // actor's ledger leaves unaccounted.
    assert_eq!(summary["reconciled"], true, "{summary}");
    let mut lost = 0;
    for actor in summary["actors"].as_array().unwrap() {
        assert_eq!(u(actor, "lost"), u(actor, "gap_rows"), "{actor}");
        assert_eq!(
            u(actor, "published"),
            u(actor, "received") + u(actor, "refused") + u(actor, "lost")
        );
        lost += u(actor, "lost");
    }
    assert_eq!(u(&summary, "lost"), lost);
    assert_eq!(u(&summary["replay"], "total_inserted") + lost, 16000);
}

/// The largest update count in the run's metrics.csv so far.
fn last_logged_updates(run_dir: &std::path::Path) -> u64 {
    std::fs::read_to_string(run_dir.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(1)?.parse::<u64>().ok())
        .max()
        .unwrap_or(0)
}

#[test]
fn a_stopped_run_resumes_with_its_replay_buffer_counters_and_lives_and_reaches_its_budget() {
    let _shm = shared_memory_shared();
    let runs = scratch("resume").join("runs");
    let budget = ["run.learner_updates=0", "run.env_steps=8000"];
    let mut launcher = spawn_quick_run("resume", &runs, &budget, Stdio::null());
    let run_dir = runs.join("resume");
    let deadline = Instant::now() + Duration::from_secs(90);
    while !std::fs::read_to_string(run_dir.join("metrics.csv"))
        .unwrap_or_default()
        .contains("losses/qf1_loss")
    {
        assert!(Instant::now() < deadline, "the learner never started");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(launcher.id() as i32, libc::SIGINT) };
    assert!(launcher.wait().unwrap().success());
    let first = read_json(&run_dir.join("summary.json"));
    assert_eq!(first["stop_reason"], "interrupted (Ctrl-C)", "{first}");
    assert_eq!(first["budget_reached"], false);
    let held = u(&first["replay"], "buffer_len");
    assert!(held > 0 && held < 8000, "{first}");
    // The snapshot at exit holds every row the server held, and reads back as a snapshot.
    let snapshots = &first["replay"]["snapshots"];
    assert_eq!(u(snapshots, "written"), 1, "{snapshots}");
    assert_eq!(u(snapshots, "last_rows"), held);
    let snapshot = run_dir.join("replay").join("snapshot.bin");
    let good = std::fs::read(&snapshot).unwrap();
    assert_eq!(u(snapshots, "last_bytes"), good.len() as u64);

    // A damaged snapshot stops the resume at the replay server's start, naming the file and
    // what is wrong; the run folder keeps what it had.
    std::fs::write(&snapshot, &good[..good.len() / 2]).unwrap();
    let resume = |sets: &[&str]| {
        let mut args = vec!["run", "--resume", run_dir.to_str().unwrap(), "--quiet"];
        args.push("--no-plots");
        for set in sets {
            args.extend(["--set", set]);
        }
        shmrl(&args)
    };
    let out = resume(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("replay-server exited during start-up")
            && stderr.contains(&snapshot.display().to_string())
            && stderr.contains("truncated"),
        "{stderr}"
    );
    assert_eq!(read_json(&run_dir.join("summary.json")), first);
    std::fs::write(&snapshot, &good).unwrap();
    // Overrides that would change what the stored rows and checkpoints mean are refused.
    let out = resume(&["algorithm.actor_hidden=[32,32]"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("a resumed run keeps its spec"),
        "{stderr}"
    );

    let out = resume(&[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = read_json(&run_dir.join("summary.json"));
    assert_eq!(
        summary["stop_reason"], "env_steps 8000 reached",
        "{summary}"
    );
    assert_eq!(summary["budget_reached"], true);
    assert_eq!(u(&summary, "env_steps"), 8000);
    assert_eq!(u(&summary["replay"], "total_inserted"), 8000);
    // It went on from the first session's rows and checkpoint, not from scratch.
    let resumed = &summary["resumed"];
    assert_eq!(u(resumed, "session"), 2, "{resumed}");
    assert_eq!(u(resumed, "transitions_restored"), held);
    assert_eq!(
        u(resumed, "checkpoint_updates"),
        u(&first, "learner_updates"),
        "the learner saved its last checkpoint at the stop"
    );
    assert_eq!(summary["learner_life"], 1);
    let sessions = summary["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 2);
    assert_eq!(sessions[0]["stop_reason"], "interrupted (Ctrl-C)");
    // Every actor's lives span both sessions and reconcile across the restore.
    assert_eq!(summary["reconciled"], true, "{summary}");
    assert_eq!(summary["lost"], 0);
    for (actor, before) in summary["actors"]
        .as_array()
        .unwrap()
        .iter()
        .zip(first["actors"].as_array().unwrap())
    {
        let lives = actor["lives"].as_array().unwrap();
        assert_eq!(lives.len(), 2, "{actor}");
        assert_eq!(u(&lives[0], "published"), u(before, "published"));
        assert_eq!(u(&lives[0], "received"), u(before, "received"));
        assert_eq!(lives[0]["ended"], "exit status: 0");
        assert_eq!(u(actor, "env_steps"), 4000);
    }
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(csv.matches("wall_s,updates,env_steps").count(), 1);
}

#[test]
fn short_training_beats_random_and_zero_action_by_a_wide_margin() {
    let _shm = shared_memory_shared();
    let (random, zero) = learn_baselines();
    let (summary, run_dir) = run_topology("learn", "tests/topologies/learn.toml", &[]);
    let eval = &summary["eval"];
    let learned = eval["success_rate"].as_f64().unwrap();
    assert_eq!(u(eval, "episodes"), 100);
    // A learner that does not learn keeps the initial near-zero action (≈ zero's rate) or
    // crashes; 0.15 above the better baseline is 5 σ of a 100-episode rate out of its reach.
    // Measured here: 0.99 at the end of the budget on seeds 1 and 2.
    assert!(
        learned >= random.max(zero) + 0.15,
        "learned {learned} vs random {random}, zero {zero}"
    );
    // `shmrl eval` on the run folder reproduces the summary's evaluation exactly (same seeds).
    let out = shmrl(&["eval", run_dir.to_str().unwrap(), "--episodes", "100"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let again: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(again["success_rate"].as_f64(), Some(learned));
    assert_eq!(again["mean_return"], eval["mean_return"]);
}

#[test]
fn a_double_dqn_run_learns_beside_a_planners_demonstrations_recorded_on_its_env() {
    let _shm = shared_memory_shared();
    const DEMOS: &str = "tests/topologies/demos.toml";
    let dir = scratch("demos-teacher");
    let stem = dir.join("teacher").display().to_string();
    let record = [
        "env",
        "plan",
        "--record",
        &stem,
        "--episodes",
        "3",
        "--samples",
        "2",
        "--depth",
        "0",
        "--env-from",
        DEMOS,
    ];
    let out = shmrl(&record);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let header = read_json(&dir.join("teacher.json"));
    let made_by = &header["made_by"];
    let endings = ["arrived_without_crash", "crashed", "deadline"]
        .iter()
        .map(|k| u(made_by, k))
        .sum::<u64>();
    assert_eq!(endings, 3, "{header}");
    // Each episode lasts 1..=13 steps of 1 s, one row per step.
    let rows = u(&header, "rows");
    assert!((3..=39).contains(&rows), "{header}");
    let bytes = std::fs::metadata(dir.join("teacher.rows")).unwrap().len();
    let row_floats = 2 * u(&header, "obs_dim") + 1 + 4;
    assert_eq!(bytes, rows * row_floats * 4);

    let (summary, run_dir) = run_topology("demos-run", DEMOS, &[]);
    assert_eq!(u(&summary, "learner_updates"), 300, "{summary}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    let margins: Vec<f64> = metrics
        .lines()
        .filter(|l| l.contains("losses/demo_margin_loss"))
        .map(|l| l.rsplit(',').next().unwrap().parse().unwrap())
        .collect();
    // Logged every 100 updates.
    assert_eq!(margins.len(), 3, "{metrics}");
    assert!(
        margins.iter().all(|m| m.is_finite() && *m >= 0.0),
        "{margins:?}"
    );

    // A recording of other env settings is refused by name, and the file is left as it was.
    let runs = scratch("demos-refused").join("runs").display().to_string();
    let out = shmrl(&[
        "run",
        DEMOS,
        "--runs-dir",
        &runs,
        "--quiet",
        "--no-plots",
        "--set",
        "env.preset=default",
    ]);
    assert!(!out.status.success());
    let mut said = String::from_utf8_lossy(&out.stderr).to_string();
    for log in std::fs::read_dir(&runs).unwrap().flatten() {
        if let Ok(text) = std::fs::read_to_string(log.path().join("logs").join("learner.log")) {
            said.push_str(&text);
        }
    }
    assert!(
        said.contains("field `algorithm.demonstrations`")
            && said.contains("differ at preset (file: \"tutorial\", run: \"default\")"),
        "{said}"
    );
    assert_eq!(read_json(&dir.join("teacher.json")), header);
}
