//! One IPC hop: the latency from "payload written, stamped, sent" in one process to "payload
//! received and touched" in another, for iceoryx2 (shared memory) with each of the roles' wait
//! strategies (`matching_client::wait`: block, spin, spin-then-block), a Unix domain socket and
//! TCP over loopback, in one run. Ping-pong (the consumer acknowledges each message), so the
//! figures are unloaded per-hop latencies. Both processes read CLOCK_MONOTONIC. The consumer also
//! reports what its waiting cost: its process CPU time over the wall time of its receive loop
//! (core-seconds per second).
//!
//! Writes `ipc-hop.json` (summaries and CDFs) and a latency CDF plot per payload to `--out`
//! (default `out/bench`).
//!
//! `cargo run --release -p matching-bench --bin ipc-hop [-- --quick] [--pin] [--out DIR]`
//! (`--pin`: the producer on the first CPU this process may use, the consumer on the last)

use std::{
    io::{Read, Write},
    net::{TcpListener, TcpStream},
    os::unix::net::{UnixListener, UnixStream},
    path::PathBuf,
    process::{Command, Stdio},
    time::Duration,
};

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use iceoryx2::prelude::CallbackProgression;
use matching_client::{
    monotonic_nanos,
    services::Services,
    wait::{DEFAULT_SPIN, Wait, Waiter, pin_to_cpus, pinned_cpus},
};
use matching_ipc_schema::MessageHeader;
use matching_plot::{LineChart, PALETTE, Series};

const TRANSPORTS: [&str; 5] = [
    "iceoryx2-block",
    "iceoryx2-spin",
    "iceoryx2-spin-then-block",
    "unix-socket",
    "tcp-loopback",
];

/// The wait strategy of an iceoryx2 transport's consumer (the roles' default spin window).
fn strategy(transport: &str) -> Option<Wait> {
    match transport {
        "iceoryx2-block" => Some(Wait::Block),
        "iceoryx2-spin" => Some(Wait::Spin),
        "iceoryx2-spin-then-block" => Some(Wait::SpinThenBlock { spin: DEFAULT_SPIN }),
        _ => None,
    }
}

/// This process's CPU time, seconds.
fn cpu_seconds() -> f64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ProcessCPUTime);
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// (name, bytes, messages).
fn payloads(quick: bool) -> Vec<(&'static str, usize, usize)> {
    let scale = if quick { 10 } else { 1 };
    vec![
        (
            "ActionChunk",
            std::mem::size_of::<matching_ipc_schema::ActionChunk>(),
            5000 / scale,
        ),
        (
            "KeypointGraph",
            std::mem::size_of::<matching_ipc_schema::KeypointGraphHeader>()
                + 21 * std::mem::size_of::<matching_ipc_schema::KeypointFrame>(),
            3000 / scale,
        ),
        ("SceneFrame 0.25 MB", 256 << 10, 2000 / scale),
        ("SceneFrame 1 MB", 1 << 20, 1000 / scale),
        ("SceneFrame 4 MB", 4 << 20, 500 / scale),
        ("SceneFrame 16 MB", 16 << 20, 200 / scale),
    ]
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow::anyhow!("{what}: {e:?}")
}

fn record(
    histogram: &mut Histogram<u64>,
    index: usize,
    messages: usize,
    stamp: u64,
) -> anyhow::Result<()> {
    // The first tenth warms caches and page tables up.
    if index >= messages / 10 {
        histogram.record(monotonic_nanos().saturating_sub(stamp).max(1))?;
    }
    Ok(())
}

/// The consumer's report: the summary, the CDF (ns, fraction at or below) and the CPU its
/// receive loop used per second of wall time.
fn report(histogram: &Histogram<u64>, cores: f64) -> serde_json::Value {
    serde_json::json!({
        "consumer_core_seconds_per_second": cores,
        "n": histogram.len(),
        "p50_ns": histogram.value_at_quantile(0.5),
        "p99_ns": histogram.value_at_quantile(0.99),
        "p999_ns": histogram.value_at_quantile(0.999),
        "max_ns": histogram.max(),
        "cdf_ns": matching_plot::cdf(histogram, 1.0),
    })
}

