//! `tandem fly`: an exported policy flying two aircraft over MAVLink.
//!
//! `link` is the MAVLink/UDP edge, `estimate` turns telemetry into the
//! target-centric state, `runtime` decides (policy, hold, fallback); this
//! file is the loop: receive until the next tick, decide every Ts, send
//! each aircraft its SET_ATTITUDE_TARGET (re-sent at `--resend-hz`), log
//! every decision as a JSON line.

mod estimate;
mod link;
mod runtime;

use crate::cli::FlyArgs;
use anyhow::{bail, Context, Result};
use link::{Link, SetpointStyle};
use runtime::{Mode, Params, Runtime};
use serde_json::json;
use std::io::Write;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tandem::deploy::{Deployed, Loaded};
use tandem::strategy::standoff::StandoffStrategy;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is
    // async-signal-safe; signal() has no other preconditions.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// Checks a numeric flag against its range, naming it.
fn check(flag: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<f64> {
    if !(v.is_finite() && v >= lo && v <= hi) {
        bail!("{flag} = {v} must lie in [{lo}, {hi}] {unit}");
    }
    Ok(v)
}

/// p-th percentile (nearest rank) of sorted values.
fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn run(args: &FlyArgs) -> Result<()> {
    // The log is created (truncating) only once the link is up: refuse a
    // special file first, so a FIFO cannot block and a symlink's target
    // is never truncated.
    crate::output::check_output(&args.log, "--log")?;
    check("--stale-s", args.stale_s, 0.01, 60.0, "s")?;
    check("--hold-s", args.hold_s, 0.0, 600.0, "s")?;
    check("--roll-tolerance-deg", args.roll_tolerance_deg, 0.0, 90.0, "deg")?;
    check("--alt-tolerance-m", args.alt_tolerance_m, 0.0, 10_000.0, "m")?;
    let pitch = check("--pitch-deg", args.pitch_deg, -45.0, 45.0, "deg")?;
    let thrust = args
        .thrust
        .map(|f| check("--thrust", f, 0.0, 1.0, "(normalised)"))
        .transpose()?;
    let resend_hz = check("--resend-hz", args.resend_hz, 0.1, 100.0, "Hz")?;
    let max_wait_s = check("--max-wait-s", args.max_wait_s, 0.0, 60.0, "s")?;
    let scale = check("--time-scale", args.time_scale, 0.01, 1000.0, "x real time")?;
    let duration = args
        .duration_s
        .map(|d| check("--duration-s", d, 0.0, 1e9, "s"))
        .transpose()?;

    let shown = || format!("--policy {}", args.policy.display());
    let loaded = tandem::deploy::read_file(&args.policy, args.accept_unchecked_policy).with_context(shown)?;
    let given = args.source.config.is_some() || args.source.preset.is_some();
    // The config must be the one the policy was trained with: it gives Ts,
    // the altitudes and the standoff fallback. A bundle carries it; a
    // `.tdp` carries Q_0 alone, so its config comes from the flags.
    let hash_of = |cfg: &tandem::Config, library: &str| {
        tandem::rmc::policy::config_hash(&cfg.with_library_content(library))
    };
    let (cfg, controller, what) = match loaded {
        Loaded::Bundle(b) => {
            if given {
                let hash = hash_of(
                    &super::resolve_config(&args.source)?,
                    &b.provenance.roll_library_hash,
                );
                if hash != b.provenance.config_hash {
                    bail!(
                        "--config/--preset: config hash {hash} is not the bundle's ({}): the bundle carries its own config, leave the flag out",
                        b.provenance.config_hash
                    );
                }
            }
            let c = Deployed::from_bundle(&b).with_context(shown)?;
            (
                b.config.clone(),
                c,
                format!("{} bundle, base {}", b.kind(), b.base_digest),
            )
        }
        Loaded::Policy(d) => {
            let cfg = super::resolve_config(&args.source)?;
            let hash = hash_of(&cfg, &d.provenance.roll_library_hash);
            if hash != d.provenance.config_hash {
                bail!(
                    "--config/--preset: config hash {hash} is not the policy's ({}): give the config it was trained with (`tandem config show` of its job), or fly a bundle (`tandem policy export`), which carries it",
                    d.provenance.config_hash
                );
            }
            let c = Deployed::from_policy(&d).with_context(shown)?;
            (cfg, c, format!("policy {}", d.policy_digest))
        }
    };
    let rolls = controller.rolls().clone();
    let controller_kind = controller.kind().to_string();
    let fallback_roll = match args.fallback_roll_deg {
        Some(deg) => rolls.index_of_deg(deg).with_context(|| {
            format!(
                "--fallback-roll-deg {deg} is not in the roll set {:?}",
                rolls.degrees()
            )
        })?,
        None => (0..rolls.len() as u8)
            .find(|&i| rolls.deg(i) > 0.0)
            .unwrap_or_else(|| rolls.zero()),
    };
    let sysids = [args.uav1_sysid, args.uav2_sysid, args.target_sysid];
    let all = [
        args.uav1_sysid,
        args.uav2_sysid,
        args.target_sysid,
        args.own_sysid,
    ];
    for (i, a) in all.iter().enumerate() {
        if all[..i].contains(a) {
            bail!("--uav1-sysid, --uav2-sysid, --target-sysid and --own-sysid must differ (system id {a} is used twice)");
        }
    }
    let configured: [Option<SocketAddr>; 2] = [
        args.uav1_addr
            .as_deref()
            .map(|a| link::resolve(a, "--uav1-addr"))
            .transpose()?,
        args.uav2_addr
            .as_deref()
            .map(|a| link::resolve(a, "--uav2-addr"))
            .transpose()?,
    ];
    let ts = cfg.timing.ts;
    if max_wait_s >= ts {
        bail!("--max-wait-s = {max_wait_s} must be shorter than the policy's period timing.ts = {ts} s");
    }
    // Flight milliseconds, like every duration here: the wall budget is
    // scaled with the clock.
    let budget_ms = check(
        "--decision-budget-ms",
        args.decision_budget_ms,
        0.0,
        ts * 1e3,
        "ms (at most Ts)",
    )?;
    let wall_budget = Duration::from_secs_f64(budget_ms / 1e3 / scale);
    let budget = Some(wall_budget);
    let mut rt = Runtime::new(
        controller,
        StandoffStrategy::new(&cfg),
        Params {
            stale_s: args.stale_s,
            hold_s: args.hold_s,
            roll_tolerance_deg: args.roll_tolerance_deg,
            alt_tolerance_m: args.alt_tolerance_m,
            fallback_roll,
            strict: args.strict,
            altitudes: cfg.uav.altitudes,
            sysids,
            origin: args.origin,
            budget,
            follow_margin_deg: check("--follow-margin-deg", args.follow_margin_deg, 1.0, 180.0, "deg")?,
            follow_periods: args.follow_periods,
            level_s: check("--level-s", args.level_s, 0.0, 600.0, "s")?,
            domain_margin_m: check("--domain-margin-m", args.domain_margin_m, 0.0, 1e6, "m")?,
            airspeed: cfg.uav.airspeed_mean,
        },
    );
    let style = SetpointStyle {
        pitch_rad: pitch.to_radians(),
        thrust: thrust.map(|t| t as f32),
        target_component: args.uav_compid,
    };

    let mut link = Link::bind(&args.listen, args.own_sysid)?;
    let log_file = std::fs::File::create(&args.log)
        .with_context(|| format!("--log {}: cannot create", args.log.display()))?;
    let mut log = std::io::BufWriter::new(log_file);
    install_signal_handlers();
    // Tests start us on port 0 and read the port from this line.
    eprintln!(
        "listening on {} ({what}, Ts {ts} s, time scale {scale})",
        link.local_addr()?
    );

    let start = Instant::now();
    let unix0 = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    let flight_t = |at: Instant| at.saturating_duration_since(start).as_secs_f64() * scale;
    let period = Duration::from_secs_f64(ts / scale);
    let resend = Duration::from_secs_f64(1.0 / resend_hz);
    let max_wait = Duration::from_secs_f64(max_wait_s / scale);
    let end = duration.map(|d| start + Duration::from_secs_f64(d / scale));
    let mut next_tick = start + period;
    let mut next_resend = start + resend;
    let mut next_heartbeat = start;
    let mut learned: [Option<SocketAddr>; 2] = [None; 2];
    // The setpoints now in force, with their decision's time_boot_ms.
    let mut current: Option<([u8; 2], u32)> = None;
    let mut latencies = Vec::new();
    let mut computes = Vec::new();
    // Rollout's scoring time per decision (ms) and the decisions past the budget.
    let mut scoring = Vec::new();
    let mut overruns = 0u64;
    let mut modes = [0u64; 4];
    let mut missed_ticks = 0u64;
    let mut send_errors = 0u64;
    let mut alarms = 0u64;
    let mut invalid_shown = 0;

    // Each setpoint carries the aircraft's yaw now (the type mask has no
    // yaw-only bit, so the quaternion's yaw must be current); an aircraft
    // handed back after a roll-following fault gets none.
    let send_setpoints = |link: &mut Link,
                          rt: &Runtime,
                          t: f64,
                          learned: &[Option<SocketAddr>; 2],
                          cmd: &([u8; 2], u32),
                          errors: &mut u64| {
        for j in 0..2 {
            let Some(to) = configured[j].or(learned[j]) else {
                continue;
            };
            if rt.handed_back(j, t) {
                continue;
            }
            let m = link::set_attitude_target(
                &style,
                sysids[j],
                cmd.1,
                rolls.rad(cmd.0[j]),
                rt.yaw_now(j, t).unwrap_or(0.0),
            );
            if link.send(to, &m).is_err() {
                *errors += 1;
            }
        }
    };

    // A tick arms the decision; it fires once every source has sent a new
    // position fix since (the freshest state, and the latency is then our
    // own processing), or `max_wait` after the tick with what there is.
    let mut armed: Option<(Instant, [bool; 3])> = None;
    loop {
        let now = Instant::now();
        if STOP.load(Ordering::SeqCst) || end.is_some_and(|e| now >= e) {
            break;
        }
        if armed.is_none() && now >= next_tick {
            armed = Some((now, [false; 3]));
            next_tick += period;
            while next_tick <= now {
                next_tick += period;
                missed_ticks += 1;
            }
        }
        if let Some((at, seen)) = armed.filter(|(at, seen)| seen.iter().all(|&s| s) || now >= *at + max_wait)
        {
            armed = None;
            let t0 = Instant::now();
            let d = rt.decide(flight_t(t0));
            // The setpoint's time: ours (ms since start), never the senders'.
            let boot_ms = t0.saturating_duration_since(start).as_millis() as u32;
            if let Some(a) = d.action {
                let cmd = (a, boot_ms);
                send_setpoints(&mut link, &rt, d.t, &learned, &cmd, &mut send_errors);
                current = Some(cmd);
                next_resend = Instant::now() + resend;
            }
            let sent = Instant::now();
            let latency = d.newest_arrival.map(|a| ms(sent.saturating_duration_since(a)));
            let compute = ms(sent.saturating_duration_since(t0));
            if d.mode == Mode::Policy {
                latencies.extend(latency);
                computes.push(compute);
                if let Some(t) = d.scoring {
                    scoring.push(ms(t));
                    overruns += u64::from(t > wall_budget);
                }
            }
            modes[d.mode as usize] += 1;
            for w in &d.new_warnings {
                eprintln!("warning: {w}");
            }
            for a in &d.alarms {
                eprintln!("ALARM: {a}");
                alarms += 1;
                // To both aircraft (ground stations show it from either).
                let text = link::statustext(&format!("tandem: {a}"));
                for to in configured.iter().zip(learned).filter_map(|(c, l)| c.or(l)) {
                    if link.send(to, &text).is_err() {
                        send_errors += 1;
                    }
                }
            }
            let mut rec = d.to_json(&rolls);
            rec["unix_time"] = json!(unix0 + sent.saturating_duration_since(start).as_secs_f64());
            rec["time_boot_ms"] = json!(boot_ms);
            rec["latency_ms"] = json!(latency);
            rec["compute_ms"] = json!(compute);
            rec["waited_ms"] = json!(ms(t0.saturating_duration_since(at)));
            rec["fresh_since_tick"] = json!(seen);
            rec["garbage_datagrams"] = json!(rt.counters.garbage_datagrams);
            rec["invalid_messages"] = json!(rt.counters.invalid_messages);
            writeln!(log, "{rec}").context("writing --log")?;
            // Each line is on disk before the next decision: a crash loses
            // nothing the replay needs.
            log.flush().context("writing --log")?;
        }
        let now = Instant::now();
        if now >= next_resend {
            if let Some(cmd) = &current {
                send_setpoints(&mut link, &rt, flight_t(now), &learned, cmd, &mut send_errors);
            }
            next_resend = now + resend;
        }
        if now >= next_heartbeat {
            for to in configured.iter().zip(learned).filter_map(|(c, l)| c.or(l)) {
                if link.send(to, &link::heartbeat()).is_err() {
                    send_errors += 1;
                }
            }
            next_heartbeat = now + Duration::from_secs(1);
        }
        let mut wake = next_resend.min(next_heartbeat);
        wake = match armed {
            Some((at, _)) => wake.min(at + max_wait),
            None => wake.min(next_tick),
        };
        if let Some(e) = end {
            wake = wake.min(e);
        }
        // Short waits keep SIGINT responsive whatever the period.
        let wait = wake
            .saturating_duration_since(now)
            .min(Duration::from_millis(100));
        let Some((bytes, from)) = link.recv(wait)? else {
            continue;
        };
        let arrival = Instant::now();
        let parsed = link::parse_datagram(bytes);
        let c = &mut rt.counters;
        c.garbage_datagrams += u64::from(parsed.garbage);
        c.other_messages += parsed.other as u64;
        c.invalid_messages += parsed.invalid.len() as u64;
        for e in &parsed.invalid {
            // The first few name the field; the log counts the rest.
            if invalid_shown < 5 {
                eprintln!("warning: ignored a message from {from}: {e}");
                invalid_shown += 1;
            }
        }
        let t = flight_t(arrival);
        for tel in parsed.telemetry {
            if let Some(j @ (0 | 1)) = rt.source_of(tel.sysid()) {
                learned[j] = Some(from);
            }
            if let (Some(src), Some((_, seen))) = (rt.observe(t, arrival, tel), armed.as_mut()) {
                seen[src] = true;
            }
        }
    }

    latencies.sort_by(f64::total_cmp);
    computes.sort_by(f64::total_cmp);
    scoring.sort_by(f64::total_cmp);
    let c = rt.counters;
    let summary = json!({
        "summary": true,
        "decisions": {"wait": modes[0], "policy": modes[1], "hold": modes[2], "fallback": modes[3]},
        "latency_ms": {"p50": percentile(&latencies, 50.0), "p99": percentile(&latencies, 99.0), "n": latencies.len()},
        "compute_ms": {"p50": percentile(&computes, 50.0), "p99": percentile(&computes, 99.0)},
        "controller": controller_kind,
        "scoring_ms": {"p50": percentile(&scoring, 50.0), "p99": percentile(&scoring, 99.0), "max": scoring.last(), "budget": budget_ms, "overruns": overruns},
        "garbage_datagrams": c.garbage_datagrams,
        "invalid_messages": c.invalid_messages,
        "other_messages": c.other_messages,
        "foreign_messages": c.foreign_messages,
        "repeated_fixes": c.repeated_fixes,
        "used_messages": c.used_messages,
        "missed_ticks": missed_ticks,
        "send_errors": send_errors,
        "alarms": alarms,
        "origin": rt.origin().map(|o| o.lat_lon()),
    });
    writeln!(log, "{summary}").context("writing --log")?;
    log.flush().context("writing --log")?;
    let f = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.3}"));
    outln!(
        "decisions: {} policy, {} hold, {} fallback, {} wait",
        modes[1],
        modes[2],
        modes[3],
        modes[0]
    );
    outln!(
        "latency telemetry->command (ms): p50 {} p99 {} (n {}); decide+send p50 {} p99 {}",
        f(percentile(&latencies, 50.0)),
        f(percentile(&latencies, 99.0)),
        latencies.len(),
        f(percentile(&computes, 50.0)),
        f(percentile(&computes, 99.0))
    );
    outln!(
        "ignored: {} garbage datagrams, {} invalid messages, {} from other systems",
        c.garbage_datagrams,
        c.invalid_messages,
        c.foreign_messages
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), Some(50.0));
        assert_eq!(percentile(&v, 99.0), Some(99.0));
        assert_eq!(percentile(&[3.0], 99.0), Some(3.0));
        assert_eq!(percentile(&[], 50.0), None);
    }

    #[test]
    fn flags_out_of_range_are_named() {
        let e = check("--time-scale", 0.0, 0.01, 1000.0, "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("--time-scale = 0"), "{e}");
        assert!(check("--hold-s", f64::NAN, 0.0, 1.0, "s").is_err());
    }
}
