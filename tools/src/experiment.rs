//! `shmrl experiment NAME --runs N [--episodes E]`: the HalfCheetah report's protocol for one of
//! `deploy/experiments/*.toml` — N independent runs (seeds 1..=N) of E training episodes each,
//! then 100 deterministic test episodes of each run's final policy; a results table like the
//! report's and a mean learning curve with a band over runs.
//!
//! Leaves `experiments/<name>-<time>/`: `plan.json` (what was asked), `results.json`,
//! `results.md`, `curves.csv` (one row per run and training episode) and `learning_curve.png`,
//! beside the run folders `runs/<name>-<time>-run<k>/`. `--resume` goes on with an interrupted
//! experiment: a run that reached its budget is kept, a stopped one resumed (`shmrl run
//! --resume`), the others started; one is never reported half-done. `--parallel P` trains P
//! runs at once, each with all of its processes on a CPU of its own.

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use shmrl_launcher::launch::{self, LaunchOptions};
use shmrl_policy::eval::{eval_seeds, evaluate};
use shmrl_policy::load_checkpoint;
use shmrl_proto::spec::SeedUse;
use shmrl_proto::Topology;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct ExperimentOptions {
    /// A name in `deploy/experiments/` or a topology path.
    pub experiment: String,
    pub runs: u32,
    /// Training episodes per run (absent: the topology's own budget).
    pub episodes: Option<u64>,
    pub test_episodes: usize,
    /// A baseline policy (`envtools::make_policy` spec, e.g. `idle`, `random`, `zero`) evaluated
    /// on the first run's test seeds and tabled beside the runs.
    pub baseline: Option<String>,
    pub overrides: Vec<String>,
    pub runs_dir: PathBuf,
    pub out_dir: PathBuf,
    pub bin_dir: PathBuf,
    pub show_progress: bool,
    /// The folder of an interrupted experiment to go on with.
    pub resume: Option<PathBuf>,
    /// Runs trained at once (1: one after the other, each placed as its topology says).
    pub parallel: usize,
}

/// `deploy/experiments/NAME.toml`, or NAME itself when it is a file.
pub fn resolve(experiment: &str) -> Result<PathBuf> {
    let as_path = PathBuf::from(experiment);
    if as_path.is_file() {
        return Ok(as_path);
    }
    let named = Path::new("deploy/experiments").join(format!("{experiment}.toml"));
    if named.is_file() {
        return Ok(named);
    }
    let known: Vec<String> = std::fs::read_dir("deploy/experiments")
        .map(|d| {
            let mut names: Vec<String> = d
                .filter_map(|e| e.ok())
                .filter_map(|e| {
                    let p = e.path();
                    (p.extension()? == "toml").then(|| p.file_stem()?.to_str().map(String::from))?
                })
                .collect();
            names.sort();
            names
        })
        .unwrap_or_default();
    bail!(
        "experiment {experiment:?}: not a topology file and not in deploy/experiments/ (known: {})",
        known.join(", ")
    )
}

/// One run's outcome as the table needs it.
struct RunResult {
    seed: u64,
    run_dir: PathBuf,
    train_seconds: f64,
    total_seconds: f64,
    episodes: Vec<f64>,
    test: Value,
    best_eval: Value,
}

fn training_returns(metrics_csv: &Path) -> Result<Vec<f64>> {
    Ok(shmrl_launcher::metrics::read(metrics_csv)?
        .into_iter()
        .filter(|r| r.name == "charts/episodic_return")
        .map(|r| r.value)
        .collect())
}

/// The mean and the sample standard deviation (K − 1 in the denominator, as `shmrl compare`
/// reports it: the runs are a sample of the training procedure's outcomes); one value has no
/// spread to estimate, and reads 0.
fn mean_std(xs: &[f64]) -> (f64, f64) {
    let over_runs = crate::compare::over_runs(xs);
    (over_runs.mean, over_runs.std.unwrap_or(0.0))
}

/// The experiment's test episodes: drawn from the experiment's base seed for every run, and
/// disjoint from every training and evaluation seed by construction (`SeedUse`).
fn test_seeds(topology: &shmrl_proto::Topology, episodes: usize) -> Vec<u64> {
    eval_seeds(topology.run.seed, SeedUse::ExperimentTest, episodes)
}