/// The consumer process: receives `messages` payloads of `bytes`, acknowledges each, prints the
/// latency histogram as JSON.
fn consumer(
    transport: &str,
    bytes: usize,
    messages: usize,
    endpoint: &str,
    cpu: Option<usize>,
) -> anyhow::Result<()> {
    if let Some(cpu) = cpu {
        pin_to_cpus(&[cpu])?;
    }
    let mut histogram = Histogram::<u64>::new(3)?;
    let (wall, cpu_start) = (std::time::Instant::now(), cpu_seconds());
    match strategy(transport) {
        Some(wait) => {
            let services = Services::new(endpoint, "bench-consumer")?;
            let subscriber = services
                .pubsub_slice::<u8, MessageHeader>("data", 2)?
                .subscriber_builder()
                .create()
                .map_err(ipc("subscriber"))?;
            let (_, data_listener) = services.event("data")?;
            let ack = services.notifier("ack")?;
            // The roles' loop: a WaitSet with the inbox's listener, waited on by a Waiter.
            let waitset = iceoryx2::prelude::WaitSetBuilder::new()
                .create::<matching_client::services::Svc>()
                .map_err(ipc("waitset"))?;
            let _guard = waitset
                .attach_notification(&data_listener)
                .map_err(ipc("attach"))?;
            let mut waiter = Waiter::new(wait);
            ack.notify().map_err(ipc("ready"))?;
            let mut received = 0;
            let mut failure = None;
            while received < messages && failure.is_none() {
                let mut drain = || -> anyhow::Result<()> {
                    data_listener.try_wait(|_| {}).map_err(ipc("events"))?;
                    while let Some(sample) = subscriber.receive().map_err(ipc("receive"))? {
                        let payload = sample.payload();
                        std::hint::black_box((payload[0], payload[payload.len() - 1]));
                        record(
                            &mut histogram,
                            received,
                            messages,
                            sample.user_header().capture_stamp_nanos,
                        )?;
                        received += 1;
                        drop(sample);
                        ack.notify().map_err(ipc("ack"))?;
                    }
                    Ok(())
                };
                waiter
                    .wait_and_process_once(&waitset, |_| match drain() {
                        Ok(()) => CallbackProgression::Continue,
                        Err(e) => {
                            failure = Some(e);
                            CallbackProgression::Stop
                        }
                    })
                    .map_err(ipc("waiting"))?;
            }
            if let Some(e) = failure {
                return Err(e);
            }
        }
        None => consume_stream(transport, bytes, messages, endpoint, &mut histogram)?,
    }
    let cores = (cpu_seconds() - cpu_start) / wall.elapsed().as_secs_f64();
    println!("{}", report(&histogram, cores));
    Ok(())
}

/// The socket transports' consumer loop.
fn consume_stream(
    transport: &str,
    bytes: usize,
    messages: usize,
    endpoint: &str,
    histogram: &mut Histogram<u64>,
) -> anyhow::Result<()> {
    match transport {
        "unix-socket" | "tcp-loopback" => {
            let mut stream: Box<dyn ReadWrite> = if transport == "unix-socket" {
                Box::new(UnixStream::connect(endpoint)?)
            } else {
                let s = TcpStream::connect(endpoint)?;
                s.set_nodelay(true)?;
                Box::new(s)
            };
            let mut buffer = vec![0u8; bytes];
            for i in 0..messages {
                let mut stamp = [0u8; 8];
                stream.read_exact(&mut stamp)?;
                stream.read_exact(&mut buffer)?;
                std::hint::black_box((buffer[0], buffer[bytes - 1]));
                record(histogram, i, messages, u64::from_le_bytes(stamp))?;
                stream.write_all(&[1])?;
            }
        }
        other => bail!("unknown transport {other}"),
    }
    Ok(())
}

trait ReadWrite: Read + Write {}
impl<T: Read + Write> ReadWrite for T {}

/// Where producer and consumer run: `--pin`'s CPUs, or anywhere.
#[derive(Debug, Clone, Copy, Default)]
struct Placement {
    producer: Option<usize>,
    consumer: Option<usize>,
}

