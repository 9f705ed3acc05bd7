//! The `hosts` stage: actors on another host against the same actors on the learner's host, in
//! one run. The other host is a network namespace of this machine joined by a veth link
//! (`shmrl_launcher::namespaces::Namespaces`), so every row goes through both bridges and Zenoh
//! over TCP; both hosts share this machine's 2 cores, bridges included, which two real hosts
//! would not. Needs root (as CI has); skipped with a note otherwise.
//!
//! * `hosts_halfcheetah_actor`: one `actor` process stepping HalfCheetah (random actions, no
//!   learner), transitions/s remote against local, alternated `repeats` times;
//! * `hosts_halfcheetah_link`: the same rows from a synthetic publisher, as fast as the link
//!   takes them (the bridge's ceiling) against the same publisher on shared memory;
//! * `hosts_weights`: HalfCheetah-sized policy weights published as fast as possible on the
//!   learner host; the distinct versions that reach the actor host per second against those a
//!   subscriber on the learner host sees.

use super::{
    bridge_commands, fleet_note, fmt_num, run_fleet_on, Ctx, FleetKind, FleetOutcome, Procs,
    Report, Row,
};
use anyhow::{anyhow, Result};
use shmrl_launcher::namespaces::Namespaces;
use shmrl_proto::channels::RunNode;
use shmrl_proto::wire::WeightsHeader;
use shmrl_proto::Topology;
use std::time::{Duration, Instant};

const ENDPOINT: &str = "tcp/169.254.79.1:7447";

/// The bench's HalfCheetah topology: one actor, no learner; with `[hosts]` when `remote`.
fn topology(chunk_size: usize, capacity: usize, remote: bool) -> String {
    let hosts = match remote {
        true => format!(
            "\n[hosts.learner]\nroles = [\"learner\"]\nendpoint = \"{ENDPOINT}\"\n\n\
             [hosts.a1]\nroles = [\"actors\"]\nactors = [0]\n"
        ),
        false => String::new(),
    };
    format!(
        r#"# written by `shmrl bench hosts`: no learner runs, so the actor must not throttle itself
[run]
name = "bench-hosts"
seed = 1
env_steps = 1000000000000

[env]
id = "half-cheetah"

[algorithm]
name = "td3"
actor_hidden = [256, 256]
critic = {{ kind = "concat", hidden = [256, 256] }}

[actors]
count = 1
envs_per_actor = 1
chunk_size = {chunk_size}
max_steps_ahead = 0

[replay]
capacity = {capacity}
{hosts}"#
    )
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[(xs.len() - 1) / 2]
}

pub fn hosts_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    // SAFETY: geteuid only reads this process's user id.
    if unsafe { libc::geteuid() } != 0 {
        report.note("hosts: skipped (network namespaces need root)".to_string());
        return Ok(());
    }
    let remote_text = topology(ctx.actor_chunk_size, ctx.capacity, true);
    let remote_topology = Topology::parse(&remote_text, "bench hosts", &[])?;
    let link = Namespaces::create(
        &remote_topology,
        &format!("sb{}", std::process::id() % 10_000),
    )?;
    let local_text = topology(ctx.actor_chunk_size, ctx.capacity, false);

    for (stage, kind, what) in [
        (
            "hosts_halfcheetah_actor",
            FleetKind::Actors,
            "one `actor` stepping HalfCheetah",
        ),
        (
            "hosts_halfcheetah_link",
            FleetKind::Synthetic,
            "one synthetic publisher of HalfCheetah rows",
        ),
    ] {
        let (mut locals, mut remotes) = (Vec::new(), Vec::new());
        let mut last: Option<FleetOutcome> = None;
        for rep in 0..ctx.repeats {
            let local = run_fleet_on(
                ctx,
                &format!("{stage}-local-{rep}"),
                kind,
                1,
                &local_text,
                None,
            )?;
            let remote = run_fleet_on(
                ctx,
                &format!("{stage}-remote-{rep}"),
                kind,
                1,
                &remote_text,
                Some(&link),
            )?;
            locals.push(local.rate);
            remotes.push(remote.rate);
            fleet_note(report, &format!("{stage} (remote, run {rep})"), &remote);
            last = Some(remote);
        }
        let ratios: Vec<f64> = remotes.iter().zip(&locals).map(|(r, l)| r / l).collect();
        let (low, high) = ratios
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &r| (a.min(r), b.max(r)));
        let wire = last.and_then(|f| f.wire_bytes).unwrap_or(f64::NAN);
        report.note(format!(
            "{stage}: {what}, on another host (namespace, veth, both bridges, Zenoh TCP) \
             against the same on the learner's host, {} runs alternated: local {} \
             transitions/s, remote {} (medians); run-by-run ratio {low:.2}–{high:.2}; \
             {wire:.1} B a transition on the wire",
            ctx.repeats,
            fmt_num(median(locals.clone())),
            fmt_num(median(remotes.clone())),
        ));
        report.push(Row::new(
            stage,
            median(remotes),
            "transitions/s",
            &format!("{what} on the learner's host (shared memory)"),
            Some(median(locals)),
        ));
    }
    weights_rate(ctx, report, &link)
}

