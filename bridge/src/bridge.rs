//! One bridge process per host of a run that spans hosts: it carries the run's channels that
//! cross hosts between this host's iceoryx2 services and Zenoh, and nothing else.
//!
//! * The **learner host** (replay server and learner) runs the bridge with [`Side::Learner`]:
//!   remote actors' transitions and episodes come in from Zenoh and are published on the run's
//!   own services, as if the actors were local; the weights, the replay statistics and the
//!   learner status go out.
//! * An **actor host** runs it with [`Side::Actors`]: its actors use the services of
//!   [`host_run_id`] (`<run>.<host>`), so that two hosts that share one `/dev/shm` — network
//!   namespaces of one machine — never meet in shared memory; the bridge carries those services
//!   to and from Zenoh.
//!
//! Key expressions are `shmrl/<run>/<channel>` (`transitions/<actor>`, `episodes`, `weights`,
//! `replay_stats`, `learner_status`; at the end `hosts/<host>`, an actor host's report of its
//! actors' own counts, and `hosts/<host>/ack`). A value is the channel's `#[repr(C)]` header, byte for
//! byte, then its payload (the rows' or weights' f32 values): the shared-memory format, not a
//! second one, so both hosts must share their byte order (x86-64 and aarch64 do).
//!
//! Transitions and episodes go reliably with blocking congestion control: when the link is
//! slow or down, the bridge stops taking chunks from its local queue, which fills, and the
//! actors wait (iceoryx2's back-pressure). Weights and statistics are latest-wins. Loss stays
//! countable end to end: a chunk keeps its actor's sequence number and `rows_before` through
//! the bridge, so the replay server counts whatever never arrived as lost, per actor and life.

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::hosts::{received_host_report, HostReport, HOST_REPORT};
use shmrl_proto::wire::{
    EpisodeRecord, LearnerStatus, ReplayStats, TransitionHeader, WeightsHeader,
};
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber as ZSubscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

/// Which host this bridge serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The host of the replay server and the learner.
    Learner,
    /// A host of actors.
    Actors,
}

pub struct BridgeArgs {
    pub run_id: String,
    /// This host's name (an actor host's services are `<run>.<host>`).
    pub host: String,
    pub side: Side,
    /// The actors that run on the actor host(s).
    pub actors: Vec<usize>,
    /// Zenoh endpoints to listen on and to connect to (e.g. `tcp/169.254.77.1:7447`).
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Where `bridge-<host>.json` goes at exit.
    pub run_dir: Option<std::path::PathBuf>,
}

pub use shmrl_proto::hosts::host_run_id;

/// What went through the bridge, per direction (`bridge-<host>.json`).
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct BridgeReport {
    pub host: String,
    pub side: String,
    /// Per actor index: chunks and rows carried, and the bytes those values took on the wire.
    pub transitions: Vec<ActorTraffic>,
    pub episodes: u64,
    pub weights: u64,
    pub weight_bytes: u64,
    pub replay_stats: u64,
    pub learner_status: u64,
    /// Values from Zenoh that were not a whole header and payload (refused, counted).
    pub refused: u64,
    /// Seconds the bridge held transitions back because nobody on the other side listened.
    pub held_seconds: f64,
    /// The learner host: the actor hosts whose end-of-run report arrived.
    pub host_reports: Vec<String>,
    /// An actor host: whether the learner host acknowledged its report (None: none sent).
    pub host_report_acknowledged: Option<bool>,
}

#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ActorTraffic {
    pub actor: usize,
    pub chunks: u64,
    pub rows: u64,
    pub bytes: u64,
}

fn key(run_id: &str, channel: &str) -> String {
    format!("shmrl/{run_id}/{channel}")
}