/// The rates a test reports, each with its standard error in `<name>_se`.
const RATES: [&str; 3] = ["success_rate", "success_without_crash_rate", "crash_rate"];

/// Mean over runs of `key` and its standard error: the runs' own standard errors combined,
/// √(Σ seᵢ²)/K (each run's test is an independent draw of its policy's episodes).
fn mean_with_se(results: &[RunResult], key: &str) -> (f64, f64) {
    let k = results.len() as f64;
    let mean = results.iter().map(|r| num(&r.test, key)).sum::<f64>() / k;
    let se_key = format!("{key}_se");
    let se = results
        .iter()
        .map(|r| num(&r.test, &se_key).powi(2))
        .sum::<f64>()
        .sqrt()
        / k;
    (mean, se)
}

/// Each rate of the runs' mean against the baseline's on the same seeds, twice: with the test
/// episodes' error only (these K policies against the baseline), and, from 2 runs on, with
/// the standard error over runs (the training procedure against it: runs of one
/// configuration spread far more than one test's episodes do) — `over_runs`, null for 1 run.
fn baseline_comparisons(results: &[RunResult], baseline: &Value) -> Value {
    let mut out = serde_json::Map::new();
    for key in RATES.iter().copied().chain(["mean_return"]) {
        let (mean, se) = mean_with_se(results, key);
        let (b, b_se) = (num(baseline, key), num(baseline, &format!("{key}_se")));
        let mut c = json!(shmrl_policy::eval::compare(mean, se, b, b_se));
        let ends: Vec<f64> = results.iter().map(|r| num(&r.test, key)).collect();
        c["over_runs"] = match crate::compare::over_runs(&ends).se {
            Some(runs_se) => json!(shmrl_policy::eval::compare(mean, runs_se, b, b_se)),
            None => Value::Null,
        };
        out.insert(key.to_string(), c);
    }
    Value::Object(out)
}

fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

/// A run's training time (every session's wall time, for a run resumed across sessions) and
/// its total time: the earlier sessions' wall time plus what this experiment session spent on
/// it (`this_session`: its own session and the test episodes; only the test for a run kept
/// from an earlier session, `ran_now` false).
fn run_seconds(summary: &Value, ran_now: bool, this_session: f64) -> (f64, f64) {
    let Some(sessions) = summary["sessions"].as_array() else {
        let train = num(summary, "train_seconds");
        return match ran_now {
            true => (train, this_session),
            false => (train, num(summary, "wall_seconds") + this_session),
        };
    };
    let walls: Vec<f64> = sessions.iter().map(|x| num(x, "wall_seconds")).collect();
    let earlier = match ran_now {
        true => &walls[..walls.len().saturating_sub(1)],
        false => &walls[..],
    };
    (
        walls.iter().sum(),
        earlier.iter().sum::<f64>() + this_session,
    )
}

