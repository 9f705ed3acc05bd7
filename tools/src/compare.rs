//! `shmrl compare A… --against B…`: two training procedures against each other over their
//! runs, from the experiment folders `shmrl experiment` left.
//!
//! An experiment's own table holds each run's test mean with the error of its test episodes:
//! the error of *those* policies. Whether one procedure trains better than another is a question
//! about the spread between runs, which for few runs dwarfs the episodes' (HalfCheetah: runs
//! of one configuration 2 000 and 8 000 apart, each measured ± 10–100). So each side here is
//! the set of its runs' end values, pooled over one or more folders of the same experiment (a
//! procedure's seeds are often trained in several sittings), and the difference of the sides'
//! means is judged with Welch's unequal-variance test: se = √(s_A²/K_A + s_B²/K_B), t = d/se,
//! and the two-sided p of Student's t at the Welch–Satterthwaite degrees of freedom. With one
//! run on a side the spread is unknown and no verdict is given.

use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

/// What each run's test reports that can be compared: the return and, where the env has them,
/// the rates.
const KEYS: [&str; 4] = [
    "mean_return",
    "success_rate",
    "success_without_crash_rate",
    "crash_rate",
];

/// One run's end values (its final policy's test).
#[derive(Debug, Clone, Serialize)]
pub struct RunEnd {
    pub seed: u64,
    pub folder: PathBuf,
    pub values: BTreeMap<String, f64>,
}

/// One training procedure: an experiment's runs, from one or more of its folders.
#[derive(Debug, Clone, Serialize)]
pub struct Side {
    pub experiment: String,
    pub env: String,
    pub training_episodes: Option<u64>,
    pub folders: Vec<PathBuf>,
    pub runs: Vec<RunEnd>,
}

/// One key's summary over a side's runs: the mean, the sample standard deviation (K − 1) and
/// the standard error of the mean s/√K (absent with one run).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct OverRuns {
    pub runs: usize,
    pub mean: f64,
    pub std: Option<f64>,
    pub se: Option<f64>,
}

/// A − B for one key, Welch's test over runs.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Difference {
    pub difference: f64,
    /// Absent where a side has a single run (its spread is unknown).
    pub se: Option<f64>,
    pub t: Option<f64>,
    pub degrees_of_freedom: Option<f64>,
    /// Two-sided p under Student's t with the Welch–Satterthwaite degrees of freedom.
    pub p_two_sided: Option<f64>,
    pub beyond_2se: Option<bool>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub a: Side,
    pub b: Side,
    /// The keys compared: the return, and the rates where a run on either side has one.
    pub keys: Vec<String>,
    pub a_over_runs: BTreeMap<String, OverRuns>,
    pub b_over_runs: BTreeMap<String, OverRuns>,
    pub difference: BTreeMap<String, Difference>,
}

