use anyhow::Result;
use clap::{Parser, Subcommand};
use shmrl_launcher::{launch, status};
use shmrl_tools::envtools;
use std::path::PathBuf;

/// shmrl: actor–learner reinforcement learning over shared memory.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Launch a topology: replay server, learner and actors; live progress; runs/<run-id>/.
    Run {
        /// Topology TOML.
        #[arg(default_value = "deploy/topologies/local-2core.toml")]
        topology: PathBuf,
        #[command(flatten)]
        launch: LaunchArgs,
        #[arg(long)]
        run_id: Option<String>,
        /// Extra arguments for one actor: INDEX:ARG,ARG… (fault injection).
        #[arg(long = "actor-args", hide = true)]
        actor_args: Vec<String>,
        /// Continue a stopped or crashed run (runs/<run-id>) in its own folder: checkpoints,
        /// counters, lives, the replay buffer from its snapshot; TOPOLOGY is ignored and
        /// `--set` applies on top of the run's stored topology (e.g. a larger run.env_steps).
        #[arg(long, value_name = "RUN_DIR")]
        resume: Option<PathBuf>,
        /// Lock-step rounds: one seed gives byte-identical checkpoints on the CPU
        /// (`run.deterministic = true`; slower, uniform replay only).
        #[arg(long)]
        deterministic: bool,
    },
    /// One host's part of a topology with [hosts]: the learner host (replay server, learner,
    /// bridge, its own actors, the summary) or an actor host (bridge and actors, until the
    /// learner finishes). Start every host with the same --run-id (docs/hosts.md).
    Host {
        /// Topology TOML with [hosts.<name>] sections (or --topology).
        #[arg(
            required_unless_present = "topology_flag",
            conflicts_with = "topology_flag"
        )]
        topology: Option<PathBuf>,
        #[arg(long = "topology", id = "topology_flag", value_name = "TOPOLOGY")]
        topology_flag: Option<PathBuf>,
        /// The host to run: a name under [hosts].
        #[arg(long)]
        name: String,
        /// The run's id, the same on every host.
        #[arg(long)]
        run_id: String,
        #[command(flatten)]
        launch: LaunchArgs,
    },
    /// Live counters of a running topology from its statistics channels: buffer, rates,
    /// weights, evaluations, each actor's counts and weight staleness; refreshed until Ctrl-C.
    Status {
        /// The run id (as `shmrl run` prints it) or its folder, runs/<run-id>.
        run: PathBuf,
        /// Print one sample as JSON and exit.
        #[arg(long)]
        json: bool,
        /// Seconds each sample spans (its rates are measured over it).
        #[arg(long, default_value_t = 1.0)]
        every: f64,
    },
    /// Learning curves of one or more runs in one PNG (several: their mean with a ± se band).
    Plot {
        /// Run folders (runs/<run-id>).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
        #[arg(long)]
        title: Option<String>,
    },
    /// Deterministic evaluation of a run's best checkpoint (or a checkpoint), as JSON.
    Eval {
        target: PathBuf,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long)]
        seed: Option<u64>,
    },
    /// The report's protocol: N runs of E training episodes, 100 test episodes each; a table
    /// and a mean learning curve in experiments/<name>-<time>/.
    Experiment {
        /// A name in deploy/experiments/ (without .toml) or a topology path.
        experiment: String,
        #[arg(long, default_value_t = 3)]
        runs: u32,
        /// Training episodes per run (default: the topology's own budget).
        #[arg(long)]
        episodes: Option<u64>,
        /// Deterministic test episodes of each run's final policy.
        #[arg(long, default_value_t = 100)]
        test_episodes: usize,
        /// A baseline policy (e.g. idle, random, zero) evaluated on the same test seeds.
        #[arg(long)]
        baseline: Option<String>,
        /// key=value overrides of the topology.
        #[arg(long = "set")]
        overrides: Vec<String>,
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        #[arg(long, default_value = "experiments")]
        out_dir: PathBuf,
        /// No live progress line.
        #[arg(long)]
        quiet: bool,
        /// Go on with an interrupted experiment (its folder, experiments/<name>-<time>): runs
        /// that reached their budget are kept, a stopped one is resumed, the rest start. A
        /// larger --runs than the experiment was started with adds runs (the next seeds).
        #[arg(long, value_name = "EXPERIMENT_DIR")]
        resume: Option<PathBuf>,
        /// Runs trained at once, run-parallel rather than one after the other: each gets a CPU
        /// of its own (0, 1, …) for all of its processes, with one learner thread. Worth it
        /// where the learner bounds a run and its actors are cheap (HalfCheetah).
        #[arg(long, default_value_t = 1)]
        parallel: usize,
    },
    /// Two experiments' runs against each other: each side's final-policy test means over its
    /// runs (pooled over one or more folders of one experiment), A − B by Welch's test.
    Compare {
        /// Side A: experiment folders (experiments/<name>-<time>/) of one experiment.
        #[arg(required = true)]
        a: Vec<PathBuf>,
        /// Side B: experiment folders of one experiment (repeat the flag or list them).
        #[arg(long, required = true, num_args = 1..)]
        against: Vec<PathBuf>,
        /// The report as JSON instead of markdown.
        #[arg(long)]
        json: bool,
    },
    /// The run shape (dims and action kind) a topology's env gives, as the JSON the processes
    /// read with --shape.
    Shape {
        /// Topology TOML.
        topology: PathBuf,
        #[arg(long = "set")]
        overrides: Vec<String>,
        /// Write it here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Throughput benchmarks (deploy/bench runs the suite): `shmrl bench --help`.
    Bench {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Env tools.
    Env {
        #[command(subcommand)]
        command: EnvCmd,
    },
}

/// What `shmrl run` and `shmrl host` take alike.
#[derive(clap::Args)]
struct LaunchArgs {
    /// key=value overrides (dotted paths; `seed` is `run.seed`).
    #[arg(long = "set")]
    overrides: Vec<String>,
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Folder of the process binaries (default: beside this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No live progress line.
    #[arg(long)]
    quiet: bool,
    /// Skip learning_curve.png and trajectories.png.
    #[arg(long)]
    no_plots: bool,
}

impl LaunchArgs {
    fn options(
        self,
        topology_path: PathBuf,
        run_id: Option<String>,
    ) -> Result<launch::LaunchOptions> {
        Ok(launch::LaunchOptions {
            topology_path,
            overrides: self.overrides,
            runs_dir: self.runs_dir,
            run_id,
            bin_dir: match self.bin_dir {
                Some(d) => d,
                None => default_bin_dir()?,
            },
            actor_extra_args: Vec::new(),
            show_progress: !self.quiet,
            plots: !self.no_plots,
            resume: None,
            host: None,
        })
    }
}

#[derive(Subcommand)]
enum EnvCmd {
    /// Replay actions from a given state; one JSON record per step on stdout.
    Trace {
        #[arg(long)]
        env: String,
        #[arg(long)]
        init: PathBuf,
        #[arg(long)]
        actions: PathBuf,
        /// The dtype of the actions: f64 (the default) steps the file's numbers as float64; f32
        /// rounds them to float32 first and steps with float32 arithmetic on the action, as
        /// Gymnasium does with a float32 array.
        #[arg(long, value_name = "f32|f64", default_value = "f64")]
        action_dtype: envtools::ActionDtype,
        /// Env parameters, key=value.
        #[arg(long = "set")]
        params: Vec<String>,
    },
    /// Baseline policies (random, zero, constant:a,b, an action name such as idle, a
    /// checkpoint, or ensemble:A,B,… — Q-network checkpoints acting on their mean Q-values):
    /// JSON statistics. A checkpoint plays on the env settings it was trained with (its JSON's
    /// topology.env), the --set assignments over them.
    Rollout {
        #[arg(long)]
        env: String,
        #[arg(long, default_value = "random")]
        policy: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long = "set")]
        params: Vec<String>,
    },
    /// Intersection with perfect foresight: for each of the experiment test seeds of run seed
    /// SEED, whether any action sequence arrives without a crash (a bound on every policy).
    Oracle {
        #[arg(long, default_value_t = 200)]
        episodes: usize,
        /// The run seed whose experiment test seeds are searched (`shmrl experiment`'s).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Env steps searched per episode before it is called undecided.
        #[arg(long, default_value_t = 200_000)]
        budget: u64,
        /// Print only the totals, not every seed.
        #[arg(long)]
        totals: bool,
        /// A policy (a checkpoint, idle, …) whose greedy episode on each seed is set beside the
        /// verdict.
        #[arg(long)]
        policy: Option<String>,
        #[arg(long = "set")]
        params: Vec<String>,
    },
    /// Intersection planned at every step on the present state, without foresight: each open-loop
    /// plan scored on SAMPLES futures with fresh spawns, the best plan's first action played.
    Plan {
        #[arg(long, default_value_t = 200)]
        episodes: usize,
        /// The run seed whose experiment test seeds are played (the oracle's and `shmrl experiment`'s).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Futures simulated per decision.
        #[arg(long, default_value_t = 8)]
        samples: usize,
        /// Actions chosen freely in a plan before its last one, which is held to the end.
        #[arg(long, default_value_t = 2)]
        depth: usize,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Simulate only the vehicles the observation lists, their hidden IDM exponents at the
        /// middle of the range: planning on about what a policy sees.
        #[arg(long)]
        observed_only: bool,
        /// Print only the totals, not every seed.
        #[arg(long)]
        totals: bool,
        /// Record EPISODES planned episodes on training seeds of SEED as a demonstration file
        /// (STEM.json, STEM.rows) for `algorithm.demonstrations`, instead of testing on the
        /// experiment test seeds.
        #[arg(long, value_name = "STEM")]
        record: Option<PathBuf>,
        /// The `[env]` section of this topology or experiment file, with the --set assignments
        /// over it (a recording must match the run's `[env]` exactly).
        #[arg(long, value_name = "TOML")]
        env_from: Option<PathBuf>,
        #[arg(long = "set")]
        params: Vec<String>,
    },
    /// Draw one intersection episode: DIR/frame_NNNN.png per simulation frame and DIR/episode.gif.
    Render {
        #[arg(long, default_value = "intersection")]
        env: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// random, zero, constant:a, an action name (idle, slower, faster, …) or a checkpoint.
        #[arg(long, default_value = "idle")]
        policy: String,
        #[arg(long = "set")]
        params: Vec<String>,
    },
}