fn spawn_consumer(
    transport: &str,
    bytes: usize,
    messages: usize,
    endpoint: &str,
    placement: Placement,
) -> anyhow::Result<std::process::Child> {
    let mut command = Command::new(std::env::current_exe()?);
    command.args([
        "--consumer",
        transport,
        &bytes.to_string(),
        &messages.to_string(),
        endpoint,
    ]);
    if let Some(cpu) = placement.consumer {
        command.args(["--consumer-cpu", &cpu.to_string()]);
    }
    Ok(command.stdout(Stdio::piped()).spawn()?)
}

/// The producer side of one measurement; returns the consumer's JSON report.
fn measure(
    transport: &str,
    bytes: usize,
    messages: usize,
    run: usize,
    placement: Placement,
) -> anyhow::Result<String> {
    let mut fill: u8 = 0;
    let child = match strategy(transport) {
        Some(_) => {
            let endpoint = format!("bench-{}-{run}", std::process::id());
            let services = Services::new(&endpoint, "bench-producer")?;
            let publisher = services
                .pubsub_slice::<u8, MessageHeader>("data", 2)?
                .publisher_builder()
                .initial_max_slice_len(bytes)
                .create()
                .map_err(ipc("publisher"))?;
            let data = services.notifier("data")?;
            let (_, ack) = services.event("ack")?;
            let child = spawn_consumer(transport, bytes, messages, &endpoint, placement)?;
            ack.timed_wait(|_| {}, Duration::from_secs(10))
                .map_err(ipc("consumer ready"))?;
            for _ in 0..messages {
                fill = fill.wrapping_add(1);
                let sample = publisher.loan_slice_uninit(bytes).map_err(ipc("loan"))?;
                let mut sample = sample.write_from_fn(|_| fill);
                sample.user_header_mut().capture_stamp_nanos = monotonic_nanos();
                sample.send().map_err(ipc("send"))?;
                data.notify().map_err(ipc("notify"))?;
                ack.timed_wait(|_| {}, Duration::from_secs(5))
                    .map_err(ipc("ack"))?;
            }
            child
        }
        None => {
            let mut buffer = vec![0u8; bytes];
            let (child, mut stream): (_, Box<dyn ReadWrite>) = if transport == "unix-socket" {
                let path = std::env::temp_dir()
                    .join(format!("matchingd-bench-{}-{run}.sock", std::process::id()));
                let _ = std::fs::remove_file(&path);
                let listener = UnixListener::bind(&path)?;
                let endpoint = path.display().to_string();
                let child = spawn_consumer(transport, bytes, messages, &endpoint, placement)?;
                let (s, _) = listener.accept()?;
                let _ = std::fs::remove_file(&path);
                (child, Box::new(s))
            } else {
                let listener = TcpListener::bind("127.0.0.1:0")?;
                let child = spawn_consumer(
                    transport,
                    bytes,
                    messages,
                    &listener.local_addr()?.to_string(),
                    placement,
                )?;
                let (s, _) = listener.accept()?;
                s.set_nodelay(true)?;
                (child, Box::new(s))
            };
            for _ in 0..messages {
                fill = fill.wrapping_add(1);
                buffer.iter_mut().for_each(|b| *b = fill);
                stream.write_all(&monotonic_nanos().to_le_bytes())?;
                stream.write_all(&buffer)?;
                let mut ack = [0u8; 1];
                stream.read_exact(&mut ack)?;
            }
            child
        }
    };
    let output = child.wait_with_output()?;
    if !output.status.success() {
        bail!("the {transport} consumer failed: {}", output.status);
    }
    Ok(String::from_utf8(output.stdout)?.trim().to_string())
}

/// The hop latency CDFs of the transports for one payload (µs, log scale).
fn cdf_chart(name: &str, line: &serde_json::Map<String, serde_json::Value>) -> LineChart {
    let series = TRANSPORTS
        .iter()
        .zip(PALETTE)
        .map(|(t, colour)| {
            let points = line[*t]["cdf_ns"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| Some((p[0].as_f64()? / 1e3, p[1].as_f64()?)))
                        .collect()
                })
                .unwrap_or_default();
            Series::new(t, colour, points)
        })
        .collect();
    LineChart::latency_cdf(&format!("one hop: {name}"), "latency (µs)", series)
}

