//! `mlcd bench latency`: the transport's own floor next to what the swarm achieves.
//!
//! In one invocation:
//! 1. the raw iceoryx2 hop: this process publishes a timestamped [`ProbeMsg`] and notifies an
//!    echo process (`mlcd node probe`), which wakes on its WaitSet, records the one-way
//!    latency (`CLOCK_MONOTONIC`, comparable across processes) and answers the same way —
//!    at the swarm's planner rate, event-driven and busy-polling;
//! 2. the swarm (`mlcd run --clock realtime` at that rate) in process and thread mode,
//!    event-driven and polling: per-layer, per-hop and end-to-end latency.
//!
//! Prints a table and writes `bench-latency.json`.

use crate::cli::{BenchCommand, BenchLatencyArgs};
use crate::error::{CliError, CmdResult};
use crate::launch::namespace::{self, Namespace};
use crate::launch::nodes::Mode;
use crate::output::bench::{BenchLatencyReport, RawHop, SwarmLatency};
use crate::output::summary::{LatencyUs, RtSummary};
use anyhow::anyhow;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{self, Profile, StopFlag, Svc, Woke};
use mlcd_agents::{Clock, RunSpec, Topology};
use mlcd_common::naming::topics;
use mlcd_common::wire::{monotonic_ns, ProbeMsg};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// Runs `mlcd bench …`.
pub fn run(cmd: &BenchCommand) -> CmdResult {
    match cmd {
        BenchCommand::Latency(a) => latency(a),
        BenchCommand::Sim(a) => super::bench_sim::run(a),
        BenchCommand::Faults(a) => super::bench_faults::run(a),
        BenchCommand::Scale(a) => super::bench_scale::run(a),
        #[cfg(feature = "hosts")]
        BenchCommand::Zenoh(a) => super::bench_zenoh::run(a),
    }
}

fn fail(what: &str) -> impl FnOnce(String) -> CliError + '_ {
    move |e| CliError::failed(anyhow!("{what}: {e}"))
}

fn dbg<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> CliError {
    move |e| CliError::failed(anyhow!("{what}: {e:?}"))
}

struct ProbePorts {
    publisher: Publisher<Svc, ProbeMsg, ()>,
    notifier: Notifier<Svc>,
    subscriber: Subscriber<Svc, ProbeMsg, ()>,
    listener: Listener<Svc>,
}

/// Opens the probe ports: send on `probe/tx`, receive on `probe/rx`.
fn probe_ports(node: &Node<Svc>, tx: u32, rx: u32, create: bool) -> Result<ProbePorts, CliError> {
    let ps = |n: u32| {
        let b = node.service_builder(&topics::probe(n)).publish_subscribe::<ProbeMsg>();
        if create {
            b.max_publishers(2).max_subscribers(2).subscriber_max_buffer_size(4).create().map_err(dbg("create probe"))
        } else {
            b.open().map_err(dbg("open probe"))
        }
    };
    let ev = |n: u32| {
        let b = node.service_builder(&topics::probe(n)).event();
        if create {
            b.max_listeners(2).max_notifiers(2).create().map_err(dbg("create probe event"))
        } else {
            b.open().map_err(dbg("open probe event"))
        }
    };
    let (ptx, prx, etx, erx) = (ps(tx)?, ps(rx)?, ev(tx)?, ev(rx)?);
    Ok(ProbePorts {
        publisher: ptx.publisher_builder().create().map_err(dbg("probe publisher"))?,
        notifier: etx.notifier_builder().create().map_err(dbg("probe notifier"))?,
        subscriber: prx.subscriber_builder().buffer_size(4).create().map_err(dbg("probe subscriber"))?,
        listener: erx.listener_builder().create().map_err(dbg("probe listener"))?,
    })
}