/// The bytes of a wire header. SAFETY: the headers are `#[repr(C)]` structs of integers,
/// floats and byte arrays with their padding spelled out as fields, so every byte is
/// initialised and any bytes of the right length are a valid value.
fn header_bytes<H: Copy + ZeroCopySend>(header: &H) -> &[u8] {
    unsafe { std::slice::from_raw_parts((header as *const H).cast(), std::mem::size_of::<H>()) }
}

fn read_header<H: Copy + ZeroCopySend>(bytes: &[u8]) -> Option<H> {
    (bytes.len() >= std::mem::size_of::<H>())
        // SAFETY: see `header_bytes`; the read is unaligned-safe and in bounds.
        .then(|| unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<H>()) })
}

/// A header and its f32 payload as one Zenoh value.
pub fn encode<H: Copy + ZeroCopySend>(header: &H, payload: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(std::mem::size_of::<H>() + 4 * payload.len());
    out.extend_from_slice(header_bytes(header));
    for value in payload {
        out.extend_from_slice(&value.to_ne_bytes());
    }
    out
}

/// The header and payload of a value made by [`encode`]; None if it is not one.
pub fn decode<H: Copy + ZeroCopySend>(bytes: &[u8], payload: &mut Vec<f32>) -> Option<H> {
    let header = read_header::<H>(bytes)?;
    let rest = &bytes[std::mem::size_of::<H>()..];
    if !rest.len().is_multiple_of(4) {
        return None;
    }
    payload.clear();
    payload.extend(
        rest.chunks_exact(4)
            .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]])),
    );
    Some(header)
}

/// Opens the Zenoh session: peer mode, no multicast scouting (only the endpoints named).
fn open_session(args: &BridgeArgs) -> Result<Session> {
    let mut config = zenoh::Config::default();
    let set = |config: &mut zenoh::Config, key: &str, value: String| -> Result<()> {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh config {key} = {value}: {e}"))
    };
    set(&mut config, "mode", "\"peer\"".into())?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    set(
        &mut config,
        "listen/endpoints",
        serde_json::to_string(&args.listen)?,
    )?;
    set(
        &mut config,
        "connect/endpoints",
        serde_json::to_string(&args.connect)?,
    )?;
    zenoh::open(config)
        .wait()
        .map_err(|e| anyhow!("opening the zenoh session: {e}"))
}

type ZSub = ZSubscriber<FifoChannelHandler<Sample>>;

fn subscribe(session: &Session, key: &str) -> Result<ZSub> {
    session
        .declare_subscriber(key.to_string())
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber {key}: {e}"))
}

/// Reliable (Zenoh's default) and blocking: a full link holds the sender back, drops nothing.
fn reliable_publisher(session: &Session, key: &str) -> Result<zenoh::pubsub::Publisher<'static>> {
    publisher(session, key, CongestionControl::Block)
}

/// Latest wins: what a full link cannot take is dropped, the next value replaces it.
fn latest_publisher(session: &Session, key: &str) -> Result<zenoh::pubsub::Publisher<'static>> {
    publisher(session, key, CongestionControl::Drop)
}

fn publisher(
    session: &Session,
    key: &str,
    congestion: CongestionControl,
) -> Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key.to_string())
        .congestion_control(congestion)
        .wait()
        .map_err(|e| anyhow!("zenoh publisher {key}: {e}"))
}

fn put(publisher: &zenoh::pubsub::Publisher<'_>, value: Vec<u8>) -> Result<()> {
    publisher
        .put(value)
        .wait()
        .map_err(|e| anyhow!("zenoh put on {}: {e}", publisher.key_expr()))
}

/// Whether anyone on the other side subscribes to what `publisher` sends.
fn matched(publisher: &zenoh::pubsub::Publisher<'_>) -> bool {
    publisher
        .matching_status()
        .wait()
        .map(|s| s.matching())
        .unwrap_or(false)
}

/// The newest value of a latest-wins Zenoh subscriber, if any arrived.
fn newest(subscriber: &ZSub) -> Option<Sample> {
    let mut last = None;
    while let Ok(Some(sample)) = subscriber.try_recv() {
        last = Some(sample);
    }
    last
}

