//! MAVLink over UDP: datagrams in, telemetry out of them; setpoints and
//! heartbeats back. Framing, CRCs and message layouts are the `mavlink`
//! crate's (common dialect); this module only maps messages to our units.
//!
//! One socket serves both aircraft and the target (a companion computer
//! behind a router, or a ground station): a source is told apart by its
//! MAVLink system id, never by its address. Commands go to the address an
//! aircraft's telemetry last came from unless one is configured.

use super::estimate::{AttitudeFix, PositionFix};
use anyhow::{Context, Result};
use mavlink::dialects::common::{self, MavMessage};
use mavlink::{MavHeader, MavlinkVersion};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::time::Duration;

/// Most frames read from one datagram (a UDP datagram holds a few dozen
/// at most; the cap bounds the work a hostile datagram can cause).
const MAX_FRAMES_PER_DATAGRAM: usize = 128;

/// A telemetry item with the system id it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Telemetry {
    Position { sysid: u8, fix: PositionFix },
    Attitude { sysid: u8, fix: AttitudeFix },
}

impl Telemetry {
    pub fn sysid(&self) -> u8 {
        match self {
            Telemetry::Position { sysid, .. } | Telemetry::Attitude { sysid, .. } => *sysid,
        }
    }
}

/// What one datagram held.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Parsed {
    pub telemetry: Vec<Telemetry>,
    /// CRC-valid frames of messages we do not use (heartbeats, ...).
    pub other: usize,
    /// Frames of our messages whose values are unusable, with the reason
    /// naming the field (e.g. "GLOBAL_POSITION_INT.lat = 95 deg").
    pub invalid: Vec<String>,
    /// True when not one valid frame was found: garbage.
    pub garbage: bool,
}

/// Decodes every MAVLink frame (v1 or v2) of a datagram.
pub fn parse_datagram(bytes: &[u8]) -> Parsed {
    let mut out = Parsed::default();
    let mut reader = mavlink::MavlinkReader::new(bytes);
    let mut frames = 0usize;
    for _ in 0..MAX_FRAMES_PER_DATAGRAM {
        match reader.read_any_message::<MavMessage>() {
            Ok((h, m)) => {
                frames += 1;
                match to_telemetry(h.system_id, &m) {
                    Ok(Some(t)) => out.telemetry.push(t),
                    Ok(None) => out.other += 1,
                    Err(e) => out.invalid.push(e),
                }
            }
            // A CRC-valid frame of a message this dialect does not know:
            // skip it, keep reading.
            Err(mavlink::error::MessageReadError::Parse(_)) => {
                frames += 1;
                out.other += 1;
            }
            // End of the datagram (the reader skips bytes that frame nothing).
            Err(mavlink::error::MessageReadError::Io(_)) => break,
        }
    }
    out.garbage = frames == 0;
    out
}

fn finite(v: f64, what: &str) -> Result<f64, String> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{what} = {v} is not finite"))
    }
}

fn lat_lon(lat_e7: i32, lon_e7: i32, msg: &str) -> Result<(f64, f64), String> {
    let (lat, lon) = (f64::from(lat_e7) * 1e-7, f64::from(lon_e7) * 1e-7);
    if lat.abs() > 90.0 {
        return Err(format!("{msg}.lat = {lat} deg is outside [-90, 90]"));
    }
    if lon.abs() > 180.0 {
        return Err(format!("{msg}.lon = {lon} deg is outside [-180, 180]"));
    }
    // (0, 0) is what autopilots send before their first GPS fix.
    if lat_e7 == 0 && lon_e7 == 0 {
        return Err(format!("{msg}.lat, lon = 0, 0: no position fix yet"));
    }
    Ok((lat, lon))
}