/// The echo side of the raw hop (`mlcd node probe 0`): answers every ping with a pong that
/// carries the ping's one-way latency, until the pinger sends `seq = u64::MAX`.
pub fn probe_node(spec: &RunSpec, _role: u32) -> CmdResult {
    let stop = StopFlag::new();
    let node = ipc::create_node(spec, mlcd_agents::NodeKind::Agent(0), &stop).map_err(CliError::failed)?;
    let ports = probe_ports(&node, 1, 0, false)?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(dbg("WaitSet"))?;
    let _g = ws.attach_notification(&ports.listener).map_err(dbg("WaitSet"))?;
    let _i = ws.attach_interval(ipc::SAFETY_INTERVAL).map_err(dbg("WaitSet"))?;
    let mut prof = Profile::default();
    // Ready: answer a first pong with seq 0 announce.
    ports.publisher.send_copy(ProbeMsg::default()).map_err(dbg("probe send"))?;
    ports.notifier.notify().map_err(dbg("probe notify"))?;
    loop {
        if ipc::wait_watching(&node, &ws, spec.poll, None, &stop, &mut prof, |_| false).map_err(CliError::failed)?.0
            == Woke::Terminate
        {
            break;
        }
        let _ = ports.listener.try_wait(|_| {});
        while let Some(s) = ports.subscriber.receive().map_err(dbg("probe receive"))? {
            let now = monotonic_ns();
            let m = *s.payload();
            drop(s);
            if m.seq == u64::MAX {
                return Ok(crate::exit_codes::SUCCESS);
            }
            let mut pong = m;
            pong.pad[0] = now.saturating_sub(m.sent_ns);
            ports.publisher.send_copy(pong).map_err(dbg("probe send"))?;
            if !spec.poll {
                ports.notifier.notify().map_err(dbg("probe notify"))?;
            }
        }
    }
    Ok(crate::exit_codes::SUCCESS)
}

/// The raw one-hop measurement: `samples` pings at `rate_hz`, event-driven or polling.
fn raw_hop(
    sc: &mlcd_common::scenario::Scenario,
    f: &mlcd_common::formation::Formation,
    rate_hz: f64,
    samples: u64,
    poll: bool,
    out: &Path,
) -> Result<RawHop, CliError> {
    let nsp = Namespace::create().map_err(CliError::failed)?;
    let topo = Topology::new(f);
    let (limits, cfg) = super::run::configure(&nsp, sc, f, &topo, 1)?;
    let spec = RunSpec {
        scenario: sc.clone(),
        namespace: nsp.ns.clone(),
        limits,
        clock: Clock::Realtime,
        poll,
        ticks: samples,
        window: 1,
        batch: 1,
        out: out.to_path_buf(),
        policy: Default::default(),
        probe: false,
        rt: None,
        replay: None,
    };
    let spec_file = RunSpec::file(&nsp.ns);
    spec.write(&spec_file).map_err(CliError::failed)?;
    nsp.ns.install_global().map_err(CliError::failed)?;
    let result = (|| {
        let name = NodeName::new("bench").map_err(dbg("node name"))?;
        let node = NodeBuilder::new().name(&name).config(&cfg).create::<Svc>().map_err(dbg("bench node"))?;
        let ports = probe_ports(&node, 0, 1, true)?;
        let exe = std::env::current_exe().map_err(|e| CliError::failed(anyhow!("current_exe: {e}")))?;
        let mut cmd = Command::new(exe);
        cmd.arg("node").arg("--spec").arg(&spec_file).args(["probe", "0"]);
        cmd.stdin(Stdio::null()).stdout(Stdio::null());
        // SAFETY: prctl is async-signal-safe.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0);
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|e| CliError::failed(anyhow!("start the echo process: {e}")))?;
        let ws = WaitSetBuilder::new().create::<Svc>().map_err(dbg("WaitSet"))?;
        let _g = ws.attach_notification(&ports.listener).map_err(dbg("WaitSet"))?;
        let stop = StopFlag::new();
        let mut prof = Profile::default();
        // Wait for the echo's hello (its ports exist).
        let t0 = std::time::Instant::now();
        let mut hello = false;
        while !hello {
            let timeout = Some(Duration::from_millis(100));
            if ipc::wait_watching(&node, &ws, false, timeout, &stop, &mut prof, |_| false).map_err(CliError::failed)?.0
                == Woke::Terminate
            {
                break;
            }
            let _ = ports.listener.try_wait(|_| {});
            hello = ports.subscriber.receive().map_err(dbg("probe receive"))?.is_some();
            if t0.elapsed() > Duration::from_secs(60) || child.try_wait().ok().flatten().is_some() {
                let _ = child.kill();
                let _ = child.wait();
                return Err(CliError::failed(anyhow!("the echo process did not come up")));
            }
        }
        let (mut one_way, mut round) = (crate::latency::ns_histogram(), crate::latency::ns_histogram());
        let period = (1e9 / rate_hz) as u64;
        let start = monotonic_ns() + period;
        for seq in 1..=samples {
            let due = start + seq * period;
            std::thread::sleep(Duration::from_nanos(due.saturating_sub(monotonic_ns())));
            let sent = monotonic_ns();
            ports.publisher.send_copy(ProbeMsg { seq, sent_ns: sent, pad: [0; 18] }).map_err(dbg("probe send"))?;
            if !poll {
                ports.notifier.notify().map_err(dbg("probe notify"))?;
            }
            let mut got = false;
            while !got {
                if ipc::wait_watching(&node, &ws, poll, Some(Duration::from_secs(1)), &stop, &mut prof, |_| false)
                    .map_err(CliError::failed)?
                    .0
                    == Woke::Terminate
                {
                    return Err(CliError::failed(anyhow!("interrupted")));
                }
                let _ = ports.listener.try_wait(|_| {});
                while let Some(s) = ports.subscriber.receive().map_err(dbg("probe receive"))? {
                    if s.payload().seq == seq {
                        let now = monotonic_ns();
                        let _ = one_way.record(s.payload().pad[0].max(1));
                        let _ = round.record(now.saturating_sub(sent).max(1));
                        got = true;
                    }
                }
                if child.try_wait().ok().flatten().is_some() {
                    return Err(CliError::failed(anyhow!("the echo process died")));
                }
            }
        }
        let _ = ports.publisher.send_copy(ProbeMsg { seq: u64::MAX, sent_ns: 0, pad: [0; 18] });
        let _ = ports.notifier.notify();
        let _ = child.wait();
        Ok(RawHop {
            one_way_us: crate::latency::us_stats(&one_way),
            round_trip_us: crate::latency::us_stats(&round),
            rate_hz,
            poll,
        })
    })();
    nsp.remove();
    result
}