pub fn run(opts: ExperimentOptions) -> Result<Value> {
    if opts.runs == 0 {
        bail!("--runs 0: expected at least 1 run");
    }
    if opts.episodes == Some(0) {
        bail!("--episodes 0: expected at least 1 training episode");
    }
    check_parallel(opts.parallel, available_cpus())?;
    let topology_path = resolve(&opts.experiment)?;
    let (topology, _) = launch::load_topology(&topology_path, &opts.overrides)?;
    let name = topology_path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("experiment")
        .to_string();
    let probe = shmrl_envs::make(&topology.env.id, &topology.env.params)?;
    let episode_steps = u64::from(probe.max_episode_steps());
    let out = match &opts.resume {
        Some(dir) => dir.clone(),
        None => opts.out_dir.join(format!("{name}-{}", launch::timestamp())),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    check_plan(&out, &opts, &topology_path)?;
    let plan = Plan {
        opts: &opts,
        topology_path: &topology_path,
        topology: &topology,
        name: &name,
        episode_steps,
        run_prefix: out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| name.clone()),
        out: &out,
    };
    let results = if opts.parallel == 1 {
        (0..opts.runs)
            .map(|i| plan.train_and_test(i, None))
            .collect::<Result<Vec<_>>>()?
    } else {
        plan.train_and_test_in_parallel()?
    };
    let baseline = plan.baseline()?;
    let report = plan.report(&results, &baseline);
    std::fs::write(
        out.join("results.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    let md = plan.markdown(&results, &baseline, &report);
    std::fs::write(out.join("results.md"), &md)?;
    let mut csv = String::from("run,seed,episode,return\n");
    for (i, r) in results.iter().enumerate() {
        for (e, ret) in r.episodes.iter().enumerate() {
            let _ = writeln!(csv, "{},{},{},{ret}", i + 1, r.seed, e + 1);
        }
    }
    std::fs::write(out.join("curves.csv"), csv)?;
    shmrl_launcher::summary::plot_script(
        "plot_experiment.py",
        &[out.join("curves.csv"), out.join("learning_curve.png")],
        &format!("{name} ({} runs)", opts.runs),
    );
    print!("{md}");
    eprintln!("experiment folder: {}", out.display());
    Ok(report)
}

fn available_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `--parallel P` places each of P concurrent runs on a CPU of its own, so P may not exceed them.
fn check_parallel(parallel: usize, cpus: usize) -> Result<()> {
    if parallel == 0 {
        bail!("--parallel 0: expected at least 1 (runs trained at once)");
    }
    if parallel > cpus {
        bail!(
            "--parallel {parallel}: this machine has {cpus} CPU(s); expected at most {cpus} \
             (each run's processes share one CPU of their own)"
        );
    }
    Ok(())
}

/// The overrides that put every process of a run on `cpu`: its actors, its replay server, its
/// learner (one intra-op thread) and so its evaluator, which follows the actors.
fn placement_on(cpu: usize) -> Vec<String> {
    vec![
        format!("actors.cpus=[{cpu}]"),
        format!("replay.cpu={cpu}"),
        format!("learner.cpu={cpu}"),
        "learner.threads=1".into(),
        // one CPU leaves a side thread no core of its own, and nothing to yield to
        "learner.parallel_critics=false".into(),
        "actors.nice=0".into(),
        "replay.nice=0".into(),
    ]
}

/// One experiment's fixed inputs.
struct Plan<'a> {
    opts: &'a ExperimentOptions,
    topology_path: &'a Path,
    topology: &'a Topology,
    name: &'a str,
    episode_steps: u64,
    /// Run `k` (from 1) is `runs/<run_prefix>-run<k>`: the experiment folder's name.
    run_prefix: String,
    out: &'a Path,
}

/// What an experiment was asked to do, in its folder: a resumed experiment must ask the same,
/// except that it may ask for more runs (more seeds for an experiment already done; the plan
/// then records the new count). Fewer runs would drop runs from its table, so they are refused.
fn check_plan(out: &Path, opts: &ExperimentOptions, topology_path: &Path) -> Result<()> {
    let plan = json!({
        "experiment": topology_path.display().to_string(),
        "runs": opts.runs,
        "episodes": opts.episodes,
        "test_episodes": opts.test_episodes,
        "overrides": opts.overrides,
    });
    let path = out.join("plan.json");
    if opts.resume.is_some() {
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "--resume {}: no plan.json (not an experiment folder?)",
                out.display()
            )
        })?;
        let stored: Value =
            serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
        for key in ["experiment", "episodes", "test_episodes", "overrides"] {
            if stored[key] != plan[key] {
                bail!(
                    "--resume {}: {key} is {} here, the experiment was started with {}",
                    out.display(),
                    plan[key],
                    stored[key]
                );
            }
        }
        let planned = stored["runs"].as_u64().unwrap_or(0);
        let asked = u64::from(opts.runs);
        if asked < planned {
            bail!(
                "--resume {}: --runs {asked}, the experiment was started with {planned}: a \
                 resumed experiment may add runs, not drop them (expected --runs {planned} or more)",
                out.display()
            );
        }
        if asked == planned {
            return Ok(());
        }
        eprintln!("[experiment] {}: runs {planned} → {asked}", out.display());
    }
    std::fs::write(&path, serde_json::to_string_pretty(&plan)?)
        .with_context(|| format!("writing {}", path.display()))
}

