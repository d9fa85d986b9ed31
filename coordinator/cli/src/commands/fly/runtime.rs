//! The decision logic of `tandem fly`, free of I/O and of the wall clock:
//! the loop in `mod.rs` feeds it telemetry and asks for a decision every
//! Ts, with times in flight seconds since start (tests pass their own).
//!
//! Modes, in order of preference:
//! - `policy`: every source (both aircraft, the target) has a fix younger
//!   than `stale_s` and the state is usable: `mu_0` decides.
//! - `hold`: otherwise, for at most `hold_s` after the last policy
//!   decision, its command is repeated (a late packet or two should not
//!   change what the aircraft do).
//! - `fallback`: after that, each aircraft that is fresh while the target
//!   is fresh flies the standoff baseline's guidance law (SPEC 7: a
//!   Lyapunov field toward a tracking circle about the target, which works
//!   at any range, so it also covers states the policy refuses); an
//!   aircraft without fresh telemetry, or any aircraft while the target is
//!   lost, loiters at `fallback_roll` (a constant-bank circle: it stays
//!   near the last known target position, where the track is most likely
//!   to be found again, and never flies off wings level). Both laws move
//!   at most one roll step per period, like the policy.
//! - `wait`: before the first policy decision nothing is commanded: the
//!   aircraft fly whatever their autopilots fly.
//!
//! Two faults override every mode. An aircraft whose measured roll misses
//! the roll commanded a period earlier by more than `follow_margin_deg` in
//! `follow_periods` of the last `2 follow_periods` decisions (a reversed
//! roll sign, a stuck aileron) raises an alarm (latched, logged, sent as
//! `STATUSTEXT`): it is commanded wings level, the one command that does
//! not depend on the roll's sign, for `level_s`, then handed back (no more
//! setpoints: the autopilot's own offboard-loss behaviour, ArduPlane
//! GUIDED's loiter or PX4's offboard failsafe, takes over), while the other
//! aircraft flies the fallback. A state beyond the policy's domain by more
//! than `domain_margin_m` is refused like `--strict` refuses any clamp
//! (hold, then fallback): far outside, the clamped policy steers by a
//! state it never saw.

use super::estimate::{
    roll_state, uav_course, AttitudeFix, Origin, PositionFix, RollSource, Track, MIN_COURSE_SPEED,
};
use super::link::Telemetry;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tandem::deploy::Deployed;
use tandem::rmc::policy::OutOfDomain;
use tandem::strategy::standoff::StandoffStrategy;
use tandem::{RollIndex, RollSet, State, TargetState, UavPose};

/// Runtime settings (validated by the caller).
#[derive(Debug, Clone)]
pub struct Params {
    pub stale_s: f64,
    pub hold_s: f64,
    pub roll_tolerance_deg: f64,
    pub alt_tolerance_m: f64,
    pub fallback_roll: RollIndex,
    pub strict: bool,
    /// The config's heights above the target, m.
    pub altitudes: [f64; 2],
    /// System ids of UAV 1, UAV 2 and the target.
    pub sysids: [u8; 3],
    pub origin: Option<[f64; 2]>,
    /// Rollout's decision budget (wall time), `None` for all N futures.
    pub budget: Option<Duration>,
    /// The roll-following check (see the module's doc).
    pub follow_margin_deg: f64,
    pub follow_periods: usize,
    pub level_s: f64,
    pub domain_margin_m: f64,
    /// The config's mean airspeed, m/s: the turn rate a bank gives (the
    /// yaw of a re-sent setpoint is extrapolated with it).
    pub airspeed: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Wait,
    Policy,
    Hold,
    Fallback,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Wait => "wait",
            Mode::Policy => "policy",
            Mode::Hold => "hold",
            Mode::Fallback => "fallback",
        }
    }
}

/// The fallback law an aircraft flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    Standoff,
    Loiter,
    /// A roll-following fault: wings level for `level_s` ...
    Level,
    /// ... then no setpoints at all: the autopilot flies its own.
    Handback,
}

impl Fallback {
    fn name(self) -> &'static str {
        match self {
            Fallback::Standoff => "standoff",
            Fallback::Loiter => "loiter",
            Fallback::Level => "level",
            Fallback::Handback => "handback",
        }
    }
}

/// A latched roll-following fault of one aircraft.
#[derive(Debug, Clone)]
struct Fault {
    since: f64,
    reason: String,
}

const SOURCES: [&str; 3] = ["uav1", "uav2", "target"];