fn latency(a: &BenchLatencyArgs) -> CmdResult {
    if let Some(hosts) = &a.hosts {
        #[cfg(feature = "hosts")]
        return super::bench_latency_hosts::run(a, hosts);
        #[cfg(not(feature = "hosts"))]
        return Err(CliError::bad(anyhow!(
            "--hosts {}: this mlcd was built without the `hosts` feature (zenoh)",
            hosts.display()
        )));
    }
    super::set_rt_priority(a.rt.rt_priority)?;
    let (mut sc, _) = super::load_scenario(&a.scenario, Some(a.duration))?;
    if !a.rate.is_finite() || a.rate <= 0.0 {
        return Err(CliError::bad(anyhow!("--rate must be a positive number of Hz, got {}", a.rate)));
    }
    sc.planner.rate_hz = a.rate;
    if sc.vehicle.step * a.rate > 1.0 {
        sc.vehicle.step = 1.0 / a.rate;
    }
    sc.validate()?;
    let f = mlcd_common::formation::Formation::new(&sc)?;
    super::create_out_dir(&a.out)?;
    let _ = namespace::clean_stale(&mlcd_common::naming::RunNamespace::base_dir());
    let polls: &[bool] = if a.no_poll { &[false] } else { &[false, true] };
    let mut raw = Vec::new();
    for &poll in polls {
        eprintln!("mlcd bench: raw iceoryx2 hop at {} Hz, {}", a.rate, if poll { "polling" } else { "event-driven" });
        raw.push(raw_hop(&sc, &f, a.rate, a.samples, poll, &a.out)?);
    }
    let mut swarms = Vec::new();
    for mode in [Mode::Process, Mode::Thread] {
        for &poll in polls {
            let label = format!("{}-{}", mode.name(), if poll { "poll" } else { "event" });
            eprintln!("mlcd bench: swarm {label}, realtime at {} Hz for {} s", a.rate, a.duration);
            let opts = super::run::RunOptions {
                mode,
                clock: Clock::Realtime,
                poll,
                out: a.out.join(&label),
                log_hz: sc.runtime.log_hz,
                progress: false,
                recording: crate::recording::RecordingOptions::off(),
                replay: None,
                hosts: None,
                faults: Default::default(),
                probe: true,
                rt: a.rt.sched(),
            };
            let o = super::run::run_swarm(&sc, &f, &opts)?;
            let Some(swarm) = o.summary.swarm else {
                return Err(CliError::failed(anyhow!("the swarm run {label} wrote no latency")));
            };
            let lat = swarm.latency_us;
            let raw_p50 = lat.raw_hop.and_then(|r| r.p50);
            // The target of issue 4: each layer's hop p50 over the raw hop p50 of the same run.
            let ratios = (1..=f.n_layers)
                .map(|l| {
                    let hop = lat.hop.get(&l.to_string()).and_then(|h| h.p50);
                    let r = match (hop, raw_p50) {
                        (Some(h), Some(r)) if r > 0.0 => Some(h / r),
                        _ => None,
                    };
                    (l.to_string(), r)
                })
                .collect();
            let runtime = o.summary.runtime.as_ref().and_then(|r| r.swarm());
            swarms.push(SwarmLatency {
                label,
                hop_p50_over_raw_p50: ratios,
                mode: mode.name().to_string(),
                poll,
                latency_us: lat,
                stale_inputs: runtime.map_or(0, |r| r.stale_inputs),
                profile: runtime.map(|r| r.profile.clone()).unwrap_or_default(),
                ticks: o.ticks,
            });
        }
    }
    let report = BenchLatencyReport {
        scenario: sc.scenario.name.clone(),
        agents: f.len(),
        layers: f.n_layers,
        rate_hz: a.rate,
        duration_s: a.duration,
        rt: a.rt.sched().map(|r| RtSummary { base: r.base, order: r.order.name().to_string() }),
        raw_hop: raw,
        swarm: swarms,
        cpus: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    };
    crate::output::write_json(&a.out, "bench-latency.json", &report)
        .map_err(|e| fail("write bench-latency.json")(e.to_string()))?;
    print_table(&report);
    Ok(crate::exit_codes::SUCCESS)
}