/// Reads one side from its experiment folders; every folder must be of one experiment, with
/// the same training budget, and no seed may appear twice.
pub fn read_side(folders: &[PathBuf]) -> Result<Side> {
    let mut side: Option<Side> = None;
    for folder in folders {
        let path = folder.join("results.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{}: expected an experiment folder (experiments/<name>-<time>/ with results.json)",
                folder.display()
            )
        })?;
        let results: Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        let text_field = |key: &str| -> Result<String> {
            results[key].as_str().map(String::from).with_context(|| {
                format!(
                    "{}: field `{key}` is {}; expected a string",
                    path.display(),
                    results[key]
                )
            })
        };
        let experiment = text_field("experiment")?;
        let env = text_field("env")?;
        let training_episodes = results["training_episodes"].as_u64();
        let per_run = results["per_run"].as_array().with_context(|| {
            format!(
                "{}: field `per_run` is {}; expected the runs' array",
                path.display(),
                results["per_run"]
            )
        })?;
        let side = side.get_or_insert_with(|| Side {
            experiment: experiment.clone(),
            env: env.clone(),
            training_episodes,
            folders: Vec::new(),
            runs: Vec::new(),
        });
        let first = side
            .folders
            .first()
            .map_or(String::new(), |f| f.display().to_string());
        if experiment != side.experiment {
            bail!(
                "{}: experiment {experiment:?}, but {first} is {:?}; expected one experiment per side",
                folder.display(),
                side.experiment
            );
        }
        if training_episodes != side.training_episodes {
            bail!(
                "{}: training_episodes {training_episodes:?}, but {first} has {:?}; expected one budget per side",
                folder.display(),
                side.training_episodes
            );
        }
        side.folders.push(folder.clone());
        for (i, run) in per_run.iter().enumerate() {
            let seed = run["seed"].as_u64().with_context(|| {
                format!(
                    "{}: per_run[{i}].seed is {}; expected the run's seed",
                    path.display(),
                    run["seed"]
                )
            })?;
            if let Some(twice) = side.runs.iter().find(|r| r.seed == seed) {
                bail!(
                    "{}: seed {seed} is also in {}; a run may be counted once",
                    folder.display(),
                    twice.folder.display()
                );
            }
            let mut values = BTreeMap::new();
            for key in KEYS {
                if let Some(v) = run["test"][key].as_f64() {
                    values.insert(key.to_string(), v);
                }
            }
            if !values.contains_key("mean_return") {
                bail!(
                    "{}: per_run[{i}].test.mean_return is {}; expected the test's mean return",
                    path.display(),
                    run["test"]["mean_return"]
                );
            }
            side.runs.push(RunEnd {
                seed,
                folder: folder.clone(),
                values,
            });
        }
    }
    let mut side = side.context("no experiment folder given")?;
    if side.runs.is_empty() {
        bail!(
            "{}: no runs in per_run; expected at least one finished run",
            side.folders[0].display()
        );
    }
    side.runs.sort_by_key(|r| r.seed);
    Ok(side)
}

/// The mean, sample standard deviation and standard error of `xs`.
pub fn over_runs(xs: &[f64]) -> OverRuns {
    let k = xs.len();
    let mean = xs.iter().sum::<f64>() / k as f64;
    let (std, se) = if k >= 2 {
        let s = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt();
        (Some(s), Some(s / (k as f64).sqrt()))
    } else {
        (None, None)
    };
    OverRuns {
        runs: k,
        mean,
        std,
        se,
    }
}

/// Welch's test of A − B from the two sides' summaries.
pub fn welch(a: &OverRuns, b: &OverRuns) -> Difference {
    let difference = a.mean - b.mean;
    let (Some(se_a), Some(se_b)) = (a.se, b.se) else {
        return Difference {
            difference,
            se: None,
            t: None,
            degrees_of_freedom: None,
            p_two_sided: None,
            beyond_2se: None,
        };
    };
    // the difference, its se and the 2-se verdict as every other comparison in the project
    let shared = shmrl_policy::eval::compare(a.mean, se_a, b.mean, se_b);
    let se = shared.difference_se;
    let (va, vb) = (se_a.powi(2), se_b.powi(2));
    let df_denominator = va.powi(2) / (a.runs - 1) as f64 + vb.powi(2) / (b.runs - 1) as f64;
    if se == 0.0 || df_denominator == 0.0 {
        // both sides without spread: equal means are no difference, unequal ones certain
        return Difference {
            difference,
            se: Some(0.0),
            t: None,
            degrees_of_freedom: None,
            p_two_sided: Some(if difference == 0.0 { 1.0 } else { 0.0 }),
            beyond_2se: Some(shared.beyond_2se),
        };
    }
    let t = difference / se;
    let df = (va + vb).powi(2) / df_denominator;
    Difference {
        difference,
        se: Some(se),
        t: Some(t),
        degrees_of_freedom: Some(df),
        p_two_sided: Some(student_t_two_sided_p(t, df)),
        beyond_2se: Some(shared.beyond_2se),
    }
}

/// P(|T| ≥ |t|) for Student's t with `df` degrees of freedom (any real df > 0):
/// I_{df/(df+t²)}(df/2, 1/2), the regularized incomplete beta function.
pub fn student_t_two_sided_p(t: f64, df: f64) -> f64 {
    regularized_incomplete_beta(df / (df + t * t), df / 2.0, 0.5)
}

