//! TensorBoard's event files, written without TensorFlow: a TFRecord stream (each record its
//! length, the length's masked CRC-32C, the bytes, their masked CRC-32C) of `Event` protocol
//! buffers, the first naming the file version, then one scalar summary per point.
//!
//! The messages, from tensorflow/core/util/event.proto and summary.proto, as far as scalars need:
//! `Event { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }`,
//! `Summary { repeated Value value = 1; }`, `Value { string tag = 1; float simple_value = 2; }`.

use std::io::Write;

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), the checksum TFRecord frames use.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    !bytes.iter().fold(!0u32, |c, &b| {
        TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8)
    })
}

/// TFRecord's masked CRC: rotated right by 15 bits, plus a constant.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// One `Event` with `wall_time` and `step`, and either the file version or one scalar.
fn event(wall_time: f64, step: i64, body: EventBody) -> Vec<u8> {
    let mut e = Vec::new();
    e.push((1 << 3) | 1); // wall_time: double
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(2 << 3); // step: varint (int64, two's complement)
    varint(step as u64, &mut e);
    match body {
        EventBody::FileVersion => bytes_field(3, b"brain.Event:2", &mut e),
        EventBody::Scalar(tag, value) => {
            let mut v = Vec::new();
            bytes_field(1, tag.as_bytes(), &mut v);
            v.push((2 << 3) | 5); // simple_value: float
            v.extend_from_slice(&value.to_le_bytes());
            let mut summary = Vec::new();
            bytes_field(1, &v, &mut summary);
            bytes_field(5, &summary, &mut e);
        }
    }
    e
}

enum EventBody<'a> {
    FileVersion,
    Scalar(&'a str, f32),
}

/// Writes TFRecord frames of events to `out`.
pub struct EventWriter<W: Write> {
    out: W,
}

impl<W: Write> EventWriter<W> {
    /// A writer whose first event names the file version, stamped `wall_time` (Unix seconds).
    pub fn new(mut out: W, wall_time: f64) -> std::io::Result<Self> {
        frame(&mut out, &event(wall_time, 0, EventBody::FileVersion))?;
        Ok(EventWriter { out })
    }

    /// One scalar point of series `tag`.
    pub fn scalar(
        &mut self,
        tag: &str,
        step: i64,
        value: f32,
        wall_time: f64,
    ) -> std::io::Result<()> {
        frame(
            &mut self.out,
            &event(wall_time, step, EventBody::Scalar(tag, value)),
        )
    }

    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

fn frame(out: &mut impl Write, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc(data).to_le_bytes())
}

/// A scalar point read back from an event file.
#[derive(Clone, Debug, PartialEq)]
pub struct ScalarPoint {
    pub tag: String,
    pub step: i64,
    pub value: f32,
    pub wall_time: f64,
}