const IDLE_WAIT: Duration = Duration::from_micros(200);

pub fn run(args: BridgeArgs) -> Result<BridgeReport> {
    if args.actors.is_empty() {
        bail!("--actors: no actor index given (expected the actors the actor hosts run)");
    }
    let session = open_session(&args)?;
    let report = match args.side {
        Side::Learner => run_learner_side(&args, &session)?,
        Side::Actors => run_actor_side(&args, &session)?,
    };
    if let Some(dir) = &args.run_dir {
        let path = dir.join(format!("bridge-{}.json", args.host));
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let _ = session.close().wait();
    Ok(report)
}

fn new_report(args: &BridgeArgs) -> BridgeReport {
    BridgeReport {
        host: args.host.clone(),
        side: format!("{:?}", args.side).to_lowercase(),
        transitions: args
            .actors
            .iter()
            .map(|&actor| ActorTraffic {
                actor,
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    }
}

/// A latest-wins value: sent when a new one appears and again every second, so a host that
/// connects (or reconnects) late, or missed the last one, still gets it (the current policy,
/// the learner's final status).
#[derive(Default)]
struct Resent {
    value: Option<Vec<u8>>,
    fresh: bool,
    sent: Option<Instant>,
}

impl Resent {
    fn set(&mut self, value: Vec<u8>) {
        self.value = Some(value);
        self.fresh = true;
    }

    /// The value, when it is new or a second old on the wire.
    fn due(&mut self) -> Option<Vec<u8>> {
        let value = self.value.as_ref()?;
        let stale = self
            .sent
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
        if !(self.fresh || stale) {
            return None;
        }
        self.fresh = false;
        self.sent = Some(Instant::now());
        Some(value.clone())
    }
}

/// How long an actor host's bridge offers its report before it gives up on the learner host.
const HOST_REPORT_PATIENCE: Duration = Duration::from_secs(20);

/// The learner host: each actor host's report, as it arrives, into `hosts/<host>.json` of the
/// run folder (whole or not at all), and an acknowledgement back.
fn receive_host_reports(
    run_id: &str,
    run_dir: Option<&std::path::Path>,
    session: &Session,
    reports_in: &ZSub,
    report: &mut BridgeReport,
) {
    while let Ok(Some(sample)) = reports_in.try_recv() {
        let bytes = sample.payload().to_bytes();
        let parsed: Result<HostReport, _> = serde_json::from_slice(&bytes);
        let host = sample.key_expr().as_str().rsplit('/').next().unwrap_or("");
        let stored = match (parsed, run_dir) {
            (Ok(parsed), Some(dir)) if parsed.host == host => {
                store_host_report(&received_host_report(dir, host), &bytes)
            }
            (Ok(parsed), _) if parsed.host != host => {
                Err(anyhow!("it names host {:?}, its key {host:?}", parsed.host))
            }
            (Ok(_), _) => Ok(()),
            (Err(e), _) => Err(anyhow!("not a host report: {e}")),
        };
        match stored {
            Ok(()) => {
                if !report.host_reports.iter().any(|h| h == host) {
                    report.host_reports.push(host.to_string());
                }
                let ack = key(run_id, &format!("hosts/{host}/ack"));
                if let Err(e) = session.put(ack, Vec::<u8>::new()).wait() {
                    tracing::warn!("acknowledging host {host}'s report: {e}");
                }
            }
            Err(e) => {
                report.refused += 1;
                tracing::warn!("refused a host report on {}: {e}", sample.key_expr());
            }
        }
    }
}

fn store_host_report(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().expect("a report path has a folder");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let partial = path.with_extension("json.partial");
    std::fs::write(&partial, bytes).with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))
}

/// An actor host, at its end: its launcher's report (when it wrote one) to the learner host,
/// offered every second until the learner host acknowledges it or patience runs out.
fn send_host_report(args: &BridgeArgs, session: &Session, report: &mut BridgeReport) -> Result<()> {
    let Some(path) = args.run_dir.as_ref().map(|d| d.join(HOST_REPORT)) else {
        return Ok(());
    };
    let Ok(bytes) = std::fs::read(&path) else {
        return Ok(());
    };
    let channel = format!("hosts/{}", args.host);
    let acks = subscribe(session, &key(&args.run_id, &format!("{channel}/ack")))?;
    let publisher = reliable_publisher(session, &key(&args.run_id, &channel))?;
    let started = Instant::now();
    let mut offered: Option<Instant> = None;
    while started.elapsed() < HOST_REPORT_PATIENCE {
        if acks.try_recv().ok().flatten().is_some() {
            report.host_report_acknowledged = Some(true);
            return Ok(());
        }
        if offered.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            put(&publisher, bytes.clone())?;
            offered = Some(Instant::now());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    report.host_report_acknowledged = Some(false);
    tracing::warn!(
        "the learner host did not acknowledge {} within {HOST_REPORT_PATIENCE:?}",
        path.display()
    );
    Ok(())
}

/// The learner host: remote chunks and episodes onto the run's services; weights, replay
/// statistics and learner status out. Statistics go out only once the replay server takes
/// from every remote actor's service, so no remote actor sends before anyone listens here.
fn run_learner_side(args: &BridgeArgs, session: &Session) -> Result<BridgeReport> {
    let node = RunNode::create(&args.run_id, &format!("bridge-{}", args.host))?;
    let mut report = new_report(args);
    let mut inbound = Vec::new();
    for &actor in &args.actors {
        let sub = subscribe(session, &key(&args.run_id, &format!("transitions/{actor}")))?;
        let service = node.transitions(actor)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow!("transition publisher for remote actor {actor}: {e:?}"))?;
        inbound.push((sub, service, publisher));
    }
    let episodes_in = subscribe(session, &key(&args.run_id, "episodes"))?;
    let episodes_local: Publisher<Ipc, EpisodeRecord, ()> = node
        .episodes()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("episode publisher: {e:?}"))?;
    let weights_local: Subscriber<Ipc, [f32], WeightsHeader> = node
        .weights()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("weights subscriber: {e:?}"))?;
    let stats_local = node
        .replay_stats()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
    let status_local = node
        .learner_status()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("learner status subscriber: {e:?}"))?;
    let weights_out = latest_publisher(session, &key(&args.run_id, "weights"))?;
    let stats_out = latest_publisher(session, &key(&args.run_id, "replay_stats"))?;
    let status_out = latest_publisher(session, &key(&args.run_id, "learner_status"))?;
    let reports_in = subscribe(session, &key(&args.run_id, "hosts/*"))?;
    let mut payload = Vec::new();
    let mut server_listens = false;
    let (mut weights_value, mut stats_value, mut status_value) =
        (Resent::default(), Resent::default(), Resent::default());
    let mut iteration = 0u64;
    loop {
        iteration += 1;
        if iteration.is_multiple_of(64) && !node.keep_running() {
            break;
        }
        let mut moved = 0;
        for ((sub, _, publisher), traffic) in inbound.iter().zip(&mut report.transitions) {
            while let Ok(Some(sample)) = sub.try_recv() {
                let bytes = sample.payload().to_bytes();
                let Some(header) = decode::<TransitionHeader>(&bytes, &mut payload) else {
                    report.refused += 1;
                    continue;
                };
                let mut chunk = publisher
                    .loan_slice_uninit(payload.len())
                    .map_err(|e| anyhow!("loaning a transition chunk: {e:?}"))?;
                *chunk.user_header_mut() = header;
                chunk
                    .write_from_slice(&payload)
                    .send()
                    .map_err(|e| anyhow!("forwarding chunk {}: {e:?}", header.sequence))?;
                traffic.chunks += 1;
                traffic.rows += u64::from(header.count);
                traffic.bytes += bytes.len() as u64;
                moved += 1;
            }
        }
        while let Ok(Some(sample)) = episodes_in.try_recv() {
            match read_header::<EpisodeRecord>(&sample.payload().to_bytes()) {
                Some(record) => {
                    let _ = episodes_local.send_copy(record);
                    report.episodes += 1;
                }
                None => report.refused += 1,
            }
        }
        if !server_listens {
            server_listens = inbound
                .iter()
                .all(|(_, service, _)| service.dynamic_config().number_of_subscribers() > 0);
        }
        if server_listens {
            if let Some(stats) = latest(&stats_local) {
                stats_value.set(header_bytes::<ReplayStats>(&stats).to_vec());
            }
            if let Some(value) = stats_value.due() {
                put(&stats_out, value)?;
                report.replay_stats += 1;
            }
        }
        if let Some(status) = latest(&status_local) {
            status_value.set(header_bytes::<LearnerStatus>(&status).to_vec());
        }
        if let Some(value) = status_value.due() {
            put(&status_out, value)?;
            report.learner_status += 1;
        }
        while let Ok(Some(sample)) = weights_local.receive() {
            weights_value.set(encode(sample.user_header(), sample.payload()));
        }
        if let Some(value) = weights_value.due() {
            report.weight_bytes += value.len() as u64;
            put(&weights_out, value)?;
            report.weights += 1;
        }
        receive_host_reports(
            &args.run_id,
            args.run_dir.as_deref(),
            session,
            &reports_in,
            &mut report,
        );
        if moved == 0 && !node.wait(IDLE_WAIT) {
            break;
        }
    }
    Ok(report)
}