/// One decision, with what it was made from.
#[derive(Debug, Clone)]
pub struct Decision {
    pub seq: u64,
    /// Flight seconds since start.
    pub t: f64,
    pub mode: Mode,
    pub reason: String,
    /// `x1,y1,psi1,r1,x2,y2,psi2,r2,v` as `tandem policy query --state`
    /// takes it (the policy decided on exactly these numbers).
    pub state: Option<[f64; 9]>,
    pub action: Option<[RollIndex; 2]>,
    /// Second-best minus best `Q_0` (m^2), fitted policy decisions only.
    pub q_margin: Option<f64>,
    /// Rollout decisions: futures scored per action (the decision replays
    /// from `seq` and this count), the base policy's action, the best
    /// action's gain over it with its standard error (m^2), and the time
    /// spent scoring.
    pub futures: Option<usize>,
    pub base_action: Option<[RollIndex; 2]>,
    pub gain: Option<(f64, f64)>,
    pub scoring: Option<Duration>,
    pub clamped: Vec<OutOfDomain>,
    /// Age of each source's latest fix (s), `None` before the first.
    pub ages: [Option<f64>; 3],
    /// Each source's latest position fix by its sender's timestamp (ms,
    /// the sender's clock; 0 for a sender without one), so a logged state
    /// can be traced to the messages it was built from.
    pub fix_ms: [Option<u64>; 3],
    pub fallback: Option<[Fallback; 2]>,
    /// Reported height above the target minus the config's, m.
    pub alt_error: [Option<f64>; 2],
    pub roll_source: [Option<RollSource>; 2],
    /// Alarms raised at this decision (roll-following faults): logged,
    /// printed and sent as `STATUSTEXT`.
    pub alarms: Vec<String>,
    /// Every warning that holds now, and those that did not last time.
    pub warnings: Vec<String>,
    pub new_warnings: Vec<String>,
    /// Arrival of the newest message the state used (policy decisions).
    pub newest_arrival: Option<Instant>,
}

/// Counts of what the link delivered.
#[derive(Debug, Default, Clone, Copy)]
pub struct Counters {
    pub garbage_datagrams: u64,
    pub invalid_messages: u64,
    pub other_messages: u64,
    /// Messages from system ids that are none of ours.
    pub foreign_messages: u64,
    /// Messages repeating their source's last sender timestamp.
    pub repeated_fixes: u64,
    pub used_messages: u64,
}

/// A state built from the latest fixes.
struct Built {
    cli: [f64; 9],
    state: State,
    roll_source: [RollSource; 2],
    warnings: Vec<(String, String)>,
    newest: Instant,
}

pub struct Runtime {
    controller: Deployed,
    standoff: StandoffStrategy,
    rolls: RollSet,
    p: Params,
    origin: Option<Origin>,
    uav_pos: [Track<PositionFix>; 2],
    uav_att: [Track<AttitudeFix>; 2],
    target: Track<PositionFix>,
    /// The target's last heading from a moving fix (a stopped target keeps it).
    target_psi: Option<f64>,
    last_cmd: Option<[RollIndex; 2]>,
    last_policy_t: Option<f64>,
    /// Per aircraft, whether each of the last checks missed (newest last).
    follow: [std::collections::VecDeque<bool>; 2],
    faults: [Option<Fault>; 2],
    active_warnings: BTreeMap<String, String>,
    seq: u64,
    pub counters: Counters,
}

/// `what` outside the policy's domain, as `tandem policy query` words it.
pub fn describe_clamp(d: &OutOfDomain) -> String {
    let unit = if d.field == "v" { "m/s" } else { "m" };
    let r = |x: f64| (x * 1000.0).round() / 1000.0;
    format!(
        "{} = {} {unit} is outside the policy's domain [{}, {}] (clamped to {} {unit})",
        d.field,
        r(d.value),
        r(d.lo),
        r(d.hi),
        r(d.clamped)
    )
}

impl Runtime {
    pub fn new(controller: Deployed, standoff: StandoffStrategy, p: Params) -> Runtime {
        let rolls = controller.rolls().clone();
        Runtime {
            origin: p.origin.map(|[lat, lon]| Origin::new(lat, lon)),
            controller,
            standoff,
            rolls,
            p,
            uav_pos: Default::default(),
            uav_att: Default::default(),
            target: Track::default(),
            target_psi: None,
            last_cmd: None,
            last_policy_t: None,
            follow: Default::default(),
            faults: [None, None],
            active_warnings: BTreeMap::new(),
            seq: 0,
            counters: Counters::default(),
        }
    }

    pub fn origin(&self) -> Option<Origin> {
        self.origin
    }

    /// Index 0, 1 (aircraft) or 2 (target) of a system id.
    pub fn source_of(&self, sysid: u8) -> Option<usize> {
        self.p.sysids.iter().position(|&s| s == sysid)
    }

    /// Records one telemetry item that arrived at flight time `t`; the
    /// source index when it was a new position fix.
    pub fn observe(&mut self, t: f64, wall: Instant, tel: Telemetry) -> Option<usize> {
        let Some(src) = self.source_of(tel.sysid()) else {
            self.counters.foreign_messages += 1;
            return None;
        };
        let position = matches!(tel, Telemetry::Position { .. });
        let new = match (tel, src) {
            (Telemetry::Position { fix, .. }, _) => {
                if self.origin.is_none() {
                    self.origin = Some(Origin::new(fix.lat_deg, fix.lon_deg));
                }
                let track = if src == 2 {
                    &mut self.target
                } else {
                    &mut self.uav_pos[src]
                };
                track.update(fix, fix.sender_ms, t, wall)
            }
            (Telemetry::Attitude { fix, .. }, 0 | 1) => self.uav_att[src].update(fix, fix.sender_ms, t, wall),
            // The target's attitude is not used.
            (Telemetry::Attitude { .. }, _) => {
                self.counters.other_messages += 1;
                return None;
            }
        };
        if new {
            self.counters.used_messages += 1;
        } else {
            self.counters.repeated_fixes += 1;
        }
        (new && position).then_some(src)
    }

    fn ages(&self, t: f64) -> [Option<f64>; 3] {
        [self.uav_pos[0].age(t), self.uav_pos[1].age(t), self.target.age(t)]
    }

