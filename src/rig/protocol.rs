//! The rig link's wire format, version 1 (`shared/spec/rig-protocol.md`):
//! COBS-framed packets ending in 0x00, each `ver | seq u16 | type | payload |
//! CRC-32C`, all little-endian. Both ends (the console's link, the firmware
//! emulator) use this one module, so they cannot disagree. It depends on
//! nothing else in the crate, so the fuzz target (`fuzz/`) builds it alone.

use thiserror::Error;

pub const VERSION: u8 = 1;
/// The firmware drops a valid-looking frame whose seq is not newer than this
/// window, so duplicated, replayed or reordered older frames never act.
pub const SEQ_WINDOW: u16 = 32767;
/// Full scale of a MOTION or STATUS velocity.
pub const FULL_SCALE: i16 = 32767;
/// The longest decoded frame (CONFIG: 4 + 36 + 4); longer runs of bytes
/// between delimiters are garbage and are dropped without buffering them.
pub const MAX_DECODED: usize = 4 + CONFIG_LEN + 4;
/// COBS adds at most one byte per 254.
pub const MAX_ENCODED: usize = MAX_DECODED + MAX_DECODED / 254 + 2;

const CONFIG_LEN: usize = 3 * 12;
const STATUS_LEN: usize = 2 + 1 + 1 + 12 + 6 + 1;

/// Per-axis motion settings the firmware runs with (CONFIG payload).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AxisConfig {
    /// Top speed, steps/s, at a full-scale MOTION value.
    pub max_speed: u16,
    /// Acceleration and deceleration, steps/s^2.
    pub acceleration: u16,
    /// Soft limits, steps.
    pub min_position: i32,
    pub max_position: i32,
}

impl Default for AxisConfig {
    fn default() -> Self {
        Self { max_speed: 2000, acceleration: 8000, min_position: -100_000, max_position: 100_000 }
    }
}

/// The firmware's state byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RigState {
    Disarmed = 0,
    Armed = 1,
    Fault = 2,
}

/// A latched fault (spec table "Faults").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FaultCode {
    None = 0,
    Watchdog = 1,
    Link = 2,
    Limit = 3,
    Stop = 4,
    Reset = 5,
}

impl FaultCode {
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::None => "NONE",
            FaultCode::Watchdog => "WATCHDOG",
            FaultCode::Link => "LINK",
            FaultCode::Limit => "LIMIT",
            FaultCode::Stop => "STOP",
            FaultCode::Reset => "RESET",
        }
    }

    fn from_u8(v: u8) -> Option<FaultCode> {
        Some(match v {
            0 => FaultCode::None,
            1 => FaultCode::Watchdog,
            2 => FaultCode::Link,
            3 => FaultCode::Limit,
            4 => FaultCode::Stop,
            5 => FaultCode::Reset,
            _ => return None,
        })
    }
}

impl std::fmt::Display for FaultCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// STATUS flags.
pub const FLAG_POSITIONS_VALID: u8 = 1 << 3;
const FLAGS_USED: u8 = 0x0f;

/// The firmware's report (STATUS payload).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status {
    /// seq of the last console frame the firmware accepted.
    pub echo_seq: u16,
    pub state: RigState,
    pub fault: FaultCode,
    /// Steps: translation, rotation, knob.
    pub positions: [i32; 3],
    /// Same scale as MOTION.
    pub velocities: [i16; 3],
    /// Bits 0..2 limit switch per axis, bit 3 positions valid.
    pub flags: u8,
}

impl Status {
    pub fn limit_switch(&self, axis: usize) -> bool {
        axis < 3 && self.flags & (1 << axis) != 0
    }
    pub fn positions_valid(&self) -> bool {
        self.flags & FLAG_POSITIONS_VALID != 0
    }
}