/// Our messages in SI units; `Ok(None)` for messages we do not use.
fn to_telemetry(sysid: u8, m: &MavMessage) -> Result<Option<Telemetry>, String> {
    match m {
        MavMessage::GLOBAL_POSITION_INT(p) => {
            let (lat_deg, lon_deg) = lat_lon(p.lat, p.lon, "GLOBAL_POSITION_INT")?;
            // hdg is centidegrees clockwise from north; UINT16_MAX: unknown.
            let heading_deg = (p.hdg != u16::MAX && p.hdg < 36_000).then(|| f64::from(p.hdg) / 100.0);
            Ok(Some(Telemetry::Position {
                sysid,
                fix: PositionFix {
                    lat_deg,
                    lon_deg,
                    alt_msl: f64::from(p.alt) / 1000.0,
                    // vx north, vy east, cm/s.
                    vn: f64::from(p.vx) / 100.0,
                    ve: f64::from(p.vy) / 100.0,
                    heading_deg,
                    sender_ms: u64::from(p.time_boot_ms),
                },
            }))
        }
        MavMessage::FOLLOW_TARGET(f) => {
            // est_capabilities: bit 0 position, bit 1 velocity. A track
            // without velocity has no heading or speed for the state.
            if f.est_capabilities & 0b11 != 0b11 {
                return Err(format!(
                    "FOLLOW_TARGET.est_capabilities = {:#04b}: needs position and velocity (bits 0 and 1)",
                    f.est_capabilities
                ));
            }
            let (lat_deg, lon_deg) = lat_lon(f.lat, f.lon, "FOLLOW_TARGET")?;
            Ok(Some(Telemetry::Position {
                sysid,
                fix: PositionFix {
                    lat_deg,
                    lon_deg,
                    alt_msl: finite(f64::from(f.alt), "FOLLOW_TARGET.alt")?,
                    vn: finite(f64::from(f.vel[0]), "FOLLOW_TARGET.vel[0]")?,
                    ve: finite(f64::from(f.vel[1]), "FOLLOW_TARGET.vel[1]")?,
                    heading_deg: None,
                    sender_ms: f.timestamp,
                },
            }))
        }
        MavMessage::ATTITUDE(a) => Ok(Some(Telemetry::Attitude {
            sysid,
            fix: AttitudeFix {
                roll: finite(f64::from(a.roll), "ATTITUDE.roll")?,
                yaw: finite(f64::from(a.yaw), "ATTITUDE.yaw")?,
                sender_ms: u64::from(a.time_boot_ms),
            },
        })),
        _ => Ok(None),
    }
}

/// The attitude quaternion (w, x, y, z) of roll, pitch and yaw (rad;
/// NED to body FRD, ZYX Euler order as MAVLink defines it).
pub fn quaternion(roll: f64, pitch: f64, yaw: f64) -> [f32; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        (cr * cp * cy + sr * sp * sy) as f32,
        (sr * cp * cy - cr * sp * sy) as f32,
        (cr * sp * cy + sr * cp * sy) as f32,
        (cr * cp * sy - sr * sp * cy) as f32,
    ]
}

/// How setpoints are formed, beyond the roll.
#[derive(Debug, Clone, Copy)]
pub struct SetpointStyle {
    pub pitch_rad: f64,
    /// `None`: THROTTLE_IGNORE, the autopilot keeps its throttle.
    pub thrust: Option<f32>,
    pub target_component: u8,
}

/// SET_ATTITUDE_TARGET: attitude from roll (and the configured pitch, yaw
/// as the aircraft last reported), body rates ignored.
pub fn set_attitude_target(
    style: &SetpointStyle,
    target_system: u8,
    time_boot_ms: u32,
    roll_rad: f64,
    yaw_rad: f64,
) -> MavMessage {
    let mut mask = common::AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
        | common::AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        | common::AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE;
    if style.thrust.is_none() {
        mask |= common::AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE;
    }
    MavMessage::SET_ATTITUDE_TARGET(common::SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        target_system,
        target_component: style.target_component,
        type_mask: mask,
        q: quaternion(roll_rad, style.pitch_rad, yaw_rad),
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: style.thrust.unwrap_or(0.0),
    })
}

/// STATUSTEXT at CRITICAL severity (an alarm a ground station shows),
/// cut to the message's 50 bytes at a character boundary.
pub fn statustext(text: &str) -> MavMessage {
    let mut end = text.len().min(50);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(common::STATUSTEXT_DATA {
        severity: common::MavSeverity::MAV_SEVERITY_CRITICAL,
        text: text[..end].into(),
    })
}