    fn fresh(&self, age: Option<f64>) -> bool {
        age.is_some_and(|a| a <= self.p.stale_s)
    }

    /// The state from the latest fixes, whatever their age; an error names
    /// what is missing.
    fn build(&mut self, t: f64) -> Result<Built, String> {
        let origin = self.origin.ok_or("no position yet")?;
        let tgt = self.target.latest().ok_or("no target fix yet")?;
        let (tx, ty) = origin.local(tgt.fix.lat_deg, tgt.fix.lon_deg);
        let v = tgt.fix.vn.hypot(tgt.fix.ve);
        if v >= MIN_COURSE_SPEED {
            self.target_psi = Some(tgt.fix.vn.atan2(tgt.fix.ve));
        }
        let psi = self
            .target_psi
            .ok_or("the target has not moved yet: no heading (its velocity is below 1 m/s)")?;
        // The models' speeds are positive; a stopped target is clamped
        // into the policy's speed domain (with a warning naming v).
        let target = TargetState {
            x: tx,
            y: ty,
            psi,
            v: v.max(0.01),
        };
        let mut newest = tgt.wall;
        let mut warnings = Vec::new();
        let mut poses = [UavPose {
            x: 0.0,
            y: 0.0,
            psi: 0.0,
            roll: 0,
        }; 2];
        let mut sources = [RollSource::Level; 2];
        for j in 0..2 {
            let pos = self.uav_pos[j]
                .latest()
                .ok_or_else(|| format!("no {} fix yet", SOURCES[j]))?;
            let att = self.uav_att[j].latest();
            let yaw = att.map(|a| a.fix.yaw);
            let psi = uav_course(&pos.fix, yaw).ok_or_else(|| {
                format!(
                    "{}: no course (ground speed below 1 m/s, no heading or attitude)",
                    SOURCES[j]
                )
            })?;
            let (x, y) = origin.local(pos.fix.lat_deg, pos.fix.lon_deg);
            newest = newest.max(pos.wall);
            // Only a fresh attitude says what the roll is now.
            let measured = att
                .filter(|a| t - a.t <= self.p.stale_s)
                .map(|a| a.fix.roll.to_degrees());
            if let Some(a) = att.filter(|a| t - a.t <= self.p.stale_s) {
                newest = newest.max(a.wall);
            }
            let (r, src, w) = roll_state(
                &self.rolls,
                measured,
                self.last_cmd.map(|c| c[j]),
                self.p.roll_tolerance_deg,
            );
            if let Some(w) = w {
                warnings.push((format!("roll:{}", SOURCES[j]), format!("{}: {w}", SOURCES[j])));
            }
            sources[j] = src;
            poses[j] = UavPose { x, y, psi, roll: r };
        }
        let s = State::from_world(&poses, &target);
        let [a, b] = s.uav;
        let cli = [
            a.x,
            a.y,
            a.psi.to_degrees(),
            self.rolls.deg(a.roll),
            b.x,
            b.y,
            b.psi.to_degrees(),
            self.rolls.deg(b.roll),
            s.v,
        ];
        // Decide on the state the logged numbers give back (the path of
        // `tandem policy query --state`), so a replay is exact.
        let state = crate::commands::policy::state_from_cli(&cli, &self.rolls).map_err(|e| e.to_string())?;
        Ok(Built {
            cli,
            state,
            roll_source: sources,
            warnings,
            newest,
        })
    }

    fn alt_errors(&self) -> [Option<f64>; 2] {
        let tgt = self.target.latest().map(|a| a.fix.alt_msl);
        [0, 1].map(|j| {
            let uav = self.uav_pos[j].latest()?.fix.alt_msl;
            Some(uav - tgt? - self.p.altitudes[j])
        })
    }

    /// The setpoint of `U(r)` nearest the loiter bank.
    fn loiter_step(&self, r: RollIndex) -> RollIndex {
        let goal = self.rolls.deg(self.p.fallback_roll);
        self.rolls
            .allowed(r)
            .min_by(|&a, &b| {
                (self.rolls.deg(a) - goal)
                    .abs()
                    .total_cmp(&(self.rolls.deg(b) - goal).abs())
            })
            .unwrap_or(r)
    }

    /// Each aircraft's fallback law: standoff guidance where it and the
    /// target are fresh, else a loiter step from its roll (`c`: the last
    /// command, the roll where no state could be built).
    fn fallback_actions(
        &self,
        state: Option<State>,
        ages: [Option<f64>; 3],
        c: [RollIndex; 2],
    ) -> ([Fallback; 2], [RollIndex; 2]) {
        let target_fresh = self.fresh(ages[2]);
        let mut kinds = [Fallback::Loiter; 2];
        let mut u = [0; 2];
        let guidance = state.map(|s| self.standoff.guidance(&s).action.0);
        for j in 0..2 {
            let r = state.map_or(c[j], |s| s.uav[j].roll);
            match guidance {
                Some(g) if target_fresh && self.fresh(ages[j]) => {
                    kinds[j] = Fallback::Standoff;
                    u[j] = g[j];
                }
                _ => u[j] = self.loiter_step(r),
            }
        }
        (kinds, u)
    }