/// The floats of the bench's HalfCheetah actor ([256, 256], obs 17, action 6).
const HALF_CHEETAH_ACTOR: usize = 17 * 256 + 256 + 256 * 256 + 256 + 256 * 6 + 6;

fn weights_rate(ctx: &Ctx, report: &mut Report, link: &Namespaces) -> Result<()> {
    let run_id = format!("bench-hosts-weights-{}", std::process::id());
    let dir = ctx.scratch.join("hosts_weights");
    std::fs::create_dir_all(&dir)?;
    let node = RunNode::create(&run_id, "bench")?;
    let local_node = RunNode::create(&shmrl_proto::hosts::host_run_id(&run_id, "a1"), "bench")?;
    let publisher = node
        .weights()?
        .publisher_builder()
        .initial_max_slice_len(HALF_CHEETAH_ACTOR)
        .create()
        .map_err(|e| anyhow!("weights publisher: {e:?}"))?;
    let here = node
        .weights()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("weights subscriber: {e:?}"))?;
    let there = local_node
        .weights()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("weights subscriber on the actor host: {e:?}"))?;
    let mut procs = Procs::new(&dir);
    for (name, bridge) in bridge_commands(ctx, link, &run_id, "0", [&dir, &dir]) {
        procs.spawn(&name, bridge)?;
    }
    let payload = vec![0.25f32; HALF_CHEETAH_ACTOR];
    let mut version = 0u64;
    let publish = |version: u64| -> Result<()> {
        let sample = publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| anyhow!("loaning weights: {e:?}"))?;
        let mut sample = sample;
        *sample.user_header_mut() = WeightsHeader {
            spec_hash: 1,
            version,
            learner_step: version,
            layout_hash: 1,
            len: payload.len() as u64,
        };
        sample
            .write_from_slice(&payload)
            .send()
            .map_err(|e| anyhow!("publishing weights: {e:?}"))?;
        Ok(())
    };
    // Until the first version crosses: the bridges' Zenoh session is up.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        version += 1;
        publish(version)?;
        std::thread::sleep(Duration::from_millis(5));
        if there.receive().ok().flatten().is_some() {
            break;
        }
        if Instant::now() > deadline {
            return Err(anyhow!(
                "no weights reached the actor host's namespace within 30 s"
            ));
        }
    }
    let (mut seen_here, mut seen_there) = (0u64, 0u64);
    let (mut last_here, mut last_there) = (version, version);
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < ctx.seconds {
        version += 1;
        publish(version)?;
        for (sub, last, seen) in [
            (&here, &mut last_here, &mut seen_here),
            (&there, &mut last_there, &mut seen_there),
        ] {
            while let Some(sample) = sub
                .receive()
                .map_err(|e| anyhow!("receiving weights: {e:?}"))?
            {
                let v = sample.user_header().version;
                if v > *last {
                    *last = v;
                    *seen += 1;
                }
            }
        }
        // A learner broadcasts every few ms at most (every 20–50 updates).
        std::thread::sleep(Duration::from_millis(1));
    }
    let seconds = started.elapsed().as_secs_f64();
    for host in ["a1", "learner"] {
        procs.stop(&format!("bridge-{host}"), Duration::from_secs(30))?;
    }
    let (rate_here, rate_there) = (seen_here as f64 / seconds, seen_there as f64 / seconds);
    report.note(format!(
        "hosts_weights: HalfCheetah actor weights ({} floats, {} KiB) published every ~1 ms \
         for {seconds:.1} s: distinct versions seen per second on the learner's host {}, on \
         the actor host (latest wins through both bridges) {}",
        HALF_CHEETAH_ACTOR,
        HALF_CHEETAH_ACTOR * 4 / 1024,
        fmt_num(rate_here),
        fmt_num(rate_there)
    ));
    report.push(Row::new(
        "hosts_weights",
        rate_there,
        "weight versions/s",
        "the same weights seen on the learner's host",
        Some(rate_here),
    ));
    Ok(())
}