/// An actor host: its actors' chunks and episodes out (held while nobody on the learner host
/// listens, so the actors wait instead of losing them); weights and statistics in.
fn run_actor_side(args: &BridgeArgs, session: &Session) -> Result<BridgeReport> {
    let local_run = host_run_id(&args.run_id, &args.host);
    let node = RunNode::create(&local_run, &format!("bridge-{}", args.host))?;
    let mut report = new_report(args);
    let mut outbound = Vec::new();
    for &actor in &args.actors {
        let sub: Subscriber<Ipc, [f32], TransitionHeader> = node
            .transitions(actor)?
            .subscriber_builder()
            .buffer_size(shmrl_proto::channels::TRANSITION_QUEUE)
            .create()
            .map_err(|e| anyhow!("transition subscriber of actor {actor}: {e:?}"))?;
        let publisher =
            reliable_publisher(session, &key(&args.run_id, &format!("transitions/{actor}")))?;
        outbound.push((sub, publisher));
    }
    let episodes_local: Subscriber<Ipc, EpisodeRecord, ()> = node
        .episodes()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("episode subscriber: {e:?}"))?;
    let episodes_out = reliable_publisher(session, &key(&args.run_id, "episodes"))?;
    let weights_in = subscribe(session, &key(&args.run_id, "weights"))?;
    let stats_in = subscribe(session, &key(&args.run_id, "replay_stats"))?;
    let status_in = subscribe(session, &key(&args.run_id, "learner_status"))?;
    let weights_local = node
        .weights()?
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| anyhow!("weights publisher: {e:?}"))?;
    let stats_local = node
        .replay_stats()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("replay stats publisher: {e:?}"))?;
    let status_local = node
        .learner_status()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("learner status publisher: {e:?}"))?;
    let mut payload = Vec::new();
    let mut heard_server = false;
    let mut held_since: Option<Instant> = None;
    let mut iteration = 0u64;
    loop {
        iteration += 1;
        if iteration.is_multiple_of(64) && !node.keep_running() {
            break;
        }
        let mut moved = 0;
        if let Some(sample) = newest(&stats_in) {
            match read_header::<ReplayStats>(&sample.payload().to_bytes()) {
                Some(stats) => {
                    let _ = stats_local.send_copy(stats);
                    heard_server = true;
                    report.replay_stats += 1;
                }
                None => report.refused += 1,
            }
        }
        if let Some(sample) = newest(&status_in) {
            match read_header::<LearnerStatus>(&sample.payload().to_bytes()) {
                Some(status) => {
                    let _ = status_local.send_copy(status);
                    report.learner_status += 1;
                }
                None => report.refused += 1,
            }
        }
        if let Some(sample) = newest(&weights_in) {
            let bytes = sample.payload().to_bytes();
            match decode::<WeightsHeader>(&bytes, &mut payload) {
                Some(header) => {
                    let mut weights = weights_local
                        .loan_slice_uninit(payload.len())
                        .map_err(|e| anyhow!("loaning weights: {e:?}"))?;
                    *weights.user_header_mut() = header;
                    weights
                        .write_from_slice(&payload)
                        .send()
                        .map_err(|e| anyhow!("forwarding weights: {e:?}"))?;
                    report.weights += 1;
                    report.weight_bytes += bytes.len() as u64;
                }
                None => report.refused += 1,
            }
        }
        // A chunk is taken from the local queue only while the learner host listens: otherwise
        // it stays queued, the queue fills and the actors wait (nothing is put into a void).
        let listened = heard_server && outbound.iter().all(|(_, p)| matched(p));
        match (listened, held_since) {
            (false, None) => held_since = Some(Instant::now()),
            (true, Some(since)) => {
                report.held_seconds += since.elapsed().as_secs_f64();
                held_since = None;
            }
            _ => {}
        }
        if listened {
            for ((sub, publisher), traffic) in outbound.iter().zip(&mut report.transitions) {
                for _ in 0..64 {
                    let Some(chunk) = sub
                        .receive()
                        .map_err(|e| anyhow!("receiving transitions: {e:?}"))?
                    else {
                        break;
                    };
                    let value = encode(chunk.user_header(), chunk.payload());
                    traffic.chunks += 1;
                    traffic.rows += u64::from(chunk.user_header().count);
                    traffic.bytes += value.len() as u64;
                    put(publisher, value)?;
                    moved += 1;
                }
            }
            while let Some(sample) = episodes_local
                .receive()
                .map_err(|e| anyhow!("receiving episodes: {e:?}"))?
            {
                put(&episodes_out, header_bytes(sample.payload()).to_vec())?;
                report.episodes += 1;
            }
        }
        if moved == 0 && !node.wait(IDLE_WAIT) {
            break;
        }
    }
    if let Some(since) = held_since {
        report.held_seconds += since.elapsed().as_secs_f64();
    }
    send_host_report(args, session, &mut report)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunk_crosses_as_its_header_then_its_floats_and_nothing_else_decodes() {
        let header = TransitionHeader {
            spec_hash: 0xfeed,
            actor_id: 3,
            count: 2,
            sequence: 41,
            obs_dim: 1,
            action_dim: 1,
            life: 1,
            _pad: 0,
            rows_before: 82,
        };
        let rows = [1.0f32, -2.5, f32::MIN_POSITIVE, 7.0];
        let value = encode(&header, &rows);
        assert_eq!(
            value.len(),
            std::mem::size_of::<TransitionHeader>() + 4 * rows.len()
        );
        let mut payload = Vec::new();
        let back = decode::<TransitionHeader>(&value, &mut payload).unwrap();
        assert_eq!(
            (back.sequence, back.rows_before, back.count, back.actor_id),
            (41, 82, 2, 3)
        );
        assert_eq!(payload, rows);
        assert!(decode::<TransitionHeader>(&value[..10], &mut payload).is_none());
        assert!(decode::<TransitionHeader>(&value[..value.len() - 1], &mut payload).is_none());
        assert_eq!(host_run_id("r-1", "actors"), "r-1.actors");
    }
}