    /// Compares each aircraft's fresh measured roll with the roll commanded
    /// at the previous decision (a period to settle); latches a fault after
    /// `follow_periods` misses among the last `2 follow_periods` checks.
    /// The alarms raised now.
    fn check_following(&mut self, t: f64) -> Vec<String> {
        let mut alarms = Vec::new();
        let Some(cmd) = self.last_cmd else {
            return alarms;
        };
        let n = self.p.follow_periods.max(1);
        for j in 0..2 {
            if self.faults[j].is_some() {
                continue;
            }
            let Some(a) = self.uav_att[j].latest().filter(|a| t - a.t <= self.p.stale_s) else {
                continue;
            };
            let (measured, want) = (a.fix.roll.to_degrees(), self.rolls.deg(cmd[j]));
            let w = &mut self.follow[j];
            w.push_back((measured - want).abs() > self.p.follow_margin_deg);
            while w.len() > 2 * n {
                w.pop_front();
            }
            let misses = w.iter().filter(|&&m| m).count();
            if misses >= n {
                let reason = format!(
                    "{}: roll does not follow the command ({misses} of the last {} checks off by more than {} deg; now {measured:.1} deg for {want} deg): wings level for {} s, then handed back to the autopilot",
                    SOURCES[j],
                    w.len(),
                    self.p.follow_margin_deg,
                    self.p.level_s
                );
                self.faults[j] = Some(Fault {
                    since: t,
                    reason: reason.clone(),
                });
                alarms.push(reason);
            }
        }
        alarms
    }

    /// Whether aircraft `j` has been handed back (no setpoints go to it).
    pub fn handed_back(&self, j: usize, t: f64) -> bool {
        self.faults[j]
            .as_ref()
            .is_some_and(|f| t - f.since > self.p.level_s)
    }

    /// Aircraft `j`'s yaw now (rad, clockwise from north): its last
    /// reported yaw advanced by the turn rate `g tan(roll) / V` of the
    /// roll commanded since (its reported roll before any command), so a
    /// re-sent setpoint's quaternion follows the aircraft's course.
    pub fn yaw_now(&self, j: usize, t: f64) -> Option<f64> {
        let a = self.uav_att[j].latest()?;
        let roll = match self.last_cmd {
            Some(c) => self.rolls.rad(c[j]),
            None => a.fix.roll,
        };
        let rate = 9.81 * roll.tan() / self.p.airspeed.max(1.0);
        Some(tandem::wrap_angle(a.fix.yaw + rate * (t - a.t).max(0.0)))
    }