impl Plan<'_> {
    /// Every run, `--parallel` at a time: worker `w` trains the next run not yet taken with all
    /// of its processes on CPU `w`, until none is left. Results come back in run order; the
    /// first failure is returned once the runs in flight have ended.
    fn train_and_test_in_parallel(&self) -> Result<Vec<RunResult>> {
        let next = std::sync::atomic::AtomicU32::new(0);
        let done: std::sync::Mutex<Vec<(u32, Result<RunResult>)>> = Default::default();
        std::thread::scope(|scope| {
            for cpu in 0..self.opts.parallel {
                let (next, done) = (&next, &done);
                scope.spawn(move || loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if i >= self.opts.runs {
                        break;
                    }
                    let result = self.train_and_test(i, Some(cpu));
                    let failed = result.is_err();
                    done.lock().expect("results lock").push((i, result));
                    if failed {
                        // no new run after a failure; the others in flight finish
                        next.store(self.opts.runs, std::sync::atomic::Ordering::SeqCst);
                    }
                });
            }
        });
        let mut done = done.into_inner().expect("results lock");
        done.sort_by_key(|(i, _)| *i);
        done.into_iter().map(|(_, r)| r).collect()
    }

    /// Run `i`: trained with the shipped launcher (on `cpu` when given, else placed as its
    /// topology says), its last policy tested.
    fn train_and_test(&self, i: u32, cpu: Option<usize>) -> Result<RunResult> {
        let (opts, topology, name) = (self.opts, self.topology, self.name);
        let topology_path = self.topology_path.to_path_buf();
        let episode_steps = self.episode_steps;
        let seed = topology.run.seed + u64::from(i);
        let mut overrides = opts.overrides.clone();
        overrides.push(format!("run.seed={seed}"));
        if let Some(e) = opts.episodes {
            // an episode budget is exact for envs that never terminate early (HalfCheetah)
            overrides.push(format!("run.env_steps={}", e * episode_steps));
            overrides.push("run.max_train_seconds=0".into());
        }
        let placement = cpu.map(placement_on).unwrap_or_default();
        overrides.extend(placement.iter().cloned());
        eprintln!(
            "[experiment] {name}: run {}/{} (seed {seed}){}",
            i + 1,
            opts.runs,
            cpu.map_or_else(String::new, |c| format!(" on CPU {c}"))
        );
        let started = Instant::now();
        let run_id = format!("{}-run{}", self.run_prefix, i + 1);
        let run_dir = opts.runs_dir.join(&run_id);
        let earlier: Option<Value> = std::fs::read_to_string(run_dir.join("summary.json"))
            .ok()
            .and_then(|text| serde_json::from_str(&text).ok());
        let mut ran_now = true;
        let outcome = match earlier {
            // Done in an earlier session of this experiment: kept as it is.
            Some(summary) if summary["budget_reached"] == true => {
                eprintln!("[experiment] {run_id}: reached its budget earlier; kept");
                ran_now = false;
                launch::RunOutcome { run_dir, summary }
            }
            _ => launch::launch(LaunchOptions {
                topology_path: topology_path.clone(),
                // a resumed run keeps the overrides it stored, placed anew when in parallel
                overrides: if run_dir.join("topology.toml").exists() {
                    placement
                } else {
                    overrides
                },
                runs_dir: opts.runs_dir.clone(),
                run_id: Some(run_id.clone()),
                bin_dir: opts.bin_dir.clone(),
                actor_extra_args: Vec::new(),
                // one live line per terminal: runs side by side print only their start and end
                show_progress: opts.show_progress && cpu.is_none(),
                plots: false,
                resume: run_dir
                    .join("topology.toml")
                    .exists()
                    .then(|| run_dir.clone()),
                host: None,
            })?,
        };
        let summary = &outcome.summary;
        if let Some(reason) = summary["stop_reason"].as_str() {
            if reason.starts_with("failed") {
                bail!("run {} {reason}", outcome.run_dir.display());
            }
            // Ctrl-C stops the whole experiment, not just the run in progress
            if reason.contains("interrupted") {
                bail!(
                    "interrupted during run {} of {} ({}); no table written — go on with \
                     the same command and --resume {}",
                    i + 1,
                    opts.runs,
                    outcome.run_dir.display(),
                    self.out.display()
                );
            }
        }
        // The report's test: the final policy, deterministic, on seeds no run trained on. Every
        // run and the baseline share one test set, so their differences are not seed luck.
        let last = outcome.run_dir.join("checkpoints").join("last");
        let mut policy = load_checkpoint(&last)?;
        let seeds = test_seeds(topology, opts.test_episodes);
        let make_env = || shmrl_envs::make(&topology.env.id, &topology.env.params);
        let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
        let test = stats.to_json();
        let (train_seconds, total_seconds) =
            run_seconds(summary, ran_now, started.elapsed().as_secs_f64());
        eprintln!(
            "[experiment] {name}: run {}/{} done: {train_seconds:.0} s of training, test mean \
             return {:.2} over {} episodes",
            i + 1,
            opts.runs,
            num(&test, "mean_return"),
            seeds.len()
        );
        Ok(RunResult {
            seed,
            run_dir: outcome.run_dir.clone(),
            train_seconds,
            total_seconds,
            episodes: training_returns(&outcome.run_dir.join("metrics.csv"))?,
            test,
            best_eval: summary["eval"].clone(),
        })
    }

    /// The baseline policy on the same test seeds, if one was asked for.
    fn baseline(&self) -> Result<Value> {
        let (opts, topology) = (self.opts, self.topology);
        Ok(match &opts.baseline {
            None => Value::Null,
            Some(spec) => {
                let seed = topology.run.seed;
                let seeds = test_seeds(topology, opts.test_episodes);
                let make_env = || shmrl_envs::make(&topology.env.id, &topology.env.params);
                let env = make_env()?;
                let mut policy = crate::envtools::make_policy(spec, env.as_ref(), seed)?;
                let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
                let mut v = stats.to_json();
                v["policy"] = json!(spec);
                v
            }
        })
    }

    fn report(&self, results: &[RunResult], baseline: &Value) -> Value {
        let (opts, topology, name) = (self.opts, self.topology, self.name);
        let topology_path = self.topology_path;
        let mean_of = |key: &str| {
            mean_std(
                &results
                    .iter()
                    .map(|r| num(&r.test, key))
                    .collect::<Vec<_>>(),
            )
            .0
        };

        let end: Vec<f64> = results
            .iter()
            .map(|r| num(&r.test, "mean_return"))
            .collect();
        let best: Vec<f64> = results
            .iter()
            .map(|r| num(&r.best_eval, "mean_return"))
            .collect();
        let train: Vec<f64> = results.iter().map(|r| r.train_seconds).collect();
        let total: Vec<f64> = results.iter().map(|r| r.total_seconds).collect();
        let (end_mean, end_std) = mean_std(&end);
        let (best_mean, _) = mean_std(&best);
        let (train_mean, _) = mean_std(&train);
        let (total_mean, _) = mean_std(&total);
        json!({
            "experiment": name,
            "topology": topology_path.display().to_string(),
            "env": topology.env.id,
            "algorithm": topology.algorithm.name(),
            "runs": opts.runs,
            "training_episodes": opts.episodes,
            "test_episodes": opts.test_episodes,
            "end_performance_mean": end_mean,
            "end_performance_std": end_std,
            "best_checkpoint_return_mean": best_mean,
            "end_success_rate_mean": mean_of("success_rate"),
            "end_crash_rate_mean": mean_of("crash_rate"),
            "end_rates": RATES.iter().map(|k| {
                let (mean, se) = mean_with_se(results, k);
                (k.to_string(), json!({"mean": mean, "se": se}))
            }).collect::<serde_json::Map<_, _>>(),
            "baseline": baseline,
            "against_baseline": if baseline.is_null() { Value::Null } else { baseline_comparisons(results, baseline) },
            "training_seconds_mean": train_mean,
            "total_seconds_mean": total_mean,
            "per_run": results.iter().map(|r| json!({
                "seed": r.seed,
                "run_dir": r.run_dir.display().to_string(),
                "training_episodes": r.episodes.len(),
                "training_seconds": r.train_seconds,
                "total_seconds": r.total_seconds,
                "test": r.test,
                "best_checkpoint_eval": r.best_eval,
            })).collect::<Vec<_>>(),
        })
    }

    fn markdown(&self, results: &[RunResult], baseline: &Value, report: &Value) -> String {
        let (opts, name) = (self.opts, self.name);
        let (end_mean, end_std) = (
            num(report, "end_performance_mean"),
            num(report, "end_performance_std"),
        );
        let best_mean = num(report, "best_checkpoint_return_mean");
        let (train_mean, total_mean) = (
            num(report, "training_seconds_mean"),
            num(report, "total_seconds_mean"),
        );
        let mut md = String::new();
        let _ = writeln!(
            md,
            "# {name}: {} run(s) × {} training episodes, {} test episodes each\n",
            opts.runs,
            opts.episodes
                .map_or_else(|| "(topology budget)".to_string(), |e| e.to_string()),
            opts.test_episodes
        );
        // HalfCheetah has no goal: its rates are always 0, so its table shows returns only.
        let rates = shmrl_envs::defines_success(&self.topology.env.id);
        let rate = |v: &Value, key: &str| {
            format!("{:.3} ± {:.3}", num(v, key), num(v, &format!("{key}_se")))
        };
        let rate_cells = |v: &Value| -> String {
            if rates {
                let mut cells: Vec<String> = RATES.iter().map(|k| rate(v, k)).collect();
                cells.push(format!("{:.3}", num(v, "timeout_rate")));
                format!(" {} |", cells.join(" | "))
            } else {
                String::new()
            }
        };
        let (rate_header, rate_rule) = if rates {
            (
                " test success | success without crash | crash | ended at the time limit |",
                "---|---|---|---|",
            )
        } else {
            ("", "")
        };
        let _ = writeln!(
            md,
            "| run | seed | average end performance (test return ± se) |{rate_header} best-checkpoint return | training time (s) | total time (s) |"
        );
        let _ = writeln!(md, "|---|---|---|{rate_rule}---|---|---|");
        for (i, r) in results.iter().enumerate() {
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} ± {:.2} |{} {:.2} | {:.0} | {:.0} |",
                i + 1,
                r.seed,
                num(&r.test, "mean_return"),
                num(&r.test, "mean_return_se"),
                rate_cells(&r.test),
                num(&r.best_eval, "mean_return"),
                r.train_seconds,
                r.total_seconds
            );
        }
        // the runs' mean in the shape of one test, so the same cells format it
        let mut mean_test = serde_json::Map::new();
        for k in RATES {
            let (m, se) = mean_with_se(results, k);
            mean_test.insert(k.into(), json!(m));
            mean_test.insert(format!("{k}_se"), json!(se));
        }
        let timeouts: Vec<f64> = results
            .iter()
            .map(|r| num(&r.test, "timeout_rate"))
            .collect();
        mean_test.insert("timeout_rate".into(), json!(mean_std(&timeouts).0));
        let mean_rates = rate_cells(&Value::Object(mean_test));
        let spread = if results.len() > 1 {
            format!("± {end_std:.2} std over runs")
        } else {
            "one run: no spread over runs".into()
        };
        let _ = writeln!(
            md,
            "| **mean** | | **{end_mean:.2}** ({spread}) |{mean_rates} {best_mean:.2} | {train_mean:.0} | {total_mean:.0} |",
        );
        if !baseline.is_null() {
            let _ = writeln!(
                md,
                "| baseline `{}` | same test seeds | {:.2} ± {:.2} |{} | | |",
                baseline["policy"].as_str().unwrap_or("?"),
                num(baseline, "mean_return"),
                num(baseline, "mean_return_se"),
                rate_cells(baseline),
            );
            let _ = writeln!(
                md,
                "\nAgainst the baseline (runs' mean − baseline, ± se of the test episodes: these \
                 policies; and ± se over runs, given when there are 2 runs or more: the training \
                 procedure):\n"
            );
            let verdict = |c: &Value| match c["beyond_2se"] == true {
                true => "beyond 2 se",
                false => "within 2 se",
            };
            for (key, c) in report["against_baseline"].as_object().into_iter().flatten() {
                let over_runs = match &c["over_runs"] {
                    Value::Null => "; over runs: one run, no spread".to_string(),
                    r => format!(
                        "; over runs ± {:.3} — {}",
                        num(r, "difference_se"),
                        verdict(r)
                    ),
                };
                let _ = writeln!(
                    md,
                    "- {key}: {:+.3} ± {:.3} — {}{over_runs}",
                    num(c, "difference"),
                    num(c, "difference_se"),
                    verdict(c)
                );
            }
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The spread over runs is the sample standard deviation, the one `shmrl compare` prints.
    #[test]
    fn std_over_runs_divides_by_runs_minus_one() {
        let (mean, std) = mean_std(&[7206.5, 8750.1]);
        assert!((mean - 7978.3).abs() < 1e-9, "mean {mean}");
        // the population's would be 771.8
        assert!((std - 1091.490027).abs() < 1e-5, "std {std}");
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
        assert!(mean_std(&[]).0.is_nan());
    }

    /// One run of 500 episodes and 100 test episodes, one after another: the report's run.
    fn one_run_of(experiment: &str) -> ExperimentOptions {
        ExperimentOptions {
            experiment: experiment.into(),
            runs: 1,
            episodes: Some(500),
            test_episodes: 100,
            baseline: None,
            overrides: vec![],
            runs_dir: "runs".into(),
            out_dir: "experiments".into(),
            bin_dir: "target/release".into(),
            show_progress: false,
            resume: None,
            parallel: 1,
        }
    }

    fn table_of(experiment: &str) -> String {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/experiments")
            .join(format!("{experiment}.toml"));
        let topology = Topology::load(&path, &[]).unwrap();
        let opts = one_run_of(experiment);
        let plan = Plan {
            opts: &opts,
            topology_path: &path,
            topology: &topology,
            name: experiment,
            episode_steps: 1000,
            run_prefix: "x".into(),
            out: Path::new("experiments/x"),
        };
        let test = serde_json::json!({
            "mean_return": 8032.07, "mean_return_se": 13.82,
            "success_rate": 0.8, "success_rate_se": 0.03,
            "success_without_crash_rate": 0.77, "success_without_crash_rate_se": 0.03,
            "crash_rate": 0.085, "crash_rate_se": 0.02, "timeout_rate": 0.145,
        });
        let results = [RunResult {
            seed: 1,
            run_dir: "runs/x-run1".into(),
            train_seconds: 5000.0,
            total_seconds: 5010.0,
            episodes: vec![],
            test: test.clone(),
            best_eval: test,
        }];
        let report = plan.report(&results, &Value::Null);
        plan.markdown(&results, &Value::Null, &report)
    }

    #[test]
    fn the_table_shows_rates_only_for_envs_with_a_goal() {
        let cheetah = table_of("halfcheetah-ddpg-sigma0.1");
        assert!(!cheetah.contains("success"), "{cheetah}");
        assert!(
            cheetah.contains("| 1 | 1 | 8032.07 ± 13.82 | 8032.07 | 5000 | 5010 |"),
            "{cheetah}"
        );
        let crossing = table_of("intersection-best");
        assert!(
            crossing.contains("| 1 | 1 | 8032.07 ± 13.82 | 0.800 ± 0.030 | 0.770 ± 0.030 | 0.085 ± 0.020 | 0.145 | 8032.07 | 5000 | 5010 |"),
            "{crossing}"
        );
        // every row has as many cells as the header
        for table in [cheetah, crossing] {
            let cells: Vec<usize> = table
                .lines()
                .filter(|l| l.starts_with('|'))
                .map(|l| l.matches('|').count())
                .collect();
            assert!(cells.windows(2).all(|w| w[0] == w[1]), "{table}");
        }
    }

    #[test]
    fn a_resumed_experiment_may_add_runs_but_not_drop_them_or_change_its_spec() {
        let dir = std::env::temp_dir().join(format!("shmrl-plan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let topology = Path::new("deploy/experiments/halfcheetah-ddpg-sigma0.1.toml");
        let mut opts = one_run_of("halfcheetah-ddpg-sigma0.1");
        check_plan(&dir, &opts, topology).unwrap();
        opts.resume = Some(dir.clone());
        check_plan(&dir, &opts, topology).unwrap();
        opts.runs = 3;
        check_plan(&dir, &opts, topology).unwrap();
        let plan: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("plan.json")).unwrap()).unwrap();
        assert_eq!(plan["runs"], 3);
        assert_eq!(plan["episodes"], 500);
        opts.runs = 2;
        let err = check_plan(&dir, &opts, topology).unwrap_err().to_string();
        assert!(
            err.contains("--runs 2, the experiment was started with 3")
                && err.contains("expected --runs 3 or more"),
            "{err}"
        );
        opts.runs = 3;
        opts.episodes = Some(20);
        let err = check_plan(&dir, &opts, topology).unwrap_err().to_string();
        assert!(
            err.contains("episodes is 20 here, the experiment was started with 500"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn parallel_runs_need_a_cpu_each_and_are_placed_on_it_whole() {
        check_parallel(1, 1).unwrap();
        check_parallel(2, 2).unwrap();
        assert_eq!(
            check_parallel(0, 2).unwrap_err().to_string(),
            "--parallel 0: expected at least 1 (runs trained at once)"
        );
        assert_eq!(
            check_parallel(3, 2).unwrap_err().to_string(),
            "--parallel 3: this machine has 2 CPU(s); expected at most 2 (each run's \
             processes share one CPU of their own)"
        );
        let (topology, _) = launch::load_topology(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../deploy/experiments/intersection-best.toml"),
            &placement_on(1),
        )
        .unwrap();
        assert_eq!(topology.actors.cpus, vec![1]);
        assert_eq!(topology.replay.cpu, Some(1));
        assert_eq!(topology.learner.cpu, Some(1));
        assert_eq!(topology.learner.threads, 1);
        let (td3, _) = launch::load_topology(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../deploy/experiments/halfcheetah-td3-cleanrl.toml"),
            &placement_on(0),
        )
        .unwrap();
        assert!(!td3.learner.parallel_critics);
        assert_eq!((td3.actors.nice, td3.replay.nice), (0, 0));
        assert_eq!(td3.learner.cpu, Some(0));
    }

    #[test]
    fn a_resumed_run_counts_every_session_in_its_training_and_total_time() {
        let resumed = serde_json::json!({
            "train_seconds": 4895.0,
            "wall_seconds": 4903.0,
            "sessions": [{"wall_seconds": 7006.0}, {"wall_seconds": 4903.0}],
        });
        assert_eq!(run_seconds(&resumed, true, 4907.0), (11909.0, 11913.0));
        // Kept from an earlier experiment session: only its test episodes are new.
        assert_eq!(run_seconds(&resumed, false, 4.0), (11909.0, 11913.0));
        let once = serde_json::json!({"train_seconds": 270.0, "wall_seconds": 276.0});
        assert_eq!(run_seconds(&once, true, 280.0), (270.0, 280.0));
        assert_eq!(run_seconds(&once, false, 4.0), (270.0, 280.0));
    }

    #[test]
    fn against_a_baseline_the_spread_over_runs_counts_from_two_runs() {
        // clipped double Q σ0 0.8, seeds 1 and 2, against DDPG σ0 0.8 seed 1's final policy on
        // the same test seeds (docs/results/halfcheetah-clipped-sigma0.8/report-scale/)
        let run = |seed, ret: f64, se: f64| RunResult {
            seed,
            run_dir: format!("runs/x-run{seed}").into(),
            train_seconds: 7453.0,
            total_seconds: 7460.0,
            episodes: vec![],
            test: serde_json::json!({"mean_return": ret, "mean_return_se": se}),
            best_eval: Value::Null,
        };
        let baseline = serde_json::json!({"mean_return": 8706.7, "mean_return_se": 27.1});
        let two = [run(1, 7957.0, 124.0), run(2, 2179.0, 3.0)];
        let c = &baseline_comparisons(&two, &baseline)["mean_return"];
        let mean = (7957.0 + 2179.0) / 2.0;
        assert!((num(c, "difference") - (mean - 8706.7)).abs() < 1e-9);
        // the test episodes alone: √(124² + 3²)/2 with the baseline's 27.1 → ± 67.9, "beyond"
        let episodes_se = (124f64.powi(2) + 9.0).sqrt() / 2.0;
        assert!((num(c, "difference_se") - episodes_se.hypot(27.1)).abs() < 1e-9);
        assert_eq!(c["beyond_2se"], true);
        // over runs: s/√2 = |7957 − 2179|/2 = 2889 → within 2 se
        let r = &c["over_runs"];
        assert!((num(r, "difference_se") - 2889f64.hypot(27.1)).abs() < 1e-9);
        assert_eq!(r["beyond_2se"], false);
        let one = baseline_comparisons(&two[..1], &baseline);
        assert_eq!(one["mean_return"]["over_runs"], Value::Null);
    }
}