/// Every message of the protocol, both directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Message {
    Arm,
    /// Velocity setpoints, -32767..=32767 of each axis's top speed.
    Motion([i16; 3]),
    Stop,
    /// Axis mask: bit 0 translation, 1 rotation, 2 knob.
    Home(u8),
    Config([AxisConfig; 3]),
    Ping,
    Status(Status),
}

impl Message {
    pub fn type_byte(&self) -> u8 {
        match self {
            Message::Arm => 0x01,
            Message::Motion(_) => 0x02,
            Message::Stop => 0x03,
            Message::Home(_) => 0x04,
            Message::Config(_) => 0x05,
            Message::Ping => 0x06,
            Message::Status(_) => 0x81,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Message::Arm => "ARM",
            Message::Motion(_) => "MOTION",
            Message::Stop => "STOP",
            Message::Home(_) => "HOME",
            Message::Config(_) => "CONFIG",
            Message::Ping => "PING",
            Message::Status(_) => "STATUS",
        }
    }

    /// True when every field is within the spec's ranges, so that an encoder
    /// never puts on the wire what a receiver must drop.
    pub fn in_range(&self) -> bool {
        match self {
            Message::Motion(v) => v.iter().all(|x| *x >= -FULL_SCALE),
            Message::Home(mask) => *mask <= 7,
            Message::Config(c) => c.iter().all(|a| a.min_position <= a.max_position),
            Message::Status(s) => s.velocities.iter().all(|x| *x >= -FULL_SCALE) && s.flags & !FLAGS_USED == 0,
            Message::Arm | Message::Stop | Message::Ping => true,
        }
    }
}

/// One decoded frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Packet {
    pub seq: u16,
    pub message: Message,
}

/// Why a frame was dropped; each has its own counter.
#[derive(Clone, Copy, Debug, Error, PartialEq, Eq, Hash)]
pub enum DecodeError {
    #[error("bad COBS framing")]
    Framing,
    #[error("frame too short")]
    Short,
    #[error("frame longer than any message")]
    Overlong,
    #[error("bad CRC")]
    Crc,
    #[error("unknown protocol version {0}")]
    Version(u8),
    #[error("unknown frame type {0:#04x}")]
    Type(u8),
    #[error("wrong payload length for type {0:#04x}")]
    Length(u8),
    #[error("a value out of range")]
    Range,
}

fn payload_len(ty: u8) -> Option<usize> {
    Some(match ty {
        0x01 | 0x03 | 0x06 => 0,
        0x02 => 6,
        0x04 => 1,
        0x05 => CONFIG_LEN,
        0x81 => STATUS_LEN,
        _ => return None,
    })
}

fn i16_at(b: &[u8], i: usize) -> i16 {
    i16::from_le_bytes([b[i], b[i + 1]])
}
fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[i], b[i + 1]])
}
fn i32_at(b: &[u8], i: usize) -> i32 {
    i32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]])
}

/// The decoded bytes of a packet (before COBS), CRC included.
pub fn to_bytes(p: &Packet) -> Vec<u8> {
    let mut b = Vec::with_capacity(MAX_DECODED);
    b.push(VERSION);
    b.extend_from_slice(&p.seq.to_le_bytes());
    b.push(p.message.type_byte());
    match &p.message {
        Message::Arm | Message::Stop | Message::Ping => {}
        Message::Motion(v) => v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes())),
        Message::Home(m) => b.push(*m),
        Message::Config(c) => {
            for a in c {
                b.extend_from_slice(&a.max_speed.to_le_bytes());
                b.extend_from_slice(&a.acceleration.to_le_bytes());
                b.extend_from_slice(&a.min_position.to_le_bytes());
                b.extend_from_slice(&a.max_position.to_le_bytes());
            }
        }
        Message::Status(s) => {
            b.extend_from_slice(&s.echo_seq.to_le_bytes());
            b.push(s.state as u8);
            b.push(s.fault as u8);
            s.positions.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
            s.velocities.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
            b.push(s.flags);
        }
    }
    let crc = crc32c::crc32c(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    b
}

