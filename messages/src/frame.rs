//! What crosses between hosts (the bridge node's frames): one frame per bus sample, and the
//! receiving side's account of the frames' sequence numbers. Nothing here touches Zenoh.
//!
//! A frame is the bridge's own header (magic, format version, stream, the sending bridge's
//! epoch and its sequence number on that stream), the sample's [`TickHeader`] as its sender
//! wrote it, and the sample's items in the stream's byte form. Every multi-byte field is
//! little-endian. Frames that are not whole, of another version or of another stream are
//! refused with the reason, never half-read.

use std::collections::BTreeSet;

use crate::{Metric, ReplayStatus, TickHeader, Transition};

pub const MAGIC: u32 = u32::from_le_bytes(*b"SOSB");
pub const VERSION: u16 = 1;
/// Magic, version, stream, padding, epoch, sequence number, then the tick header (32 bytes)
/// and the item count.
pub const FRAME_HEADER: usize = 4 + 2 + 1 + 1 + 8 + 8 + 32 + 4;

/// The streams a bridge carries, with their direction: actor hosts send transitions and
/// metrics, the learner host sends weights and the replay's status.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stream {
    Transition = 1,
    Metrics = 2,
    Weights = 3,
    HighWeights = 4,
    ReplayStatus = 5,
}

impl Stream {
    pub const ALL: [Stream; 5] = [
        Stream::Transition,
        Stream::Metrics,
        Stream::Weights,
        Stream::HighWeights,
        Stream::ReplayStatus,
    ];

    /// The stream's name in Zenoh keys and messages.
    pub fn name(self) -> &'static str {
        match self {
            Stream::Transition => "transition",
            Stream::Metrics => "metrics",
            Stream::Weights => "weights",
            Stream::HighWeights => "high_weights",
            Stream::ReplayStatus => "replay_status",
        }
    }

    /// Whether the actor hosts send it (else the learner host does).
    pub fn from_actors(self) -> bool {
        matches!(self, Stream::Transition | Stream::Metrics)
    }

    /// Whether every message must arrive: a slow link holds the senders back instead of
    /// dropping. Weights and the status may drop to the newest.
    pub fn lossless(self) -> bool {
        self.from_actors()
    }

    fn from_u8(b: u8) -> Option<Stream> {
        Stream::ALL.into_iter().find(|s| *s as u8 == b)
    }
}

/// A stream's items in their byte form.
pub trait Item: Sized + Copy {
    /// Appends this item's bytes.
    fn put(&self, out: &mut Vec<u8>);
    /// Reads one item from the front of `b`: the item and the bytes it took.
    fn take(b: &[u8]) -> Option<(Self, usize)>;
}

/// A transition: its compact bytes ([`Transition::encode`]) after their length.
impl Item for Transition {
    fn put(&self, out: &mut Vec<u8>) {
        let at = out.len();
        out.extend_from_slice(&[0, 0]);
        self.encode(out);
        let n = (out.len() - at - 2) as u16;
        out[at..at + 2].copy_from_slice(&n.to_le_bytes());
    }

    fn take(b: &[u8]) -> Option<(Self, usize)> {
        let n = u16::from_le_bytes(b.get(..2)?.try_into().ok()?) as usize;
        Some((Transition::decode(b.get(2..2 + n)?)?, 2 + n))
    }
}

impl Item for f32 {
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }

    fn take(b: &[u8]) -> Option<(Self, usize)> {
        Some((f32::from_le_bytes(b.get(..4)?.try_into().ok()?), 4))
    }
}

/// Little-endian reading from the front of a byte slice.
struct Reader<'a>(&'a [u8], usize);

impl Reader<'_> {
    fn bytes<const N: usize>(&mut self) -> Option<[u8; N]> {
        let out = self.0.get(self.1..self.1 + N)?.try_into().ok()?;
        self.1 += N;
        Some(out)
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.bytes::<1>()?[0])
    }
    fn u16(&mut self) -> Option<u16> {
        self.bytes().map(u16::from_le_bytes)
    }
    fn u32(&mut self) -> Option<u32> {
        self.bytes().map(u32::from_le_bytes)
    }
    fn u64(&mut self) -> Option<u64> {
        self.bytes().map(u64::from_le_bytes)
    }
    fn f32(&mut self) -> Option<f32> {
        self.bytes().map(f32::from_le_bytes)
    }
}