/// I_x(a, b) by its continued fraction (modified Lentz), using the symmetry
/// I_x(a, b) = 1 − I_{1−x}(b, a) where the fraction converges slowly.
fn regularized_incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let log_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        log_front.exp() * beta_fraction(x, a, b) / a
    } else {
        1.0 - log_front.exp() * beta_fraction(1.0 - x, b, a) / b
    }
}

fn beta_fraction(x: f64, a: f64, b: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let clamp = |v: f64| if v.abs() < TINY { TINY } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / clamp(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..=300 {
        let m = m as f64;
        // the even step, then the odd one, of the fraction's terms
        let even = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
        d = 1.0 / clamp(1.0 + even * d);
        c = clamp(1.0 + even / c);
        h *= d * c;
        let odd = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
        d = 1.0 / clamp(1.0 + odd * d);
        c = clamp(1.0 + odd / c);
        let step = d * c;
        h *= step;
        if (step - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, nine coefficients: ≈ 15 digits).
fn ln_gamma(x: f64) -> f64 {
    const COEFFICIENTS: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // reflection: Γ(x)Γ(1 − x) = π / sin(πx)
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = COEFFICIENTS[0];
    for (i, c) in COEFFICIENTS.iter().enumerate().skip(1) {
        sum += c / (x + i as f64);
    }
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// Both sides read and compared on every key the runs report.
pub fn compare(a_folders: &[PathBuf], b_folders: &[PathBuf]) -> Result<Report> {
    let a = read_side(a_folders)?;
    let b = read_side(b_folders)?;
    if a.env != b.env {
        bail!(
            "env: {} trains {:?}, {} trains {:?}; expected one env on both sides",
            a.experiment,
            a.env,
            b.experiment,
            b.env
        );
    }
    let runs = || a.runs.iter().chain(&b.runs);
    // a rate every run reports as 0 (an env without arrivals or crashes) says nothing
    let keys: Vec<String> = KEYS
        .iter()
        .filter(|&&k| {
            k == "mean_return" || runs().any(|r| r.values.get(k).is_some_and(|&v| v != 0.0))
        })
        .map(|k| k.to_string())
        .collect();
    let summarise = |side: &Side, key: &str| -> Result<OverRuns> {
        let xs = side
            .runs
            .iter()
            .map(|r| {
                r.values.get(key).copied().with_context(|| {
                    format!(
                        "{}: seed {}'s test has no `{key}`; expected it on every run of both sides",
                        r.folder.display(),
                        r.seed
                    )
                })
            })
            .collect::<Result<Vec<f64>>>()?;
        Ok(over_runs(&xs))
    };
    let (mut a_over_runs, mut b_over_runs, mut difference) =
        (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
    for key in &keys {
        let (sa, sb) = (summarise(&a, key)?, summarise(&b, key)?);
        difference.insert(key.clone(), welch(&sa, &sb));
        a_over_runs.insert(key.clone(), sa);
        b_over_runs.insert(key.clone(), sb);
    }
    Ok(Report {
        a,
        b,
        keys,
        a_over_runs,
        b_over_runs,
        difference,
    })
}

fn or_dash(v: Option<f64>, digits: usize) -> String {
    v.map_or("—".into(), |v| format!("{v:.digits$}"))
}

/// Digits for a key: returns are hundreds to thousands, rates fractions.
fn digits(key: &str) -> usize {
    if key == "mean_return" {
        2
    } else {
        3
    }
}

fn folders(side: &Side) -> String {
    side.folders
        .iter()
        .map(|f| format!("`{}`", f.display()))
        .collect::<Vec<_>>()
        .join(", ")
}

impl Report {
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let (a, b) = (&self.a, &self.b);
        let _ = writeln!(
            md,
            "# {} ({} runs) against {} ({} runs), {}\n",
            a.experiment,
            a.runs.len(),
            b.experiment,
            b.runs.len(),
            a.env
        );
        let _ = writeln!(
            md,
            "Each run's value is its final policy's mean over its test episodes; ± se is over the \
             runs (s/√K, s with K − 1), so it holds the spread between training runs as well as \
             each test's own noise. The difference is Welch's test.\n"
        );
        let _ = writeln!(md, "- A: {}", folders(a));
        let _ = writeln!(md, "- B: {}\n", folders(b));
        for key in &self.keys {
            let d = digits(key);
            let _ = writeln!(md, "## {key}\n");
            let _ = writeln!(
                md,
                "| side | runs (seeds) | per run | mean ± se over runs | std over runs |"
            );
            let _ = writeln!(md, "|---|---|---|---|---|");
            for (side, s) in [(a, &self.a_over_runs[key]), (b, &self.b_over_runs[key])] {
                let seeds: Vec<String> = side.runs.iter().map(|r| r.seed.to_string()).collect();
                let values: Vec<String> = side
                    .runs
                    .iter()
                    .map(|r| format!("{:.d$}", r.values[key.as_str()]))
                    .collect();
                let _ = writeln!(
                    md,
                    "| {} | {} ({}) | {} | {:.d$} ± {} | {} |",
                    side.experiment,
                    s.runs,
                    seeds.join(", "),
                    values.join(", "),
                    s.mean,
                    or_dash(s.se, d),
                    or_dash(s.std, d)
                );
            }
            let diff = &self.difference[key];
            let verdict = match diff.beyond_2se {
                Some(true) => "beyond 2 se".to_string(),
                Some(false) => "within 2 se".to_string(),
                None => "no verdict: a side has one run, so its spread over runs is unknown".into(),
            };
            let _ = writeln!(
                md,
                "\nA − B: **{:+.d$} ± {}** (t {}, {} degrees of freedom, two-sided p {}): {verdict}\n",
                diff.difference,
                or_dash(diff.se, d),
                or_dash(diff.t, 2),
                or_dash(diff.degrees_of_freedom, 1),
                or_dash(diff.p_two_sided, 3),
            );
        }
        md
    }
}

pub fn run(a_folders: &[PathBuf], b_folders: &[PathBuf], json: bool) -> Result<String> {
    let report = compare(a_folders, b_folders)?;
    Ok(if json {
        serde_json::to_string_pretty(&report)?
    } else {
        report.markdown()
    })
}

/// For tests: an experiment folder holding a results.json with these runs' test returns.
#[cfg(test)]
fn write_folder(
    dir: &std::path::Path,
    experiment: &str,
    env: &str,
    runs: &[(u64, f64)],
) -> PathBuf {
    let per_run: Vec<Value> = runs
        .iter()
        .map(|&(seed, ret)| {
            serde_json::json!({
                "seed": seed,
                "test": {"mean_return": ret, "mean_return_se": 1.0, "success_rate": 0.0,
                         "success_without_crash_rate": 0.0, "crash_rate": 0.0}
            })
        })
        .collect();
    std::fs::create_dir_all(dir).unwrap();
    let results = serde_json::json!({
        "experiment": experiment, "env": env, "training_episodes": 500, "per_run": per_run
    });
    std::fs::write(dir.join("results.json"), results.to_string()).unwrap();
    dir.to_path_buf()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn student_t_p_values_against_tables() {
        // two-sided critical values of Student's t tables: p = 0.05 at t 12.706 (1 df),
        // 2.776 (4 df), 2.228 (10 df); p = 0.10 at 2.132 (4 df); p = 0.01 at 9.925 (2 df)
        for (t, df, p) in [
            (12.706, 1.0, 0.05),
            (2.776, 4.0, 0.05),
            (2.228, 10.0, 0.05),
            (2.132, 4.0, 0.10),
            (9.925, 2.0, 0.01),
        ] {
            let got = student_t_two_sided_p(t, df);
            assert!(
                (got - p).abs() < 2e-4,
                "t {t}, df {df}: p {got}, expected {p}"
            );
        }
        // many degrees of freedom: the normal's 2·(1 − Φ(1.96)) = 0.0500
        assert!((student_t_two_sided_p(1.96, 1e6) - 0.05).abs() < 1e-4);
        assert_eq!(student_t_two_sided_p(0.0, 3.0), 1.0);
        // one df is the Cauchy: P(|T| ≥ 1) = 1/2 exactly
        assert!((student_t_two_sided_p(1.0, 1.0) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn welch_by_hand() {
        // A: 1, 2, 3 → mean 2, s 1, se 1/√3; B: 4, 6 → mean 5, s √2, se 1
        let (a, b) = (over_runs(&[1.0, 2.0, 3.0]), over_runs(&[4.0, 6.0]));
        assert_eq!((a.mean, a.std), (2.0, Some(1.0)));
        assert!((a.se.unwrap() - 1.0 / 3f64.sqrt()).abs() < 1e-15);
        assert!((b.std.unwrap() - 2f64.sqrt()).abs() < 1e-15);
        let d = welch(&a, &b);
        let se = (1.0f64 / 3.0 + 1.0).sqrt();
        assert_eq!(d.difference, -3.0);
        assert!((d.se.unwrap() - se).abs() < 1e-15);
        assert!((d.t.unwrap() + 3.0 / se).abs() < 1e-12);
        // df = (1/3 + 1)² / ((1/3)²/2 + 1²/1) = (16/9) / (19/18) = 32/19
        assert!((d.degrees_of_freedom.unwrap() - 32.0 / 19.0).abs() < 1e-12);
        assert_eq!(d.beyond_2se, Some(true));
        // 3/se = 2.598 is beyond 2 se, yet at 1.7 degrees of freedom far from p < 0.05
        assert!(d.p_two_sided.unwrap() > 0.1, "{:?}", d.p_two_sided);
    }

    #[test]
    fn one_run_gives_no_verdict() {
        let d = welch(&over_runs(&[8706.7]), &over_runs(&[7957.0, 2179.0]));
        assert_eq!((d.se, d.beyond_2se, d.p_two_sided), (None, None, None));
        assert!((d.difference - (8706.7 - 5068.0)).abs() < 1e-9);
    }

    #[test]
    fn sides_pool_folders_and_refuse_what_does_not_belong() {
        let tmp = std::env::temp_dir().join(format!("shmrl-compare-{}", std::process::id()));
        let a1 = write_folder(&tmp.join("a1"), "clipped", "half-cheetah", &[(1, 8044.0)]);
        let a23 = write_folder(
            &tmp.join("a23"),
            "clipped",
            "half-cheetah",
            &[(3, 9859.0), (2, 10162.0)],
        );
        let b = write_folder(
            &tmp.join("b"),
            "ddpg",
            "half-cheetah",
            &[(1, 6958.0), (2, 6499.0)],
        );
        let report = compare(&[a1.clone(), a23.clone()], std::slice::from_ref(&b)).unwrap();
        assert_eq!(
            report.a.runs.iter().map(|r| r.seed).collect::<Vec<_>>(),
            [1, 2, 3]
        );
        // HalfCheetah's rates are all 0: only the return is compared
        assert_eq!(report.keys, ["mean_return"]);
        let a = report.a_over_runs["mean_return"];
        assert!((a.mean - (8044.0 + 10162.0 + 9859.0) / 3.0).abs() < 1e-9);
        let d = report.difference["mean_return"];
        assert!((d.difference - (a.mean - 6728.5)).abs() < 1e-9);
        assert_eq!(d.beyond_2se, Some(true));
        let md = report.markdown();
        assert!(
            md.contains("| clipped | 3 (1, 2, 3) | 8044.00, 10162.00, 9859.00 |"),
            "{md}"
        );

        let twice = compare(&[a1.clone(), a1.clone()], std::slice::from_ref(&b)).unwrap_err();
        assert!(
            format!("{twice:#}").contains("seed 1 is also in"),
            "{twice:#}"
        );
        let mixed = compare(&[a1.clone(), b.clone()], std::slice::from_ref(&b)).unwrap_err();
        assert!(
            format!("{mixed:#}").contains("experiment \"ddpg\", but"),
            "{mixed:#}"
        );
        let other_env = write_folder(&tmp.join("q"), "quad", "quadrotor", &[(1, 1.0)]);
        let envs = compare(std::slice::from_ref(&a1), &[other_env]).unwrap_err();
        assert!(
            format!("{envs:#}").contains("expected one env on both sides"),
            "{envs:#}"
        );
        let missing = compare(&[tmp.join("none")], std::slice::from_ref(&b)).unwrap_err();
        assert!(
            format!("{missing:#}").contains("expected an experiment folder"),
            "{missing:#}"
        );
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