    /// The decision at flight time `t`.
    pub fn decide(&mut self, t: f64) -> Decision {
        self.seq += 1;
        let ages = self.ages(t);
        let mut d = Decision {
            seq: self.seq,
            t,
            mode: Mode::Wait,
            reason: String::new(),
            state: None,
            action: None,
            q_margin: None,
            futures: None,
            base_action: None,
            gain: None,
            scoring: None,
            clamped: Vec::new(),
            ages,
            fix_ms: [
                self.uav_pos[0].sender_ms(),
                self.uav_pos[1].sender_ms(),
                self.target.sender_ms(),
            ],
            fallback: None,
            alarms: Vec::new(),
            alt_error: self.alt_errors(),
            roll_source: [None; 2],
            warnings: Vec::new(),
            new_warnings: Vec::new(),
            newest_arrival: None,
        };
        d.alarms = self.check_following(t);
        let mut warnings: Vec<(String, String)> = Vec::new();
        for ((name, err), h) in SOURCES.iter().zip(d.alt_error).zip(self.p.altitudes) {
            if let Some(e) = err.filter(|e| e.abs() > self.p.alt_tolerance_m) {
                warnings.push((
                    format!("alt:{name}"),
                    format!(
                        "{name}: height above the target is {:.1} m, the policy assumes {h} m (off by {e:+.1} m, tolerance {} m)",
                        h + e,
                        self.p.alt_tolerance_m
                    ),
                ));
            }
        }
        let unheard: Vec<&str> = ages
            .iter()
            .zip(SOURCES)
            .filter(|(a, _)| a.is_none())
            .map(|(_, n)| n)
            .collect();
        let stale: Vec<String> = ages
            .iter()
            .zip(SOURCES)
            .filter(|(a, _)| !self.fresh(**a))
            .map(|(a, n)| match a {
                Some(a) => format!("{n} fix {a:.1} s old"),
                None => format!("no {n} fix yet"),
            })
            .collect();
        let built = if unheard.is_empty() {
            Some(self.build(t))
        } else {
            None
        };
        if let Some(Ok(b)) = &built {
            d.state = Some(b.cli);
            d.roll_source = b.roll_source.map(Some);
            warnings.extend(b.warnings.iter().cloned());
        }
        let mut why = stale.join("; ");
        if stale.is_empty() {
            match &built {
                Some(Ok(b)) => {
                    d.clamped = self.controller.out_of_domain(&b.state);
                    for c in &d.clamped {
                        warnings.push((format!("clamp:{}", c.field), describe_clamp(c)));
                    }
                    let far: Vec<String> = d
                        .clamped
                        .iter()
                        .filter(|c| c.field != "v" && (c.value - c.clamped).abs() > self.p.domain_margin_m)
                        .map(|c| format!("{} {:.0} m", c.field, (c.value - c.clamped).abs()))
                        .collect();
                    if self.p.strict && !d.clamped.is_empty() {
                        let names: Vec<&str> = d.clamped.iter().map(|c| c.field).collect();
                        why = format!(
                            "state refused (--strict): {} outside the policy's domain",
                            names.join(", ")
                        );
                    } else if !far.is_empty() {
                        why = format!(
                            "state refused: beyond the policy's domain by more than --domain-margin-m {} m ({})",
                            self.p.domain_margin_m,
                            far.join(", ")
                        );
                    } else {
                        let dec = self.controller.decide(&b.state, self.seq, self.p.budget);
                        let a = dec.action;
                        d.q_margin = dec.q_margin;
                        if dec.futures.is_some() {
                            d.futures = dec.futures;
                            d.base_action = Some(dec.base_action.0);
                            d.gain = dec.gain;
                            d.scoring = dec.elapsed;
                        }
                        d.mode = Mode::Policy;
                        d.action = Some(a.0);
                        d.newest_arrival = Some(b.newest);
                        self.last_cmd = Some(a.0);
                        self.last_policy_t = Some(t);
                    }
                }
                Some(Err(e)) => why = e.clone(),
                None => {}
            }
        }
        if d.mode != Mode::Policy {
            d.reason = why.clone();
            match (self.last_cmd, self.last_policy_t) {
                (None, _) | (_, None) => {
                    d.mode = Mode::Wait;
                    if !unheard.is_empty() {
                        d.reason = format!("waiting for {}", unheard.join(", "));
                    }
                }
                (Some(c), Some(tp)) if t - tp <= self.p.hold_s => {
                    d.mode = Mode::Hold;
                    d.action = Some(c);
                    d.reason = format!(
                        "{why}: holding the last policy command ({:.1} of {} s)",
                        t - tp,
                        self.p.hold_s
                    );
                }
                (Some(c), Some(tp)) => {
                    let state = built.as_ref().and_then(|b| b.as_ref().ok()).map(|b| b.state);
                    let (kinds, u) = self.fallback_actions(state, ages, c);
                    d.mode = Mode::Fallback;
                    d.action = Some(u);
                    d.fallback = Some(kinds);
                    d.reason = format!("{why}: no policy decision for {:.1} s", t - tp);
                    self.last_cmd = Some(u);
                }
            }
        }
        if self.faults.iter().any(Option::is_some) {
            let state = built.as_ref().and_then(|b| b.as_ref().ok()).map(|b| b.state);
            let c = self.last_cmd.unwrap_or([self.rolls.zero(); 2]);
            let (mut kinds, mut u) = self.fallback_actions(state, ages, c);
            let mut why = Vec::new();
            for (j, f) in self.faults.iter().enumerate() {
                let Some(f) = f else { continue };
                u[j] = self.rolls.zero();
                kinds[j] = if t - f.since <= self.p.level_s {
                    Fallback::Level
                } else {
                    Fallback::Handback
                };
                why.push(f.reason.clone());
            }
            d.mode = Mode::Fallback;
            d.action = Some(u);
            d.fallback = Some(kinds);
            d.reason = why.join("; ");
            self.last_cmd = Some(u);
        }
        // Warnings that were not active at the previous decision are new.
        let now: BTreeMap<String, String> = warnings.into_iter().collect();
        d.new_warnings = now
            .iter()
            .filter(|(k, _)| !self.active_warnings.contains_key(*k))
            .map(|(_, v)| v.clone())
            .collect();
        d.warnings = now.values().cloned().collect();
        self.active_warnings = now;
        d
    }
}

/// Rounds to the micro-unit for the log (states keep full precision).
fn r6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