/// HEARTBEAT of an onboard controller (PX4 expects one from an offboard
/// source; ground stations list us by it).
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(common::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: common::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: common::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: common::MavModeFlag::empty(),
        system_status: common::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// The UDP endpoint.
pub struct Link {
    socket: UdpSocket,
    header: MavHeader,
    buf: Vec<u8>,
}

/// Resolves `HOST:PORT`, naming the flag on failure.
pub fn resolve(addr: &str, flag: &str) -> Result<SocketAddr> {
    addr.to_socket_addrs()
        .with_context(|| format!("{flag} `{addr}`: not a HOST:PORT address"))?
        .next()
        .with_context(|| format!("{flag} `{addr}`: resolves to no address"))
}

impl Link {
    pub fn bind(listen: &str, own_sysid: u8) -> Result<Link> {
        let addr = resolve(listen, "--listen")?;
        let socket = UdpSocket::bind(addr).with_context(|| format!("--listen {listen}: cannot bind"))?;
        Ok(Link {
            socket,
            header: MavHeader {
                system_id: own_sysid,
                // MAV_COMP_ID_ONBOARD_COMPUTER.
                component_id: 191,
                sequence: 0,
            },
            buf: vec![0u8; 65_536],
        })
    }

    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.socket.local_addr()?)
    }

    /// Waits at most `timeout` for one datagram: its bytes and sender.
    pub fn recv(&mut self, timeout: Duration) -> Result<Option<(&[u8], SocketAddr)>> {
        // A zero timeout would mean "block forever" to the socket.
        self.socket
            .set_read_timeout(Some(timeout.max(Duration::from_micros(100))))?;
        match self.socket.recv_from(&mut self.buf) {
            Ok((n, from)) => Ok(Some((&self.buf[..n], from))),
            // Timeout, or a signal (SIGINT) interrupting the wait.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                Ok(None)
            }
            // An ICMP "port unreachable" from an earlier send surfaces on
            // the next receive on Linux: a peer gone, not our failure.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(None),
            Err(e) => Err(e).context("receiving MAVLink"),
        }
    }

    /// Sends one message as MAVLink 2; a send error is reported, not fatal
    /// (the link may come back).
    pub fn send(&mut self, to: SocketAddr, msg: &MavMessage) -> std::io::Result<()> {
        let mut frame = Vec::with_capacity(64);
        mavlink::write_versioned_msg(&mut frame, MavlinkVersion::V2, self.header, msg)
            .map_err(|e| std::io::Error::other(e.to_string()))?;
        self.header.sequence = self.header.sequence.wrapping_add(1);
        self.socket.send_to(&frame, to).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(sysid: u8, m: &MavMessage) -> Vec<u8> {
        let mut v = Vec::new();
        let h = MavHeader {
            system_id: sysid,
            component_id: 1,
            sequence: 7,
        };
        mavlink::write_versioned_msg(&mut v, MavlinkVersion::V2, h, m).unwrap();
        v
    }

    fn gpi(lat: i32, lon: i32) -> MavMessage {
        MavMessage::GLOBAL_POSITION_INT(common::GLOBAL_POSITION_INT_DATA {
            time_boot_ms: 1234,
            lat,
            lon,
            alt: 100_000,
            relative_alt: 40_000,
            vx: 1800,
            vy: -50,
            vz: 0,
            hdg: 35_990,
        })
    }

    #[test]
    fn telemetry_in_si_units() {
        let p = parse_datagram(&frame(2, &gpi(470_000_000, 80_000_000)));
        assert!(!p.garbage);
        let Telemetry::Position { sysid, fix } = p.telemetry[0] else {
            panic!("{p:?}")
        };
        assert_eq!(sysid, 2);
        assert!((fix.lat_deg - 47.0).abs() < 1e-9 && (fix.alt_msl - 100.0).abs() < 1e-9);
        assert_eq!((fix.vn, fix.ve, fix.heading_deg), (18.0, -0.5, Some(359.9)));
    }

    #[test]
    fn garbage_and_bad_values_are_counted_not_used() {
        assert!(parse_datagram(b"").garbage);
        assert!(parse_datagram(&[0xFD; 300]).garbage);
        let mut f = frame(1, &gpi(470_000_000, 80_000_000));
        let n = f.len();
        f[n - 3] ^= 0xFF; // payload byte: the CRC no longer matches
        assert!(parse_datagram(&f).garbage);
        assert!(parse_datagram(&f[..n / 2]).garbage, "truncated frame");
        let bad = parse_datagram(&frame(1, &gpi(950_000_000, 0)));
        assert!(!bad.garbage && bad.telemetry.is_empty());
        assert!(
            bad.invalid[0].contains("GLOBAL_POSITION_INT.lat"),
            "{:?}",
            bad.invalid
        );
        // A heartbeat is valid MAVLink we do not use.
        let hb = parse_datagram(&frame(1, &heartbeat()));
        assert_eq!((hb.other, hb.garbage), (1, false));
        // Noise around a good frame does not hide it.
        let mut noisy = vec![0x55u8; 40];
        noisy.extend(frame(1, &gpi(470_000_000, 80_000_000)));
        noisy.extend([0xFE, 0x09, 0x00]);
        assert_eq!(parse_datagram(&noisy).telemetry.len(), 1);
    }

    #[test]
    fn roll_only_quaternion() {
        let q = quaternion(15f64.to_radians(), 0.0, 0.0);
        let roll = (2.0 * (q[0] * q[1] + q[2] * q[3])).atan2(1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]));
        assert!((f64::from(roll) - 15f64.to_radians()).abs() < 1e-6);
        assert_eq!((q[2], q[3]), (0.0, 0.0));
        let m = set_attitude_target(
            &SetpointStyle {
                pitch_rad: 0.0,
                thrust: None,
                target_component: 1,
            },
            2,
            10,
            0.2,
            0.0,
        );
        let MavMessage::SET_ATTITUDE_TARGET(d) = m else {
            panic!()
        };
        assert_eq!(d.type_mask.bits(), 0b0100_0111);
        assert_eq!(d.target_system, 2);
    }
}
