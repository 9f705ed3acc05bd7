//! Every experiment of deploy/experiments/ end to end at a tiny budget: real processes, real
//! MuJoCo, real libtorch; the protocol's counts reconcile and its outputs exist.

use shmrl_tests::{read_json, root, scratch, shmrl, u};

const EXPERIMENTS: &[&str] = &[
    "halfcheetah-ddpg-sigma0.1",
    "halfcheetah-ddpg-sigma0.8",
    "halfcheetah-clipped-sigma0.1",
    "halfcheetah-clipped-sigma0.8",
    "halfcheetah-td3-cleanrl",
];

#[test]
fn every_experiment_runs_the_protocol_at_a_tiny_budget() {
    for name in EXPERIMENTS {
        let dir = scratch(&format!("experiment-{name}"));
        let runs = dir.join("runs").display().to_string();
        let out_dir = dir.join("out").display().to_string();
        // 1 run × 1 training episode (1000 steps); learning starts at 600 so that every
        // algorithm does 400 updates; 2 test episodes.
        let out = shmrl(&[
            "experiment",
            name,
            "--runs",
            "1",
            "--episodes",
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
        ]);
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
        assert_eq!(results["env"], "half-cheetah");
        let run = &results["per_run"][0];
        assert_eq!(run["training_episodes"], 1, "{name}: {run}");
        assert_eq!(run["test"]["episodes"], 2, "{name}");
        assert_eq!(run["test"]["mean_length"], 1000.0, "{name}");
        assert!(run["test"]["mean_return"].as_f64().unwrap().is_finite());
        let summary = read_json(
            &root()
                .join(run["run_dir"].as_str().unwrap())
                .join("summary.json"),
        );
        assert_eq!(u(&summary, "env_steps"), 1000, "{name}: {summary}");
        assert_eq!(u(&summary, "learner_updates"), 400, "{name}: {summary}");
        let actor = &summary["actors"][0];
        assert_eq!(u(actor, "published"), 1000);
        assert_eq!(u(actor, "received"), 1000);
        assert_eq!(u(actor, "lost"), 0);
        let curves = std::fs::read_to_string(folder.join("curves.csv")).unwrap();
        assert_eq!(
            curves.lines().count(),
            2,
            "{name}: header + 1 episode\n{curves}"
        );
        assert!(folder.join("learning_curve.png").exists(), "{name}");
        assert!(folder.join("results.md").exists(), "{name}");
    }
}

#[test]
fn an_unknown_experiment_lists_the_known_ones() {
    let out = shmrl(&["experiment", "halfcheetah-nope", "--runs", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"halfcheetah-nope\""), "{err}");
    assert!(err.contains("halfcheetah-clipped-sigma0.1"), "{err}");
}