/// A metric record: every field of the wire struct in order.
impl Item for Metric {
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&[self.kind, self.node, self.order, self.success]);
        for v in [self.pid, self.steps] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.ret.to_le_bytes());
        for v in [
            self.episode,
            self.tick,
            self.start_unix_ms,
            self.end_unix_ms,
        ]
        .into_iter()
        .chain(self.counters)
        {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in [self.tick_p50_us, self.tick_p99_us] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in self.values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn take(b: &[u8]) -> Option<(Self, usize)> {
        let mut r = Reader(b, 0);
        let m = Metric {
            kind: r.u8()?,
            node: r.u8()?,
            order: r.u8()?,
            success: r.u8()?,
            pid: r.u32()?,
            steps: r.u32()?,
            ret: r.f32()?,
            episode: r.u64()?,
            tick: r.u64()?,
            start_unix_ms: r.u64()?,
            end_unix_ms: r.u64()?,
            counters: [r.u64()?, r.u64()?, r.u64()?, r.u64()?],
            tick_p50_us: r.u32()?,
            tick_p99_us: r.u32()?,
            values: [r.f32()?, r.f32()?, r.f32()?, r.f32()?],
        };
        Some((m, r.1))
    }
}

impl Item for ReplayStatus {
    fn put(&self, out: &mut Vec<u8>) {
        for v in [
            self.inserts,
            self.samples,
            self.size,
            self.unix_ms,
            self.high_env_steps,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(self.accepting);
    }

    fn take(b: &[u8]) -> Option<(Self, usize)> {
        let mut r = Reader(b, 0);
        let s = ReplayStatus {
            inserts: r.u64()?,
            samples: r.u64()?,
            size: r.u64()?,
            unix_ms: r.u64()?,
            high_env_steps: r.u64()?,
            accepting: r.u8()?,
            _pad: [0; 7],
        };
        Some((s, r.1))
    }
}

/// One frame's header, as read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameHead {
    pub stream: Stream,
    /// The sending bridge's incarnation: a restarted bridge numbers its frames afresh.
    pub epoch: u64,
    /// The frame's number on its stream within the epoch, from 1.
    pub seq: u64,
    pub header: TickHeader,
    pub count: usize,
}

/// Writes a frame of `items` into `out` (cleared first).
pub fn encode<T: Item>(
    out: &mut Vec<u8>,
    stream: Stream,
    epoch: u64,
    seq: u64,
    header: &TickHeader,
    items: &[T],
) {
    out.clear();
    out.extend_from_slice(&MAGIC.to_le_bytes());
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&[stream as u8, 0]);
    for v in [
        epoch,
        seq,
        header.tick,
        header.run_id,
        header.policy_version,
    ] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for v in [header.sender_pid, header.origin, items.len() as u32] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for item in items {
        item.put(out);
    }
}

/// Why a frame was refused.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("not a bridge frame (bad magic or shorter than its header)")]
    NotAFrame,
    #[error("bridge frame format {0}, this bridge reads {VERSION}")]
    Version(u16),
    #[error("a {got:?} frame on the {want:?} stream")]
    WrongStream { want: Stream, got: u8 },
    #[error("the frame's items are damaged or cut short")]
    Items,
}

/// Reads a frame of stream `want`: its header, with its items appended to `items` (cleared
/// first). A frame that does not read whole leaves `items` empty.
pub fn decode<T: Item>(
    b: &[u8],
    want: Stream,
    items: &mut Vec<T>,
) -> Result<FrameHead, FrameError> {
    items.clear();
    let mut r = Reader(b, 0);
    if b.len() < FRAME_HEADER || r.u32() != Some(MAGIC) {
        return Err(FrameError::NotAFrame);
    }
    let version = r.u16().ok_or(FrameError::NotAFrame)?;
    if version != VERSION {
        return Err(FrameError::Version(version));
    }
    let code = r.u8().ok_or(FrameError::NotAFrame)?;
    let stream = Stream::from_u8(code)
        .filter(|s| *s == want)
        .ok_or(FrameError::WrongStream { want, got: code })?;
    let _pad = r.u8();
    let (epoch, seq) = (
        r.u64().ok_or(FrameError::NotAFrame)?,
        r.u64().ok_or(FrameError::NotAFrame)?,
    );
    let (tick, run_id, policy_version) = (
        r.u64().ok_or(FrameError::NotAFrame)?,
        r.u64().ok_or(FrameError::NotAFrame)?,
        r.u64().ok_or(FrameError::NotAFrame)?,
    );
    let (sender_pid, origin, count) = (
        r.u32().ok_or(FrameError::NotAFrame)?,
        r.u32().ok_or(FrameError::NotAFrame)?,
        r.u32().ok_or(FrameError::NotAFrame)? as usize,
    );
    let mut at = r.1;
    for _ in 0..count {
        let Some((item, n)) = T::take(&b[at..]) else {
            items.clear();
            return Err(FrameError::Items);
        };
        items.push(item);
        at += n;
    }
    if at != b.len() {
        items.clear();
        return Err(FrameError::Items);
    }
    Ok(FrameHead {
        stream,
        epoch,
        seq,
        header: TickHeader {
            tick,
            run_id,
            policy_version,
            sender_pid,
            origin,
        },
        count,
    })
}

