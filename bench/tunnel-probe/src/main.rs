//! `tunnel PREFIX listen|connect ENDPOINT`: iceoryx2's link over the zenoh carrier for the
//! services under `probe/` of the iceoryx2 system named by PREFIX (each "host" gets its own
//! prefix, as two machines would have their own shared memory).
//! `publish PREFIX ROWS FLOATS SECONDS [CHUNKS_PER_S]`: chunks of ROWS rows of FLOATS f32 on
//! `probe/transitions` as fast as they are taken (or at CHUNKS_PER_S), each with its sequence number, blocking when the queue is full (as
//! shmrl's actors do); prints what it sent.
//! `subscribe PREFIX SECONDS`: counts the chunks that arrive and the sequence numbers missing.

use anyhow::{anyhow, bail, Result};
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;
use std::time::{Duration, Instant};

const SERVICE: &str = "probe/transitions";

fn config(prefix: &str) -> Result<iceoryx2::config::Config> {
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| anyhow!("prefix: {e:?}"))?;
    // The tunnel mirrors a service with the system's defaults, so a lossless transition queue
    // must be the default: shmrl's queue depth, no overwriting, the publisher waits.
    let pubsub = &mut config.defaults.publish_subscribe;
    pubsub.subscriber_max_buffer_size = 512;
    pubsub.enable_safe_overflow = false;
    pubsub.backpressure_strategy = BackpressureStrategy::RetryUntilDelivered;
    pubsub.publisher_allocation_strategy = AllocationStrategy::PowerOfTwo;
    Ok(config)
}

fn node(prefix: &str) -> Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .config(&config(prefix)?)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("node: {e:?}"))
}

fn tunnel(prefix: &str, mode: &str, endpoint: &str) -> Result<()> {
    let config = config(prefix)?;
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("node: {e:?}"))?;
    let mut zenoh_config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| anyhow!("zenoh {k}: {e}"))
    };
    set(&mut zenoh_config, "mode", "\"peer\"")?;
    set(&mut zenoh_config, "scouting/multicast/enabled", "false")?;
    let key = match mode {
        "listen" => "listen/endpoints",
        "connect" => "connect/endpoints",
        other => bail!("mode {other:?}: listen or connect"),
    };
    set(&mut zenoh_config, key, &format!("[\"{endpoint}\"]"))?;
    let carrier = ZenohCarrier::create(zenoh_config).map_err(|e| anyhow!("carrier: {e:?}"))?;
    let tunnel = Tunnel::new(carrier, &config);
    let mut link =
        Link::new(node, tunnel).with_filter(|name| name.as_str().starts_with("probe/"));
    let listener = link.listener().map_err(|e| anyhow!("listener: {e:?}"))?;
    // Its best case: propagated every 20 µs (a local publication wakes nobody), discovery
    // every 10 ms.
    let mut last_discovery = Instant::now() - Duration::from_secs(1);
    loop {
        listener
            .try_wait(|_| {})
            .map_err(|e| anyhow!("wait: {e:?}"))?;
        if last_discovery.elapsed() >= Duration::from_millis(10) {
            link.discover().map_err(|e| anyhow!("discover: {e:?}"))?;
            last_discovery = Instant::now();
        }
        link.propagate().map_err(|e| anyhow!("propagate: {e:?}"))?;
        std::thread::sleep(Duration::from_micros(20));
    }
}

fn service(
    node: &Node<ipc::Service>,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], u64>>
{
    node.service_builder(&SERVICE.try_into().map_err(|e| anyhow!("{e:?}"))?)
        .publish_subscribe::<[f32]>()
        .user_header::<u64>()
        .open_or_create()
        .map_err(|e| anyhow!("service: {e:?}"))
}

fn publish(prefix: &str, rows: usize, floats: usize, seconds: f64, rate: f64) -> Result<()> {
    let node = node(prefix)?;
    let service = service(&node)?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(rows * floats)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| anyhow!("publisher: {e:?}"))?;
    // Until the link's relay subscribes.
    while service.dynamic_config().number_of_subscribers() == 0 {
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    let chunk = vec![0.5f32; rows * floats];
    let started = Instant::now();
    let mut sequence = 0u64;
    while started.elapsed().as_secs_f64() < seconds {
        if rate > 0.0 {
            let due = started + Duration::from_secs_f64(sequence as f64 / rate);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let mut sample = publisher
            .loan_slice_uninit(chunk.len())
            .map_err(|e| anyhow!("loan: {e:?}"))?;
        *sample.user_header_mut() = sequence;
        sample
            .write_from_slice(&chunk)
            .send()
            .map_err(|e| anyhow!("send: {e:?}"))?;
        sequence += 1;
    }
    let elapsed = started.elapsed().as_secs_f64();
    println!(
        "{{\"sent_chunks\": {sequence}, \"rows_per_s\": {:.0}, \"seconds\": {elapsed:.2}}}",
        sequence as f64 * rows as f64 / elapsed
    );
    Ok(())
}

fn subscribe(prefix: &str, seconds: f64) -> Result<()> {
    let node = node(prefix)?;
    let subscriber = service(&node)?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("subscriber: {e:?}"))?;
    let (mut received, mut missing, mut next) = (0u64, 0u64, None::<u64>);
    let (mut first, mut last) = (None, Instant::now());
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < seconds {
        match subscriber.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
            Some(sample) => {
                let sequence = *sample.user_header();
                if let Some(expected) = next {
                    missing += sequence.saturating_sub(expected);
                }
                next = Some(sequence + 1);
                received += 1;
                first.get_or_insert_with(Instant::now);
                last = Instant::now();
            }
            None => std::thread::sleep(Duration::from_micros(50)),
        }
    }
    let span = first.map_or(0.0, |f| (last - f).as_secs_f64());
    println!(
        "{{\"received_chunks\": {received}, \"missing_chunks\": {missing}, \"span_s\": {span:.2}, \"chunks_per_s\": {:.0}}}",
        received as f64 / span.max(1e-9)
    );
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize| -> Result<&str> {
        args.get(i).map(String::as_str).ok_or_else(|| anyhow!("argument {i} missing"))
    };
    match arg(0)? {
        "tunnel" => tunnel(arg(1)?, arg(2)?, arg(3)?),
        "publish" => publish(
            arg(1)?,
            arg(2)?.parse()?,
            arg(3)?.parse()?,
            arg(4)?.parse()?,
            args.get(5).map_or(Ok(0.0), |r| r.parse())?,
        ),
        "subscribe" => subscribe(arg(1)?, arg(2)?.parse()?),
        other => bail!("{other:?}: tunnel, publish or subscribe"),
    }
}
