//! TensorBoard's event files, written directly: a TFRecord stream of `Event` protocol buffers,
//! each record framed by its length and masked CRC-32C checksums.
//!
//! The Rust crates for this (`tensorboard-rs`) are unmaintained and pull in protobuf 2 and an
//! old `image`; the subset TensorBoard reads for scalars is a handful of protobuf fields, so it
//! is encoded here by hand. The format, from TensorFlow's `event.proto`, `summary.proto` and
//! `record_writer.cc`:
//! - a record is `u64` length, `u32` masked CRC of the length bytes, the data, and the data's
//!   masked CRC, all little-endian;
//! - `Event { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5 }`;
//! - `Summary { repeated Value value = 1 }`, `Value { string tag = 1; float simple_value = 2 }`.
//!
//! The first event of a file carries `file_version = "brain.Event:2"`, as TensorFlow's writer does.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::{Error, Result};

/// Appends scalar events to one `events.out.tfevents.*` file in a directory.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates `dir` if needed and a new event file in it, named as TensorBoard expects
    /// (`events.out.tfevents.<time>.<host>.<pid>`), so several runs may share a directory.
    pub fn create(dir: &Path) -> Result<Self> {
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| Error::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_owned()).unwrap_or_default();
        let host = if host.is_empty() { "localhost".to_owned() } else { host };
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let path = dir.join(format!("events.out.tfevents.{secs}.{host}.{}", std::process::id()));
        let file = File::create(&path).map_err(io(&path))?;
        let mut w = Self { path, out: BufWriter::new(file) };
        let mut event = header(wall_time(), 0);
        field_bytes(3, b"brain.Event:2", &mut event);
        w.record(&event)?;
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One event at `step` holding a scalar per `(tag, value)`. Non-finite values are written as
    /// they are; TensorBoard shows them as gaps.
    pub fn scalars<'a>(&mut self, step: u64, values: impl IntoIterator<Item = (&'a str, f64)>) -> Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values {
            let mut value = Vec::new();
            field_bytes(1, tag.as_bytes(), &mut value);
            value.push(2 << 3 | 5); // field 2, 32-bit: simple_value
            value.extend_from_slice(&(v as f32).to_le_bytes());
            field_bytes(1, &value, &mut summary);
        }
        let mut event = header(wall_time(), step);
        field_bytes(5, &summary, &mut event);
        self.record(&event)
    }

    pub fn flush(&mut self) -> Result<()> {
        let path = &self.path;
        self.out.flush().map_err(|source| Error::Io { path: path.display().to_string(), source })
    }

    fn record(&mut self, data: &[u8]) -> Result<()> {
        let path = &self.path;
        let io = |source| Error::Io { path: path.display().to_string(), source };
        self.out.write_all(&frame(data)).map_err(io)
    }
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// An event's `wall_time` (field 1, 64-bit) and `step` (field 2, varint).
fn header(wall_time: f64, step: u64) -> Vec<u8> {
    let mut e = vec![1 << 3 | 1];
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(2 << 3);
    varint(step, &mut e);
    e
}

/// A length-delimited field: a string, bytes or an embedded message.
fn field_bytes(field: u8, bytes: &[u8], out: &mut Vec<u8>) {
    out.push(field << 3 | 2);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push(v as u8 | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A TFRecord: length, its masked CRC, the data, its masked CRC.
fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut r = Vec::with_capacity(data.len() + 16);
    r.extend_from_slice(&len);
    r.extend_from_slice(&masked_crc(&len).to_le_bytes());
    r.extend_from_slice(data);
    r.extend_from_slice(&masked_crc(data).to_le_bytes());
    r
}

/// TFRecord's checksum: CRC-32C, rotated and offset so that a CRC of data holding CRCs stays
/// well distributed.
fn masked_crc(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xa282_ead8)
}

/// CRC-32C (Castagnoli), the reflected polynomial 0x82F63B78, bit by bit: event files are small
/// next to the training they record.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0x82f6_3b78 } else { crc >> 1 };
        }
    }
    !crc
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CRC-32C check value (RFC 3720, appendix B.4, and every CRC catalogue): "123456789".
    #[test]
    fn crc32c_gives_the_published_check_value() {
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        // RFC 3720 B.4: 32 bytes of zeros, and of 0xff.
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62a8_ab43);
    }

    #[test]
    fn varints_are_seven_bits_a_byte_low_first() {
        let enc = |v| {
            let mut out = Vec::new();
            varint(v, &mut out);
            out
        };
        assert_eq!(enc(1), [1]);
        assert_eq!(enc(300), [0xac, 0x02]); // protobuf's documented example
        assert_eq!(enc(u64::MAX).len(), 10);
    }

    #[test]
    fn a_record_frames_its_data_with_length_and_checksums() {
        let r = frame(b"abc");
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[8..12], &masked_crc(&3u64.to_le_bytes()).to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(&r[15..], &masked_crc(b"abc").to_le_bytes());
    }
}