/// What the receiving side makes of a frame's sequence number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arrival {
    /// The next one, or one after a gap (counted): publish it.
    InOrder,
    /// One counted missing before, arriving late (recovered): publish it.
    Late,
    /// One published already: drop it.
    Duplicate,
}

/// The receiving side's account of one sender's stream: gaps, duplicates and reorders, by
/// the frames' sequence numbers. A new epoch (the sending bridge restarted) starts afresh; so
/// does the first frame this receiver sees (it may have joined late: what came before went to
/// an earlier receiver, and the replay's tick count says whether it arrived).
#[derive(Clone, Debug, Default)]
pub struct Sequence {
    epoch: Option<u64>,
    next: u64,
    /// Numbers counted missing, kept to tell a late frame from a duplicate (bounded: beyond
    /// `MAX_MISSING` the oldest are forgotten and stay counted as gaps).
    missing: BTreeSet<u64>,
    pub gaps: u64,
    pub duplicates: u64,
    pub reorders: u64,
    /// Frames of earlier epochs that arrived after a newer one (dropped).
    pub stale: u64,
}

const MAX_MISSING: usize = 1 << 16;

impl Sequence {
    pub fn arrive(&mut self, epoch: u64, seq: u64) -> Arrival {
        match self.epoch {
            Some(e) if e == epoch => {}
            Some(e) if epoch < e => {
                self.stale += 1;
                return Arrival::Duplicate;
            }
            _ => {
                (self.epoch, self.next) = (Some(epoch), seq + 1);
                self.missing.clear();
                return Arrival::InOrder;
            }
        }
        if seq == self.next {
            self.next += 1;
            Arrival::InOrder
        } else if seq > self.next {
            self.gaps += seq - self.next;
            for s in self.next..seq {
                if self.missing.len() >= MAX_MISSING {
                    self.missing.pop_first();
                }
                self.missing.insert(s);
            }
            self.next = seq + 1;
            Arrival::InOrder
        } else if self.missing.remove(&seq) {
            self.gaps -= 1;
            self.reorders += 1;
            Arrival::Late
        } else {
            self.duplicates += 1;
            Arrival::Duplicate
        }
    }

