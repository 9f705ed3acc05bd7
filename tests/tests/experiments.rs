//! Every experiment of deploy/experiments/ end to end at a tiny budget: real processes, real
//! MuJoCo, real libtorch; the protocol's counts reconcile and its outputs exist.

use shmrl_tests::{binary, read_json, root, scratch, shmrl, u};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Every topology in deploy/experiments/ (new ones are picked up without touching this test).
fn experiments() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(root().join("deploy/experiments"))
        .unwrap()
        .filter_map(|e| {
            let path = e.ok()?.path();
            (path.extension()? == "toml").then(|| path.file_stem()?.to_str().map(String::from))?
        })
        .collect();
    names.sort();
    assert!(names.len() >= 10, "experiments found: {names:?}");
    names
}

#[test]
fn every_experiment_runs_the_protocol_at_a_tiny_budget() {
    for name in experiments() {
        let half_cheetah = name.starts_with("halfcheetah-");
        let dir = scratch(&format!("experiment-{name}"));
        let runs = dir.join("runs").display().to_string();
        let out_dir = dir.join("out").display().to_string();
        // 1 run; learning starts at 600 transitions; 2 test episodes. HalfCheetah: 1 training
        // episode (1000 steps, so 400 updates); intersection: 700 env steps (100 updates) and
        // the always-IDLE baseline on the same test seeds.
        let mut args = vec![
            "experiment",
            &name,
            "--runs",
            "1",
            "--test-episodes",
            "2",
            "--runs-dir",
            &runs,
            "--out-dir",
            &out_dir,
            "--quiet",
            "--set",
            "learner.learning_starts=600",
            "--set",
            "actors.random_steps=0",
            "--set",
            "run.final_eval_episodes=2",
            "--set",
            "learner.eval_episodes=1",
        ];
        if half_cheetah {
            args.extend(["--episodes", "1"]);
        } else {
            args.extend(["--set", "run.env_steps=700", "--baseline", "idle"]);
        }
        let out = shmrl(&args);
        assert!(
            out.status.success(),
            "{name}: {}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        let table = String::from_utf8_lossy(&out.stdout);
        assert!(table.contains("average end performance"), "{name}: {table}");
        let folder = std::fs::read_dir(dir.join("out"))
            .unwrap()
            .next()
            .expect("an experiment folder")
            .unwrap()
            .path();
        let results = read_json(&folder.join("results.json"));
        assert_eq!(results["runs"], 1, "{name}");
        let run = &results["per_run"][0];
        assert_eq!(run["test"]["episodes"], 2, "{name}");
        assert!(run["test"]["mean_return"].as_f64().unwrap().is_finite());
        let summary = read_json(
            &root()
                .join(run["run_dir"].as_str().unwrap())
                .join("summary.json"),
        );
        let actors = summary["actors"].as_array().unwrap();
        let published: u64 = actors.iter().map(|a| u(a, "published")).sum();
        let received: u64 = actors.iter().map(|a| u(a, "received")).sum();
        assert_eq!(published, received, "{name}: {summary}");
        assert!(actors.iter().all(|a| a["lost"] == 0), "{name}: {summary}");
        assert_eq!(u(&summary, "env_steps"), published, "{name}");
        // Only the TD3 file asks for `auto` (bf16 where this CPU multiplies it; parity measured)
        let bf16_here = shmrl_proto::process::cpu_multiplies_bf16();
        let expected = if name == "halfcheetah-td3-cleanrl" && bf16_here {
            "bf16"
        } else {
            "fp32"
        };
        assert_eq!(summary["learner_precision"], expected, "{name}");
        let curves = std::fs::read_to_string(folder.join("curves.csv")).unwrap();
        let episodes = curves.lines().count() - 1;
        if half_cheetah {
            assert_eq!(results["env"], "half-cheetah");
            assert_eq!(run["training_episodes"], 1, "{name}: {run}");
            assert_eq!(run["test"]["mean_length"], 1000.0, "{name}");
            assert_eq!(u(&summary, "env_steps"), 1000, "{name}: {summary}");
            assert_eq!(u(&summary, "learner_updates"), 400, "{name}: {summary}");
            assert_eq!(episodes, 1, "{name}: header + 1 episode\n{curves}");
        } else {
            assert_eq!(results["env"], "intersection");
            // each actor stops at its share of the budget, overshooting by less than its envs
            let steps = u(&summary, "env_steps");
            assert!((700..708).contains(&steps), "{name}: {steps} env steps");
            // the 100 env steps past learning_starts earn updates at the file's own rate
            let file = shmrl_tests::root().join(format!("deploy/experiments/{name}.toml"));
            let topology: toml::Table =
                toml::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
            let per_insert = topology["learner"]
                .get("updates_per_insert")
                .and_then(|v| v.as_float())
                .unwrap_or(1.0);
            let earned = (100.0 * per_insert).round() as u64;
            assert_eq!(u(&summary, "learner_updates"), earned, "{name}: {summary}");
            assert!(episodes >= 700 / 13, "{name}: {episodes} training episodes");
            let baseline = &results["baseline"];
            assert_eq!(baseline["policy"], "idle", "{name}");
            assert_eq!(baseline["episodes"], 2, "{name}");
            assert!(table.contains("baseline `idle`"), "{name}: {table}");
        }
        assert!(folder.join("learning_curve.png").exists(), "{name}");
        assert!(folder.join("results.md").exists(), "{name}");
        if name == "intersection-best" {
            check_resume(&args, &folder, &results);
        }
    }
}

/// `--resume` of a finished experiment keeps its run (no training) and tests it again on the
/// same seeds; one asked to do something else is refused, naming what differs.
fn check_resume(args: &[&str], folder: &std::path::Path, results: &serde_json::Value) {
    let folder_arg = folder.display().to_string();
    let mut again = args.to_vec();
    again.extend(["--resume", &folder_arg]);
    let out = shmrl(&again);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("reached its budget earlier; kept"),
        "{stderr}"
    );
    let resumed = read_json(&folder.join("results.json"));
    assert_eq!(resumed["per_run"][0]["test"], results["per_run"][0]["test"]);
    assert_eq!(
        resumed["per_run"][0]["run_dir"],
        results["per_run"][0]["run_dir"]
    );
    let mut other = again.clone();
    let position = other.iter().position(|a| *a == "--test-episodes").unwrap();
    other[position + 1] = "3";
    let out = shmrl(&other);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && stderr.contains("test_episodes is 3 here, the experiment was started with 2"),
        "{stderr}"
    );

    // More runs than planned add the next seed; two workers, each run's processes on its CPU.
    let position = again.iter().position(|a| *a == "--runs").unwrap();
    again[position + 1] = "2";
    again.extend(["--parallel", "2"]);
    let out = shmrl(&again);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("runs 1 → 2"), "{stderr}");
    let grown = read_json(&folder.join("results.json"));
    assert_eq!(grown["runs"], 2, "{grown}");
    assert_eq!(grown["per_run"][0]["test"], results["per_run"][0]["test"]);
    assert_eq!(grown["per_run"][1]["seed"], 2);
    assert_eq!(grown["per_run"][1]["test"]["episodes"], 2);
    let plan = read_json(&folder.join("plan.json"));
    assert_eq!(plan["runs"], 2);
    let run2 = root().join(grown["per_run"][1]["run_dir"].as_str().unwrap());
    let stored: toml::Table =
        toml::from_str(&std::fs::read_to_string(run2.join("topology.toml")).unwrap()).unwrap();
    let cpu = stored["learner"]["cpu"].as_integer().unwrap();
    assert!(
        stderr.contains(&format!("run 2/2 (seed 2) on CPU {cpu}")),
        "{stderr}"
    );
    assert_eq!(stored["replay"]["cpu"].as_integer(), Some(cpu));
    assert_eq!(
        stored["actors"]["cpus"].as_array().unwrap(),
        &vec![toml::Value::Integer(cpu)]
    );
}