/// Reads an event file back: every frame's checksums checked, the file version first, then
/// each event's scalars. An error names the byte offset of the frame that is wrong.
pub fn read_scalars(bytes: &[u8]) -> Result<Vec<ScalarPoint>, String> {
    let mut at = 0usize;
    let mut points = Vec::new();
    let mut first = true;
    while at < bytes.len() {
        let head = bytes
            .get(at..at + 12)
            .ok_or(format!("frame at byte {at}: cut short"))?;
        let (len_bytes, len_crc) = (
            &head[..8],
            u32::from_le_bytes(head[8..12].try_into().unwrap()),
        );
        if masked_crc(len_bytes) != len_crc {
            return Err(format!(
                "frame at byte {at}: its length's checksum is wrong"
            ));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let data = bytes
            .get(at + 12..at + 12 + len)
            .ok_or(format!("frame at byte {at}: cut short"))?;
        let crc = bytes
            .get(at + 12 + len..at + 16 + len)
            .ok_or(format!("frame at byte {at}: cut short"))?;
        if masked_crc(data) != u32::from_le_bytes(crc.try_into().unwrap()) {
            return Err(format!("frame at byte {at}: its data's checksum is wrong"));
        }
        let e = decode_event(data).map_err(|m| format!("frame at byte {at}: {m}"))?;
        if first && e.file_version.as_deref() != Some("brain.Event:2") {
            return Err("the first event does not name the file version brain.Event:2".into());
        }
        first = false;
        points.extend(e.scalars.into_iter().map(|(tag, value)| ScalarPoint {
            tag,
            step: e.step,
            value,
            wall_time: e.wall_time,
        }));
        at += 16 + len;
    }
    Ok(points)
}

#[derive(Default)]
struct Decoded {
    wall_time: f64,
    step: i64,
    file_version: Option<String>,
    scalars: Vec<(String, f32)>,
}

/// The fields of a protocol-buffer message: (field number, its value).
fn fields(mut b: &[u8]) -> Result<Vec<(u32, Field<'_>)>, String> {
    fn read_varint(b: &mut &[u8]) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&byte, rest) = b.split_first().ok_or("a varint cut short")?;
            *b = rest;
            v |= ((byte & 0x7f) as u64) << shift;
            if byte < 0x80 {
                return Ok(v);
            }
        }
        Err("a varint over 10 bytes".into())
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let key = read_varint(&mut b)?;
        let (field, wire) = ((key >> 3) as u32, key & 7);
        let value = match wire {
            0 => Field::Varint(read_varint(&mut b)?),
            1 => {
                let (v, rest) = b.split_at_checked(8).ok_or("a fixed64 cut short")?;
                b = rest;
                Field::Fixed64(u64::from_le_bytes(v.try_into().unwrap()))
            }
            2 => {
                let len = read_varint(&mut b)? as usize;
                let (v, rest) = b
                    .split_at_checked(len)
                    .ok_or("a length-delimited field cut short")?;
                b = rest;
                Field::Bytes(v)
            }
            5 => {
                let (v, rest) = b.split_at_checked(4).ok_or("a fixed32 cut short")?;
                b = rest;
                Field::Fixed32(u32::from_le_bytes(v.try_into().unwrap()))
            }
            w => return Err(format!("wire type {w}")),
        };
        out.push((field, value));
    }
    Ok(out)
}

enum Field<'a> {
    Varint(u64),
    Fixed64(u64),
    Fixed32(u32),
    Bytes(&'a [u8]),
}

fn decode_event(data: &[u8]) -> Result<Decoded, String> {
    let mut e = Decoded::default();
    for (field, value) in fields(data)? {
        match (field, value) {
            (1, Field::Fixed64(v)) => e.wall_time = f64::from_bits(v),
            (2, Field::Varint(v)) => e.step = v as i64,
            (3, Field::Bytes(v)) => e.file_version = Some(String::from_utf8_lossy(v).into_owned()),
            (5, Field::Bytes(summary)) => {
                for (f, value) in fields(summary)? {
                    let (1, Field::Bytes(v)) = (f, value) else {
                        continue;
                    };
                    let (mut tag, mut simple) = (String::new(), None);
                    for (f, value) in fields(v)? {
                        match (f, value) {
                            (1, Field::Bytes(t)) => tag = String::from_utf8_lossy(t).into_owned(),
                            (2, Field::Fixed32(x)) => simple = Some(f32::from_bits(x)),
                            _ => {}
                        }
                    }
                    e.scalars
                        .push((tag, simple.ok_or("a summary value without simple_value")?));
                }
            }
            _ => {}
        }
    }
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_its_check_value() {
        // The standard check value of CRC-32C (RFC 3720, B.4) and its empty-input value.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
        // 32 bytes of zeros, RFC 3720's first test vector.
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn scalars_written_are_read_back_and_a_damaged_frame_is_named() {
        let mut w = EventWriter::new(Vec::new(), 1.5e9).unwrap();
        w.scalar("charts/episodic_return", 100, 0.5, 1.5e9 + 1.0)
            .unwrap();
        w.scalar("losses/td_loss", 300_000_000_000, -2.25, 1.5e9 + 2.0)
            .unwrap();
        let bytes = w.finish().unwrap();
        let points = read_scalars(&bytes).unwrap();
        assert_eq!(
            points,
            [
                ScalarPoint {
                    tag: "charts/episodic_return".into(),
                    step: 100,
                    value: 0.5,
                    wall_time: 1.5e9 + 1.0
                },
                ScalarPoint {
                    tag: "losses/td_loss".into(),
                    step: 300_000_000_000,
                    value: -2.25,
                    wall_time: 1.5e9 + 2.0
                },
            ]
        );
        let mut bad = bytes.clone();
        let n = bad.len();
        bad[n - 6] ^= 1;
        assert!(read_scalars(&bad)
            .unwrap_err()
            .contains("checksum is wrong"));
    }
}