fn print_table(r: &BenchLatencyReport) {
    let three = |l: Option<&LatencyUs>| {
        let g = |x: Option<f64>| x.map(|x| format!("{x:.0}")).unwrap_or_else(|| "-".into());
        match l {
            Some(l) => format!("{} / {} / {}", g(l.p50), g(l.p99), g(l.p999)),
            None => "- / - / -".into(),
        }
    };
    let layers = r.layers.max(1);
    let mut cols = vec!["raw hop (same run)".to_string()];
    cols.extend((1..=layers).map(|l| format!("hop layer {l}")));
    cols.extend([format!("layer {layers} published"), "end to end".to_string()]);
    println!("latency at {} Hz, {} agents (µs; p50 / p99 / p99.9)", r.rate_hz, r.agents);
    print!("{:<22}", "");
    for c in &cols {
        print!(" {c:>20}");
    }
    println!();
    for h in &r.raw_hop {
        let name = if h.poll { "raw hop, polling" } else { "raw hop, event" };
        println!("{:<22} {:>20}", name, three(Some(&h.one_way_us)));
    }
    for s in &r.swarm {
        let l = &s.latency_us;
        print!("{:<22}", format!("swarm {}", s.label));
        print!(" {:>20}", three(l.raw_hop.as_ref()));
        for k in 1..=layers {
            print!(" {:>20}", three(l.hop.get(&k.to_string())));
        }
        print!(" {:>20}", three(l.layers.get(&layers.to_string())));
        print!(" {:>20}", three(Some(&l.end_to_end)));
        println!();
    }
    println!("per-hop p50 / raw hop p50 of the same run (target ≤ 2):");
    for s in &r.swarm {
        let ratios: Vec<String> = (1..=layers)
            .map(|l| {
                s.hop_p50_over_raw_p50
                    .get(&l.to_string())
                    .copied()
                    .flatten()
                    .map_or_else(|| "-".into(), |x| format!("layer {l} {x:.2}"))
            })
            .collect();
        println!("  {:<20} {}", s.label, ratios.join("  "));
    }
}