    /// Whether this epoch's frames have been seen.
    pub fn epoch(&self) -> Option<u64> {
        self.epoch
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> TickHeader {
        TickHeader {
            tick: 41,
            run_id: 0xabc,
            policy_version: 7,
            sender_pid: 1234,
            origin: 99,
        }
    }

    /// Every stream's items come back as they went, with the tick header and sequence.
    #[test]
    fn frames_round_trip() {
        let mut t = Transition {
            episode: 5 << 32 | 3,
            policy_version: 2,
            step: 9,
            action: 4,
            chain: [1, 2, 0, 0],
            chain_len: 2,
            terminated: 1,
            truncated: 0,
            obs_len: 6,
            table: 0,
            steps: 1,
            reward: 0.5,
            skill_rewards: [0.0, 1.0, 0.0, 0.0, 0.0, 0.25],
            s: [0; crate::MAX_OBS_LEN],
            s_next: [0; crate::MAX_OBS_LEN],
        };
        t.s[..6].copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        t.s_next[..6].copy_from_slice(&[6, 5, 4, 3, 2, 1]);
        let mut buf = Vec::new();
        encode(&mut buf, Stream::Transition, 77, 3, &header(), &[t, t]);
        let mut back: Vec<Transition> = Vec::new();
        let head = decode(&buf, Stream::Transition, &mut back).unwrap();
        assert_eq!(
            head,
            FrameHead {
                stream: Stream::Transition,
                epoch: 77,
                seq: 3,
                header: header(),
                count: 2
            }
        );
        assert_eq!(back.len(), 2);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        t.encode(&mut a);
        back[1].encode(&mut b);
        assert_eq!(a, b);

        let m = Metric {
            kind: 2,
            node: 6,
            order: 1,
            success: 1,
            pid: 9,
            steps: 3,
            ret: 0.25,
            episode: 1 << 40,
            tick: 5,
            start_unix_ms: 6,
            end_unix_ms: 7,
            counters: [1, 2, 3, 4],
            tick_p50_us: 8,
            tick_p99_us: 9,
            values: [0.5, 1.5, 2.5, 3.5],
        };
        encode(&mut buf, Stream::Metrics, 1, 1, &header(), &[m]);
        let mut ms: Vec<Metric> = Vec::new();
        decode(&buf, Stream::Metrics, &mut ms).unwrap();
        assert_eq!(ms, vec![m]);

        let s = ReplayStatus {
            inserts: 10,
            samples: 20,
            size: 30,
            unix_ms: 40,
            high_env_steps: 50,
            accepting: 1,
            _pad: [0; 7],
        };
        encode(&mut buf, Stream::ReplayStatus, 1, 1, &header(), &[s]);
        let mut ss: Vec<ReplayStatus> = Vec::new();
        decode(&buf, Stream::ReplayStatus, &mut ss).unwrap();
        assert_eq!(ss, vec![s]);

        let w: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5).collect();
        encode(&mut buf, Stream::Weights, 1, 9, &header(), &w);
        let mut ws: Vec<f32> = Vec::new();
        assert_eq!(decode(&buf, Stream::Weights, &mut ws).unwrap().seq, 9);
        assert_eq!(ws, w);
    }

    /// A frame cut short, of another stream or version, or with bytes after its items is
    /// refused whole.
    #[test]
    fn damaged_frames_are_refused() {
        let w = [1.0f32, 2.0, 3.0];
        let mut buf = Vec::new();
        encode(&mut buf, Stream::Weights, 1, 1, &header(), &w);
        let mut out: Vec<f32> = Vec::new();
        assert_eq!(
            decode(&buf[..buf.len() - 1], Stream::Weights, &mut out),
            Err(FrameError::Items)
        );
        assert!(out.is_empty());
        assert_eq!(
            decode(&buf[..10], Stream::Weights, &mut out),
            Err(FrameError::NotAFrame)
        );
        assert_eq!(
            decode(&buf, Stream::HighWeights, &mut out),
            Err(FrameError::WrongStream {
                want: Stream::HighWeights,
                got: Stream::Weights as u8
            })
        );
        let mut longer = buf.clone();
        longer.push(0);
        assert_eq!(
            decode(&longer, Stream::Weights, &mut out),
            Err(FrameError::Items)
        );
        let mut other = buf.clone();
        other[4] = 9;
        assert_eq!(
            decode(&other, Stream::Weights, &mut out),
            Err(FrameError::Version(9))
        );
        other[0] ^= 1;
        assert_eq!(
            decode(&other, Stream::Weights, &mut out),
            Err(FrameError::NotAFrame)
        );
    }

    /// Gaps, late arrivals and duplicates are told apart and counted exactly; a new epoch
    /// starts afresh and an old epoch's stragglers are dropped.
    #[test]
    fn sequence_accounting() {
        let mut s = Sequence::default();
        assert_eq!(
            s.arrive(5, 10),
            Arrival::InOrder,
            "a receiver that joins late starts where it joins"
        );
        assert_eq!(s.arrive(5, 11), Arrival::InOrder);
        assert_eq!(s.arrive(5, 15), Arrival::InOrder);
        assert_eq!(s.gaps, 3);
        assert_eq!(s.arrive(5, 13), Arrival::Late);
        assert_eq!((s.gaps, s.reorders), (2, 1));
        assert_eq!(s.arrive(5, 13), Arrival::Duplicate);
        assert_eq!(s.arrive(5, 11), Arrival::Duplicate);
        assert_eq!(s.duplicates, 2);
        assert_eq!(s.arrive(6, 1), Arrival::InOrder, "the sender restarted");
        assert_eq!(s.arrive(5, 16), Arrival::Duplicate);
        assert_eq!(s.stale, 1);
        assert_eq!(s.arrive(6, 2), Arrival::InOrder);
        assert_eq!(
            (s.gaps, s.duplicates, s.reorders),
            (2, 2, 1),
            "counts carry over epochs"
        );
    }
}