/// A packet as it goes on the wire: COBS-encoded, then the 0x00 delimiter.
pub fn encode(p: &Packet) -> Vec<u8> {
    let mut w = cobs::encode_vec(&to_bytes(p));
    w.push(0);
    w
}

/// Parses decoded (un-COBSed) bytes: checks CRC, version, type, length, range.
pub fn from_bytes(b: &[u8]) -> Result<Packet, DecodeError> {
    if b.len() < 8 {
        return Err(DecodeError::Short);
    }
    if b.len() > MAX_DECODED {
        return Err(DecodeError::Overlong);
    }
    let (body, crc) = b.split_at(b.len() - 4);
    if crc32c::crc32c(body) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]) {
        return Err(DecodeError::Crc);
    }
    if body[0] != VERSION {
        return Err(DecodeError::Version(body[0]));
    }
    let seq = u16_at(body, 1);
    let ty = body[3];
    let want = payload_len(ty).ok_or(DecodeError::Type(ty))?;
    let p = &body[4..];
    if p.len() != want {
        return Err(DecodeError::Length(ty));
    }
    let message = match ty {
        0x01 => Message::Arm,
        0x02 => Message::Motion([i16_at(p, 0), i16_at(p, 2), i16_at(p, 4)]),
        0x03 => Message::Stop,
        0x04 => Message::Home(p[0]),
        0x05 => {
            let a = |i: usize| AxisConfig { max_speed: u16_at(p, i), acceleration: u16_at(p, i + 2), min_position: i32_at(p, i + 4), max_position: i32_at(p, i + 8) };
            Message::Config([a(0), a(12), a(24)])
        }
        0x06 => Message::Ping,
        _ => {
            // 0x81, the only other type payload_len knows.
            let state = match p[2] {
                0 => RigState::Disarmed,
                1 => RigState::Armed,
                2 => RigState::Fault,
                _ => return Err(DecodeError::Range),
            };
            let fault = FaultCode::from_u8(p[3]).ok_or(DecodeError::Range)?;
            Message::Status(Status { echo_seq: u16_at(p, 0), state, fault, positions: [i32_at(p, 4), i32_at(p, 8), i32_at(p, 12)], velocities: [i16_at(p, 16), i16_at(p, 18), i16_at(p, 20)], flags: p[22] })
        }
    };
    if !message.in_range() {
        return Err(DecodeError::Range);
    }
    Ok(Packet { seq, message })
}

/// Decodes one COBS frame, the delimiter already removed.
pub fn decode(frame: &[u8]) -> Result<Packet, DecodeError> {
    if frame.len() > MAX_ENCODED {
        return Err(DecodeError::Overlong);
    }
    let raw = cobs::decode_vec(frame).map_err(|_| DecodeError::Framing)?;
    from_bytes(&raw)
}

/// Splits a byte stream at the 0x00 delimiters and decodes each frame.
/// Never buffers more than one frame's worth: a longer run is dropped whole.
#[derive(Debug, Default)]
pub struct FrameReader {
    buf: Vec<u8>,
    overlong: bool,
}

impl FrameReader {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes; calls `out` once per complete frame, good or bad. Empty
    /// frames (two delimiters in a row, as a sender may use to resync) are
    /// skipped silently.
    pub fn push(&mut self, bytes: &[u8], mut out: impl FnMut(Result<Packet, DecodeError>)) {
        for &byte in bytes {
            if byte == 0 {
                if self.overlong {
                    out(Err(DecodeError::Overlong));
                } else if !self.buf.is_empty() {
                    out(decode(&self.buf));
                }
                self.buf.clear();
                self.overlong = false;
            } else if self.buf.len() >= MAX_ENCODED {
                self.overlong = true;
            } else {
                self.buf.push(byte);
            }
        }
    }
}