#[test]
fn an_unknown_experiment_lists_the_known_ones() {
    let out = shmrl(&["experiment", "halfcheetah-nope", "--runs", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"halfcheetah-nope\""), "{err}");
    assert!(err.contains("halfcheetah-clipped-sigma0.1"), "{err}");
}

/// Ctrl-C stops every run of an experiment that trains its runs side by side (`--parallel`),
/// not only the first run to look, and says how to go on.
#[test]
fn ctrl_c_stops_every_run_of_a_parallel_experiment() {
    let dir = scratch("experiment-ctrl-c");
    let runs = dir.join("runs");
    let (runs_arg, out_arg) = (
        runs.display().to_string(),
        dir.join("out").display().to_string(),
    );
    let mut experiment = Command::new(binary("shmrl"))
        .args([
            "experiment",
            "intersection-best",
            "--runs",
            "2",
            "--parallel",
            "2",
            "--test-episodes",
            "2",
            "--runs-dir",
            &runs_arg,
            "--out-dir",
            &out_arg,
            "--quiet",
            // a budget neither run reaches in this test: only Ctrl-C ends them
            "--set",
            "run.env_steps=50000000",
            "--set",
            "learner.learning_starts=600",
            "--set",
            "actors.random_steps=0",
        ])
        .current_dir(root())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start shmrl experiment");
    let run_dirs = || -> Vec<std::path::PathBuf> {
        let mut dirs: Vec<_> = std::fs::read_dir(&runs)
            .map(|d| d.filter_map(|e| Some(e.ok()?.path())).collect())
            .unwrap_or_default();
        dirs.sort();
        dirs
    };
    let updating = |dir: &std::path::Path| {
        std::fs::read_to_string(dir.join("metrics.csv")).is_ok_and(|rows| rows.contains("losses/"))
    };
    let deadline = Instant::now() + Duration::from_secs(180);
    while !(run_dirs().len() == 2 && run_dirs().iter().all(|d| updating(d))) {
        assert!(
            Instant::now() < deadline,
            "both runs' learners never started updating: {:?}",
            run_dirs()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    unsafe { libc::kill(experiment.id() as i32, libc::SIGINT) };
    // A guard against a hang, not a timing: before the fix the second run trained on to its
    // 50 M-step budget.
    let guard = Instant::now() + Duration::from_secs(300);
    let status = loop {
        if let Some(status) = experiment.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > guard {
            let _ = experiment.kill();
            panic!(
                "shmrl experiment still running 300 s after Ctrl-C: {:?}",
                run_dirs()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut experiment.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(
        !status.success(),
        "an interrupted experiment fails: {stderr}"
    );
    assert!(
        stderr.contains("no table written") && stderr.contains("--resume"),
        "{stderr}"
    );
    for run in run_dirs() {
        let summary = read_json(&run.join("summary.json"));
        assert_eq!(
            summary["stop_reason"],
            "interrupted (Ctrl-C)",
            "{}",
            run.display()
        );
        assert!(u(&summary, "env_steps") < 50_000_000);
    }
}