/// The process binaries live beside this one.
fn default_bin_dir() -> Result<PathBuf> {
    Ok(std::env::current_exe()?
        .parent()
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(".")))
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    match Cli::parse().command {
        Cmd::Run {
            topology,
            launch,
            run_id,
            actor_args,
            resume,
            deterministic,
        } => {
            let mut opts = launch.options(topology, run_id)?;
            if deterministic {
                opts.overrides.push("run.deterministic=true".to_string());
            }
            for a in actor_args {
                let (idx, args) = a.split_once(':').ok_or_else(|| {
                    anyhow::anyhow!("--actor-args {a:?}: expected INDEX:ARG,ARG…")
                })?;
                opts.actor_extra_args
                    .push((idx.parse()?, args.split(',').map(String::from).collect()));
            }
            opts.resume = resume;
            let outcome = launch::launch(opts)?;
            println!("{}", serde_json::to_string_pretty(&outcome.summary)?);
            eprintln!("run folder: {}", outcome.run_dir.display());
        }
        Cmd::Host {
            topology,
            topology_flag,
            name,
            run_id,
            launch,
        } => {
            let topology = topology.or(topology_flag).expect("clap requires one");
            let mut opts = launch.options(topology, Some(run_id))?;
            opts.host = Some(name);
            let outcome = launch::launch(opts)?;
            println!("{}", serde_json::to_string_pretty(&outcome.summary)?);
            eprintln!("host folder: {}", outcome.run_dir.display());
        }
        Cmd::Status { run, json, every } => {
            // A folder names its run by its last component.
            let run_id = run
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let reader = status::StatusReader::connect(&run_id)?;
            let window = std::time::Duration::from_secs_f64(every.max(0.05));
            if json {
                println!("{}", serde_json::to_string_pretty(&reader.sample(window)?)?);
            } else {
                while reader.keep_running() {
                    let table = status::table(&reader.sample(window)?);
                    // Clear the screen and redraw from the top.
                    print!("\x1b[2J\x1b[H{table}");
                    use std::io::Write;
                    std::io::stdout().flush()?;
                }
            }
        }
        Cmd::Plot { runs, out, title } => {
            end_like_a_filter_on_a_closed_pipe();
            shmrl_tools::plot::plot(&runs, &out, title.as_deref())?;
            println!("{}", out.display());
        }
        Cmd::Compare { a, against, json } => {
            end_like_a_filter_on_a_closed_pipe();
            print!("{}", shmrl_tools::compare::run(&a, &against, json)?);
        }
        Cmd::Eval {
            target,
            episodes,
            seed,
        } => {
            end_like_a_filter_on_a_closed_pipe();
            println!(
                "{}",
                serde_json::to_string_pretty(&envtools::eval(&target, episodes, seed)?)?
            );
        }
        Cmd::Experiment {
            experiment,
            runs,
            episodes,
            test_episodes,
            baseline,
            overrides,
            runs_dir,
            out_dir,
            quiet,
            resume,
            parallel,
        } => {
            shmrl_tools::experiment::run(shmrl_tools::experiment::ExperimentOptions {
                experiment,
                runs,
                episodes,
                test_episodes,
                baseline,
                overrides,
                runs_dir,
                out_dir,
                bin_dir: default_bin_dir()?,
                show_progress: !quiet,
                resume,
                parallel,
            })?;
        }
        Cmd::Shape {
            topology,
            overrides,
            out,
        } => {
            end_like_a_filter_on_a_closed_pipe();
            let (_, shape) = launch::load_topology(&topology, &overrides)?;
            match out {
                Some(path) => shape.save(&path)?,
                None => println!("{}", serde_json::to_string_pretty(&shape)?),
            }
        }
        Cmd::Bench { args } => shmrl_tools::bench::main(args)?,
        Cmd::Env { command } => env_command(command)?,
    }
    Ok(())
}