/// The seq window of the receiving end: a frame is accepted only when
/// `(seq - last) mod 65536` is in 1..=32767. Before the first frame, any seq
/// is accepted (the firmware has just started and knows no history).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SeqWindow {
    last: Option<u16>,
}

impl SeqWindow {
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether `seq` is newer than the last accepted one. Does not record it.
    pub fn is_fresh(&self, seq: u16) -> bool {
        match self.last {
            None => true,
            Some(last) => (1..=SEQ_WINDOW).contains(&seq.wrapping_sub(last)),
        }
    }

    /// Records `seq` if fresh; true when it was.
    pub fn accept(&mut self, seq: u16) -> bool {
        let ok = self.is_fresh(seq);
        if ok {
            self.last = Some(seq);
        }
        ok
    }

    /// Forgets the history: the next seq is accepted whatever it is.
    pub fn reset(&mut self) {
        self.last = None;
    }

    pub fn last(&self) -> Option<u16> {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arb_axis() -> impl Strategy<Value = AxisConfig> {
        (any::<u16>(), any::<u16>(), any::<i32>(), any::<i32>()).prop_map(|(s, a, x, y)| AxisConfig { max_speed: s, acceleration: a, min_position: x.min(y), max_position: x.max(y) })
    }

    fn arb_vel() -> impl Strategy<Value = i16> {
        -FULL_SCALE..=FULL_SCALE
    }

    fn arb_message() -> impl Strategy<Value = Message> {
        prop_oneof![
            Just(Message::Arm),
            Just(Message::Stop),
            Just(Message::Ping),
            [arb_vel(), arb_vel(), arb_vel()].prop_map(Message::Motion),
            (0u8..=7).prop_map(Message::Home),
            [arb_axis(), arb_axis(), arb_axis()].prop_map(Message::Config),
            (any::<u16>(), 0u8..3, 0u8..6, any::<[i32; 3]>(), [arb_vel(), arb_vel(), arb_vel()], 0u8..16).prop_map(|(e, st, f, positions, velocities, flags)| {
                let state = [RigState::Disarmed, RigState::Armed, RigState::Fault][st as usize];
                let fault = FaultCode::from_u8(f).unwrap_or(FaultCode::None);
                Message::Status(Status { echo_seq: e, state, fault, positions, velocities, flags })
            }),
        ]
    }

    fn arb_packet() -> impl Strategy<Value = Packet> {
        (any::<u16>(), arb_message()).prop_map(|(seq, message)| Packet { seq, message })
    }

    fn read_all(bytes: &[u8]) -> (Vec<Packet>, usize) {
        let mut r = FrameReader::new();
        let (mut ok, mut bad) = (Vec::new(), 0);
        r.push(bytes, |x| match x {
            Ok(p) => ok.push(p),
            Err(_) => bad += 1,
        });
        (ok, bad)
    }

    proptest! {
        #[test]
        fn any_frame_encodes_and_decodes_to_itself(p in arb_packet()) {
            let w = encode(&p);
            prop_assert_eq!(*w.last().unwrap(), 0);
            prop_assert!(!w[..w.len() - 1].contains(&0));
            prop_assert!(w.len() <= MAX_ENCODED + 1);
            prop_assert_eq!(decode(&w[..w.len() - 1]), Ok(p));
            let (ok, bad) = read_all(&w);
            prop_assert_eq!(ok, vec![p]);
            prop_assert_eq!(bad, 0);
        }

        #[test]
        fn any_single_byte_corruption_is_rejected(
            p in arb_packet(), q in arb_packet(), at in any::<prop::sample::Index>(), x in 1u8..=255
        ) {
            // Frame p followed by frame q; corrupt one byte of p's frame,
            // its delimiter included. p must never come out, and nothing
            // but q may.
            let mut w = encode(&p);
            let i = at.index(w.len());
            w[i] ^= x;
            w.extend(encode(&q));
            let (ok, _) = read_all(&w);
            prop_assert!(ok.iter().all(|r| *r == q), "corruption at {} let through {:?}", i, ok);
            prop_assert!(!ok.contains(&p) || p == q);
        }

        #[test]
        fn random_bytes_never_panic_and_are_counted(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
            let mut r = FrameReader::new();
            let mut n = 0;
            r.push(&bytes, |_| n += 1);
            prop_assert!(n <= bytes.iter().filter(|b| **b == 0).count());
        }

        #[test]
        fn seq_window_accepts_newer_and_drops_older(last in any::<u16>(), d in any::<u16>()) {
            let mut w = SeqWindow::new();
            prop_assert!(w.accept(last));
            let seq = last.wrapping_add(d);
            let fresh = (1..=32767).contains(&d);
            prop_assert_eq!(w.accept(seq), fresh);
            // A duplicate of whatever was last accepted is always dropped.
            let l = w.last().unwrap();
            prop_assert!(!w.accept(l));
        }
    }

    #[test]
    fn every_single_byte_corruption_of_each_type_is_rejected() {
        // Exhaustive, not sampled: each position, each of the 255 changes.
        let s = Status { echo_seq: 0x1234, state: RigState::Armed, fault: FaultCode::None, positions: [0, -5, 1 << 20], velocities: [0, 300, -32767], flags: 9 };
        let msgs = [Message::Arm, Message::Motion([0, 32767, -1]), Message::Home(5), Message::Config([AxisConfig::default(); 3]), Message::Status(s)];
        for m in msgs {
            let p = Packet { seq: 0x00ff, message: m };
            let w = encode(&p);
            for i in 0..w.len() {
                for x in 1..=255u8 {
                    let mut c = w.clone();
                    c[i] ^= x;
                    let (ok, _) = read_all(&c);
                    assert!(ok.is_empty(), "{} corrupted at {i} by {x:#x} decoded as {ok:?}", m.name());
                }
            }
        }
    }

    #[test]
    fn out_of_range_values_are_dropped() {
        let mut b = to_bytes(&Packet { seq: 1, message: Message::Home(1) });
        b[4] = 8; // mask bit 3 names no axis
        let n = b.len();
        let crc = crc32c::crc32c(&b[..n - 4]);
        b[n - 4..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(from_bytes(&b), Err(DecodeError::Range));

        let mut b = to_bytes(&Packet { seq: 1, message: Message::Motion([0, 0, 0]) });
        b[4..6].copy_from_slice(&i16::MIN.to_le_bytes());
        let n = b.len();
        let crc = crc32c::crc32c(&b[..n - 4]);
        b[n - 4..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(from_bytes(&b), Err(DecodeError::Range));
    }

    #[test]
    fn unknown_version_type_and_length_are_named() {
        let fix = |mut b: Vec<u8>| {
            let n = b.len();
            let crc = crc32c::crc32c(&b[..n - 4]);
            b[n - 4..].copy_from_slice(&crc.to_le_bytes());
            b
        };
        let base = to_bytes(&Packet { seq: 7, message: Message::Ping });
        let mut v = base.clone();
        v[0] = 2;
        assert_eq!(from_bytes(&fix(v)), Err(DecodeError::Version(2)));
        let mut t = base.clone();
        t[3] = 0x42;
        assert_eq!(from_bytes(&fix(t)), Err(DecodeError::Type(0x42)));
        let mut l = base.clone();
        l.insert(4, 0);
        assert_eq!(from_bytes(&fix(l)), Err(DecodeError::Length(0x06)));
    }

    #[test]
    fn seq_window_wraps() {
        let mut w = SeqWindow::new();
        assert!(w.accept(65535));
        assert!(w.accept(0));
        assert!(!w.accept(65535));
        assert!(w.accept(32767));
        assert!(!w.accept(32767u16.wrapping_add(32768)));
    }
}