impl Decision {
    /// The decision's log record (the loop adds timing and counters).
    pub fn to_json(&self, rolls: &RollSet) -> Value {
        let deg = |a: [RollIndex; 2]| json!([rolls.deg(a[0]), rolls.deg(a[1])]);
        let ages: serde_json::Map<String, Value> = SOURCES
            .iter()
            .zip(self.ages)
            .map(|(n, a)| (n.to_string(), a.map_or(Value::Null, |a| json!(r6(a)))))
            .collect();
        let fix_ms: serde_json::Map<String, Value> = SOURCES
            .iter()
            .zip(self.fix_ms)
            .map(|(n, ms)| (n.to_string(), ms.map_or(Value::Null, |ms| json!(ms))))
            .collect();
        json!({
            "seq": self.seq,
            "t": r6(self.t),
            "mode": self.mode.name(),
            "reason": self.reason,
            "state": self.state,
            "action": self.action.map(deg),
            "q_margin": self.q_margin,
            "futures": self.futures,
            "base_action": self.base_action.map(deg),
            "gain": self.gain.map(|g| g.0),
            "gain_se": self.gain.map(|g| g.1),
            "scoring_ms": self.scoring.map(|t| t.as_secs_f64() * 1e3),
            "clamped": self.clamped.iter().map(|c| json!({
                "field": c.field, "value": c.value, "lo": c.lo, "hi": c.hi, "clamped": c.clamped,
            })).collect::<Vec<_>>(),
            "ages_s": ages,
            "fix_ms": fix_ms,
            "fallback": self.fallback.map(|f| f.map(Fallback::name)),
            "alarms": self.alarms,
            "alt_error_m": self.alt_error.map(|e| e.map(r6)),
            "roll_source": self.roll_source.map(|s| s.map(RollSource::name)),
            "warnings": self.warnings,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::estimate::EARTH_RADIUS_M;
    use super::*;
    use tandem::rmc::policy::{Controller, DeployedPolicy, PolicyData};

    const LAT0: f64 = 47.0;
    const LON0: f64 = 8.0;

    /// A tiny policy trained in-process (the e2e crate's small quick
    /// config at one step), with its config.
    fn controller() -> (Controller, tandem::Config) {
        let (d, cfg) = trained();
        (Controller::from_deployed(d).unwrap(), cfg.clone())
    }

    fn trained() -> &'static (DeployedPolicy, tandem::Config) {
        use std::sync::OnceLock;
        static P: OnceLock<(DeployedPolicy, tandem::Config)> = OnceLock::new();
        P.get_or_init(|| {
            let mut cfg = tandem_e2e::tiny_preset(5);
            cfg.timing.horizon = 1;
            cfg.validate().unwrap();
            let lib = tandem::RollLibrary::for_config(&cfg).unwrap();
            let ctx = tandem::rmc::training::TrainingContext::new(&cfg, &lib).unwrap();
            let p: PolicyData = ctx.backward_pass(&|_| {}, &mut |_, _| {}).unwrap();
            (p.export(), cfg)
        })
    }

    fn runtime(strict: bool) -> Runtime {
        let (c, cfg) = controller();
        let rolls = c.rolls().clone();
        Runtime::new(
            Deployed::from_policy(&trained().0).unwrap(),
            StandoffStrategy::new(&cfg),
            Params {
                stale_s: 1.0,
                hold_s: 4.0,
                roll_tolerance_deg: 5.0,
                alt_tolerance_m: 15.0,
                fallback_roll: rolls.index_of_deg(15.0).unwrap(),
                strict,
                altitudes: cfg.uav.altitudes,
                sysids: [1, 2, 3],
                origin: Some([LAT0, LON0]),
                budget: None,
                // Off in these tests (the fed rolls are constant); its own
                // test turns it on.
                follow_margin_deg: 360.0,
                follow_periods: 3,
                level_s: 10.0,
                domain_margin_m: 1e6,
                airspeed: cfg.uav.airspeed_mean,
            },
        )
    }

    /// A position fix at local (east, north) m moving at (ve, vn) m/s.
    fn fix(east: f64, north: f64, ve: f64, vn: f64, alt: f64, ms: u64) -> PositionFix {
        let m_per_deg = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        PositionFix {
            lat_deg: LAT0 + north / m_per_deg,
            lon_deg: LON0 + east / (m_per_deg * LAT0.to_radians().cos()),
            alt_msl: alt,
            vn,
            ve,
            heading_deg: None,
            sender_ms: ms,
        }
    }

    /// Feeds all three sources at time t (sender clocks: `ms`, skewed per source).
    fn feed(rt: &mut Runtime, t: f64, which: [bool; 3], target_east: f64) {
        let now = Instant::now();
        let ms = (t * 1000.0) as u64;
        if which[0] {
            rt.observe(
                t,
                now,
                Telemetry::Position {
                    sysid: 1,
                    fix: fix(60.0, 10.0, 18.0, 0.0, 140.0, ms + 1),
                },
            );
            rt.observe(
                t,
                now,
                Telemetry::Attitude {
                    sysid: 1,
                    fix: AttitudeFix {
                        roll: 0.01,
                        yaw: 1.5,
                        sender_ms: ms + 1,
                    },
                },
            );
        }
        if which[1] {
            // UAV 2's clock is 3 billion ms ahead: skew must not matter.
            let skewed = ms + 3_000_000_000;
            rt.observe(
                t,
                now,
                Telemetry::Position {
                    sysid: 2,
                    fix: fix(-20.0, 70.0, 0.0, -18.0, 145.0, skewed),
                },
            );
            rt.observe(
                t,
                now,
                Telemetry::Attitude {
                    sysid: 2,
                    fix: AttitudeFix {
                        roll: 0.26,
                        yaw: 3.1,
                        sender_ms: skewed,
                    },
                },
            );
        }
        if which[2] {
            rt.observe(
                t,
                now,
                Telemetry::Position {
                    sysid: 3,
                    fix: fix(target_east, 0.0, 8.5, 0.0, 100.0, ms + 7),
                },
            );
        }
    }

    #[test]
    fn policy_decisions_match_the_controller_on_the_logged_state() {
        let mut rt = runtime(false);
        assert_eq!(rt.decide(0.0).mode, Mode::Wait);
        feed(&mut rt, 0.5, [true, true, true], 0.0);
        let d = rt.decide(1.0);
        assert_eq!(d.mode, Mode::Policy, "{}", d.reason);
        let s = d.state.unwrap();
        // Target heads east at the origin: UAV 1 is 60 m ahead, 10 m left,
        // heading along; UAV 2 is behind-left heading south (-90 deg).
        assert!((s[0] - 60.0).abs() < 0.01 && (s[1] - 10.0).abs() < 0.01, "{s:?}");
        assert!((s[6] + 90.0).abs() < 1e-6 && s[3] == 0.0 && s[7] == 15.0, "{s:?}");
        assert!((s[8] - 8.5).abs() < 1e-9);
        let (c, _) = controller();
        let st = crate::commands::policy::state_from_cli(&s, c.rolls()).unwrap();
        assert_eq!(d.action, Some(c.decide(&st).0));
        assert!(d.q_margin.unwrap() >= 0.0);
        assert!(d.new_warnings.is_empty(), "{:?}", d.new_warnings);
        let j = d.to_json(c.rolls());
        assert_eq!(j["mode"], "policy");
        assert_eq!(j["state"][8], s[8]);
    }

    #[test]
    fn lost_telemetry_holds_then_falls_back_then_recovers() {
        let mut rt = runtime(false);
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        let first = rt.decide(0.1);
        assert_eq!(first.mode, Mode::Policy);
        // UAV 2 goes silent at t = 0; the others keep reporting.
        let mut t = 0.1;
        let mut last_policy = t;
        let mut modes = Vec::new();
        while t < 8.0 {
            t += 0.5;
            feed(&mut rt, t, [true, false, true], 0.0);
            let d = rt.decide(t);
            modes.push((t, d.mode));
            match d.mode {
                // UAV 2's last fix (t = 0) is fresh for --stale-s = 1 s.
                Mode::Policy => {
                    assert!(t <= 1.0 + 1e-9);
                    last_policy = t;
                }
                Mode::Hold => {
                    assert!(t - last_policy <= 4.0 + 1e-9);
                    assert_eq!(d.action, first.action, "hold repeats the last policy command");
                    assert!(d.reason.contains("uav2 fix"), "{}", d.reason);
                }
                Mode::Fallback => {
                    assert!(t - last_policy > 4.0);
                    // UAV 1 is fresh with the target: standoff; UAV 2 loiters.
                    assert_eq!(d.fallback, Some([Fallback::Standoff, Fallback::Loiter]));
                }
                Mode::Wait => panic!("wait after a decision"),
            }
        }
        assert!(modes.iter().any(|m| m.1 == Mode::Hold) && modes.last().unwrap().1 == Mode::Fallback);
        // The loiter converges on the fallback bank one roll step a period.
        let mut r = None;
        for _ in 0..4 {
            t += 2.0;
            feed(&mut rt, t, [true, false, true], 0.0);
            r = rt.decide(t).action.map(|a| a[1]);
        }
        assert_eq!(r, Some(rt.rolls.index_of_deg(15.0).unwrap()));
        // Telemetry back: the policy takes over at once.
        t += 0.5;
        feed(&mut rt, t, [true, true, true], 0.0);
        assert_eq!(rt.decide(t).mode, Mode::Policy);
    }

    #[test]
    fn a_lost_target_makes_both_loiter() {
        let mut rt = runtime(false);
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        assert_eq!(rt.decide(0.1).mode, Mode::Policy);
        for k in 1..=12 {
            let t = 0.1 + k as f64 * 0.5;
            feed(&mut rt, t, [true, true, false], 0.0);
            let d = rt.decide(t);
            if d.mode == Mode::Fallback {
                assert_eq!(d.fallback, Some([Fallback::Loiter; 2]));
                assert!(d.reason.contains("target fix"), "{}", d.reason);
            }
        }
        assert_eq!(rt.decide(7.0).mode, Mode::Fallback);
    }

    #[test]
    fn a_frozen_target_fix_goes_stale_though_it_keeps_arriving() {
        let mut rt = runtime(false);
        let now = Instant::now();
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        assert_eq!(rt.decide(0.1).mode, Mode::Policy);
        // The tracker re-sends the same estimate (same timestamp) for 6 s.
        let frozen = fix(0.0, 0.0, 8.5, 0.0, 100.0, 7);
        for k in 1..=12 {
            let t = k as f64 * 0.5;
            feed(&mut rt, t, [true, true, false], 0.0);
            rt.observe(
                t,
                now,
                Telemetry::Position {
                    sysid: 3,
                    fix: frozen,
                },
            );
        }
        let d = rt.decide(6.0);
        assert_eq!(d.mode, Mode::Fallback, "{}", d.reason);
        assert!(d.ages[2].unwrap() >= 5.9);
        assert!(rt.counters.repeated_fixes >= 12);
    }

    #[test]
    fn out_of_domain_states_are_clamped_by_name_or_refused() {
        // The target 5 km west: both aircraft are far ahead of it.
        let mut rt = runtime(false);
        feed(&mut rt, 0.0, [true, true, true], -5000.0);
        let d = rt.decide(0.1);
        assert_eq!(d.mode, Mode::Policy);
        assert!(d.clamped.iter().any(|c| c.field == "x1"), "{:?}", d.clamped);
        assert!(
            d.new_warnings
                .iter()
                .any(|w| w.starts_with("x1 = ") && w.contains("clamped")),
            "{:?}",
            d.new_warnings
        );
        // Same warning next time: not new.
        feed(&mut rt, 0.5, [true, true, true], -5000.0);
        assert!(rt.decide(0.6).new_warnings.is_empty());

        let mut rt = runtime(true);
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        assert_eq!(rt.decide(0.1).mode, Mode::Policy);
        let mut last = None;
        for k in 1..=12 {
            let t = 0.1 + k as f64 * 0.5;
            feed(&mut rt, t, [true, true, true], -5000.0);
            last = Some(rt.decide(t));
            let d = last.as_ref().unwrap();
            assert_ne!(d.mode, Mode::Policy);
            assert!(d.reason.contains("refused (--strict): x1"), "{}", d.reason);
        }
        // Every source is fresh: both fly the standoff law.
        assert_eq!(last.unwrap().fallback, Some([Fallback::Standoff; 2]));
    }

    #[test]
    fn far_beyond_the_domain_is_refused_without_strict() {
        let mut rt = runtime(false);
        rt.p.domain_margin_m = 150.0;
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        assert_eq!(rt.decide(0.1).mode, Mode::Policy);
        // 5 km: far beyond the margin; falls back like --strict.
        feed(&mut rt, 0.5, [true, true, true], -5000.0);
        let d = rt.decide(0.6);
        assert_eq!(d.mode, Mode::Hold);
        assert!(d.reason.contains("--domain-margin-m 150 m (x1"), "{}", d.reason);
        // Just outside (within the margin): clamped and flown.
        let mut rt = runtime(false);
        rt.p.domain_margin_m = 1e5;
        feed(&mut rt, 0.0, [true, true, true], -5000.0);
        assert_eq!(rt.decide(0.1).mode, Mode::Policy);
    }

    /// A world whose UAV 1 flies the opposite of each command (a reversed
    /// roll sign), every source fresh: an alarm after `follow_periods`
    /// misses, then wings level for `level_s`, then no setpoints for it,
    /// while UAV 2 flies the fallback; a UAV that follows raises none.
    #[test]
    fn a_roll_that_does_not_follow_raises_an_alarm_levels_then_hands_back() {
        let mut rt = runtime(false);
        rt.p.follow_margin_deg = 15.0;
        rt.p.level_s = 4.0;
        let now = Instant::now();
        let mut alarms = Vec::new();
        let mut t = 0.0;
        let mut last = None;
        for k in 0..16 {
            t = k as f64 * 2.0;
            feed(&mut rt, t, [true, true, true], 0.0);
            // UAV 1 rolls the mirror of what it was told, UAV 2 as told.
            let cmd = rt.last_cmd.map_or([0.0; 2], |c| c.map(|r| rt.rolls.rad(r)));
            for (sysid, roll) in [(1, -cmd[0]), (2, cmd[1])] {
                rt.observe(
                    t,
                    now,
                    Telemetry::Attitude {
                        sysid,
                        fix: AttitudeFix {
                            roll,
                            yaw: 1.5,
                            sender_ms: (t * 1000.0) as u64 + 3_000_000_500,
                        },
                    },
                );
            }
            let d = rt.decide(t + 0.1);
            alarms.extend(d.alarms.iter().map(|a| (t, a.clone())));
            last = Some(d);
        }
        let d = last.unwrap();
        assert_eq!(alarms.len(), 1, "latched, raised once: {alarms:?}");
        let (at, text) = &alarms[0];
        assert!(text.starts_with("uav1: roll does not follow"), "{text}");
        assert_eq!(d.mode, Mode::Fallback);
        assert_eq!(d.fallback.unwrap()[0], Fallback::Handback);
        assert!(rt.handed_back(0, t + 0.1) && !rt.handed_back(1, t + 0.1));
        assert!(!rt.handed_back(0, at + 0.1 + 4.0), "level for level_s first");
        assert_eq!(d.action.unwrap()[0], rt.rolls.zero());
        assert!(d.to_json(&rt.rolls)["alarms"].as_array().unwrap().is_empty());
    }

    #[test]
    fn a_resent_setpoint_carries_the_yaw_of_now() {
        let mut rt = runtime(false);
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        let d = rt.decide(0.1);
        let u = d.action.unwrap();
        let v = rt.p.airspeed;
        for (j, &uj) in u.iter().enumerate() {
            let reported = rt.uav_att[j].latest().unwrap().fix.yaw;
            let rate = 9.81 * rt.rolls.rad(uj).tan() / v;
            // 3 s after the fix: the commanded bank's turn since.
            let got = rt.yaw_now(j, 3.0).unwrap();
            let want = tandem::wrap_angle(reported + rate * 3.0);
            assert!((got - want).abs() < 1e-12, "uav{} {got} {want}", j + 1);
        }
    }

    #[test]
    fn altitude_and_roll_mismatches_warn() {
        let mut rt = runtime(false);
        let now = Instant::now();
        feed(&mut rt, 0.0, [true, true, true], 0.0);
        // UAV 1 reports 140 m MSL over a 100 m target: 40 m, as configured.
        rt.observe(
            0.0,
            now,
            Telemetry::Position {
                sysid: 1,
                fix: fix(60.0, 10.0, 18.0, 0.0, 200.0, 99),
            },
        );
        rt.observe(
            0.0,
            now,
            Telemetry::Attitude {
                sysid: 2,
                fix: AttitudeFix {
                    roll: 0.9,
                    yaw: 0.0,
                    sender_ms: 99,
                },
            },
        );
        let d = rt.decide(0.1);
        assert!(
            d.warnings
                .iter()
                .any(|w| w.contains("uav1: height above the target is 100.0 m")),
            "{:?}",
            d.warnings
        );
        assert!(
            d.warnings
                .iter()
                .any(|w| w.contains("uav2: measured roll 51.6 deg")),
            "{:?}",
            d.warnings
        );
        assert_eq!(d.mode, Mode::Policy);
        assert_eq!(d.roll_source[1], Some(RollSource::Level));
    }

    #[test]
    fn foreign_system_ids_are_counted_not_used() {
        let mut rt = runtime(false);
        let now = Instant::now();
        rt.observe(
            0.0,
            now,
            Telemetry::Position {
                sysid: 42,
                fix: fix(0.0, 0.0, 1.0, 1.0, 0.0, 1),
            },
        );
        assert_eq!(rt.counters.foreign_messages, 1);
        assert_eq!(rt.decide(0.5).mode, Mode::Wait);
    }
}