/// For the commands that only print (`env …`, `shape`, `eval`, `plot`): a reader that closes
/// the pipe early (`shmrl env rollout | head`) ends them as it ends any Unix filter, not with a
/// panic in println!. The supervising commands keep Rust's default, so a closed pipe never skips
/// their shutdown.
fn end_like_a_filter_on_a_closed_pipe() {
    // SAFETY: called before any other thread exists; SIG_DFL is a valid disposition.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
}

/// With `--totals`, the per-seed records leave the output.
fn keep_totals_only(out: &mut serde_json::Value, totals: bool) {
    if totals {
        out.as_object_mut().map(|o| o.remove("per_seed"));
    }
}

/// Names, in a command's JSON output, the checkpoint whose recorded env settings it ran on.
fn note_env_settings(out: &mut serde_json::Value, trained_with: Option<PathBuf>) {
    if let Some(stem) = trained_with {
        out["env_settings_from"] = serde_json::json!(stem.display().to_string());
    }
}

/// `shmrl env …`: the env tools.
fn env_command(command: EnvCmd) -> Result<()> {
    end_like_a_filter_on_a_closed_pipe();
    match command {
        EnvCmd::Trace {
            env,
            init,
            actions,
            action_dtype,
            params,
        } => {
            let params = envtools::env_params(&params)?;
            let out = envtools::trace(&env, &params, &init, &actions, action_dtype)?;
            println!("{}", serde_json::to_string(&out)?);
        }
        EnvCmd::Rollout {
            env,
            policy,
            episodes,
            seed,
            params,
        } => {
            let (params, trained_with) = envtools::policy_env_params(&env, &policy, &params)?;
            let mut out = envtools::rollout(&env, &params, &policy, episodes, seed)?;
            note_env_settings(&mut out, trained_with);
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
        EnvCmd::Oracle {
            episodes,
            seed,
            budget,
            totals,
            policy,
            params,
        } => {
            let (params, trained_with) = match &policy {
                Some(p) => envtools::policy_env_params(
                    shmrl_envs::intersection::INTERSECTION_ID,
                    p,
                    &params,
                )?,
                None => (envtools::env_params(&params)?, None),
            };
            let mut out =
                shmrl_tools::oracle::oracle(&params, seed, episodes, budget, policy.as_deref())?;
            keep_totals_only(&mut out, totals);
            note_env_settings(&mut out, trained_with);
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
        EnvCmd::Plan {
            episodes,
            seed,
            samples,
            depth,
            threads,
            observed_only,
            totals,
            record,
            env_from,
            params,
        } => {
            let settings = shmrl_tools::planner::PlanSettings {
                samples,
                depth,
                threads,
                observed_only,
            };
            let section = envtools::env_section(env_from.as_deref(), &params)?;
            let mut out = match record {
                Some(stem) => {
                    shmrl_tools::planner::record(&section, seed, episodes, settings, &stem)?
                }
                None => {
                    let mut params = section;
                    params.remove("id");
                    shmrl_tools::planner::plan(&params, seed, episodes, settings)?
                }
            };
            keep_totals_only(&mut out, totals);
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
        EnvCmd::Render {
            env,
            seed,
            out,
            policy,
            params,
        } => {
            let (params, trained_with) = envtools::policy_env_params(&env, &policy, &params)?;
            let mut summary = envtools::render(&env, &params, &policy, seed, &out)?;
            note_env_settings(&mut summary, trained_with);
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
    }
    Ok(())
}