/// One IPC hop, iceoryx2 with each wait strategy beside a Unix socket and TCP over loopback.
#[derive(clap::Parser)]
struct Args {
    /// Fewer messages per payload.
    #[arg(long)]
    quick: bool,
    /// The producer on the first CPU this process may run on, the consumer on the last.
    #[arg(long)]
    pin: bool,
    /// Where the JSON and the plots go.
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// The consumer process this benchmark starts (transport, bytes, messages, endpoint).
    #[arg(long, hide = true, num_args = 4)]
    consumer: Option<Vec<String>>,
    /// The CPU the consumer process pins itself to.
    #[arg(long, hide = true)]
    consumer_cpu: Option<usize>,
}

fn main() -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let Args {
        quick,
        pin,
        out,
        consumer: consumer_args,
        consumer_cpu,
    } = clap::Parser::parse();
    if let Some(c) = consumer_args {
        let (bytes, messages) = (
            c[1].parse().context("consumer bytes")?,
            c[2].parse().context("consumer messages")?,
        );
        return consumer(&c[0], bytes, messages, &c[3], consumer_cpu);
    }
    let placement = if pin {
        let cpus = pinned_cpus()?;
        let placement = Placement {
            producer: cpus.first().copied(),
            consumer: cpus.last().copied(),
        };
        if let Some(cpu) = placement.producer {
            pin_to_cpus(&[cpu])?;
        }
        placement
    } else {
        Placement::default()
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut rows = Vec::new();
    let mut run = 0;
    for (name, bytes, messages) in payloads(quick) {
        let mut line = serde_json::Map::new();
        line.insert("payload".into(), name.into());
        line.insert("bytes".into(), bytes.into());
        for transport in TRANSPORTS {
            run += 1;
            let json: serde_json::Value = serde_json::from_str(
                &measure(transport, bytes, messages, run, placement)
                    .with_context(|| format!("{transport} {name}"))?,
            )?;
            line.insert(transport.into(), json);
        }
        let p99 =
            |line: &serde_json::Map<_, _>, t: &str| line[t]["p99_ns"].as_f64().unwrap_or(f64::NAN);
        let mut summary = format!("{name:>20} ({bytes:>8} B):");
        for transport in &TRANSPORTS[..3] {
            let strategy = transport.trim_start_matches("iceoryx2-");
            let (uds, tcp) = (
                p99(&line, "unix-socket") / p99(&line, transport),
                p99(&line, "tcp-loopback") / p99(&line, transport),
            );
            line.insert(
                format!("p99_ratio_unix_socket_over_{transport}"),
                uds.into(),
            );
            line.insert(format!("p99_ratio_tcp_over_{transport}"), tcp.into());
            summary += &format!(
                " {strategy} p99 {:>7} ns ({uds:.1}x unix, {:.2} cores) |",
                line[*transport]["p99_ns"],
                line[*transport]["consumer_core_seconds_per_second"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
            );
        }
        eprintln!("{summary} unix p99 {:>8} ns", line["unix-socket"]["p99_ns"]);
        let plot = out.join(format!(
            "ipc-hop-{}.svg",
            name.to_lowercase().replace([' ', '.'], "-")
        ));
        cdf_chart(name, &line)
            .draw(480, 300)?
            .write(&plot)
            .with_context(|| format!("writing {}", plot.display()))?;
        line.insert("plot".into(), plot.display().to_string().into());
        rows.push(serde_json::Value::Object(line));
    }
    let json = serde_json::to_string_pretty(&serde_json::json!({
        "benchmark": "ipc-hop",
        "spin_then_block_spin_us": DEFAULT_SPIN.as_micros() as u64,
        "pinned": placement.consumer.map(|c| serde_json::json!({
            "producer_cpu": placement.producer, "consumer_cpu": c,
        })),
        "results": rows,
    }))?;
    let file = out.join("ipc-hop.json");
    std::fs::write(&file, &json).with_context(|| format!("writing {}", file.display()))?;
    eprintln!("wrote {} and a CDF plot per payload", file.display());
    Ok(())
}
