//! TensorBoard event files, written by hand: TFRecord frames around protobuf-encoded `Event`s.
//!
//! A file `DIR/events.out.tfevents.<unix seconds>.<hostname>` holds one record per event:
//!
//! ```text
//! u64 LE  length of the data
//! u32 LE  masked CRC32C of those 8 length bytes
//! [u8]    the data: one serialized tensorflow.Event
//! u32 LE  masked CRC32C of the data
//! ```
//!
//! The first event carries `file_version = "brain.Event:2"`; each scalar is an Event with
//! `wall_time` (double, field 1), `step` (int64, field 2) and `summary` (field 5), whose one
//! `Summary.Value` (field 1) has `tag` (string, field 1) and `simple_value` (float, field 2).
//! TensorBoard's readers (the Python one and its data server) accept exactly this.

use anyhow::{Context, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub use shmrl_proto::crc32c::crc32c;

/// TFRecord's masked CRC: rotated right by 15 bits, plus a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xA282_EAD8)
}

// Protobuf wire format: a key is (field << 3) | wire type.
const WALL_TIME: u8 = (1 << 3) | 1; // Event.wall_time, double (fixed64)
const STEP: u8 = 2 << 3; // Event.step, int64 (varint)
const FILE_VERSION: u8 = (3 << 3) | 2; // Event.file_version, string
const SUMMARY: u8 = (5 << 3) | 2; // Event.summary, message
const SUMMARY_VALUE: u8 = (1 << 3) | 2; // Summary.value, repeated message
const TAG: u8 = (1 << 3) | 2; // Summary.Value.tag, string
const SIMPLE_VALUE: u8 = (2 << 3) | 5; // Summary.Value.simple_value, float (fixed32)

fn varint_len(mut v: u64) -> usize {
    let mut n = 1;
    while v >= 0x80 {
        v >>= 7;
        n += 1;
    }
    n
}

fn put_varint(buf: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        buf.push((v as u8) | 0x80);
        v >>= 7;
    }
    buf.push(v as u8);
}

/// One serialized scalar Event, appended to `buf`.
fn encode_scalar(buf: &mut Vec<u8>, wall_time: f64, step: i64, tag: &str, value: f32) {
    let value_len = 1 + varint_len(tag.len() as u64) + tag.len() + 1 + 4;
    let summary_len = 1 + varint_len(value_len as u64) + value_len;
    buf.reserve(9 + 1 + 10 + 1 + varint_len(summary_len as u64) + summary_len);
    buf.push(WALL_TIME);
    buf.extend_from_slice(&wall_time.to_le_bytes());
    buf.push(STEP);
    // int64 is a varint of the two's-complement bits (ten bytes when negative).
    put_varint(buf, step as u64);
    buf.push(SUMMARY);
    put_varint(buf, summary_len as u64);
    buf.push(SUMMARY_VALUE);
    put_varint(buf, value_len as u64);
    buf.push(TAG);
    put_varint(buf, tag.len() as u64);
    buf.extend_from_slice(tag.as_bytes());
    buf.push(SIMPLE_VALUE);
    buf.extend_from_slice(&value.to_le_bytes());
}

/// The Event every event file starts with.
fn encode_file_version(buf: &mut Vec<u8>, wall_time: f64) {
    const VERSION: &[u8] = b"brain.Event:2";
    buf.push(WALL_TIME);
    buf.extend_from_slice(&wall_time.to_le_bytes());
    buf.push(FILE_VERSION);
    put_varint(buf, VERSION.len() as u64);
    buf.extend_from_slice(VERSION);
}

/// The TFRecord frame around `data`: length, its masked CRC, the data, its masked CRC.
fn write_record(out: &mut impl Write, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc32c(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc32c(data).to_le_bytes())
}

/// The current Unix time in seconds.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its whole length; gethostname writes at most that much.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let name = String::from_utf8_lossy(&buf[..end]).replace('/', "_");
    if rc != 0 || name.is_empty() {
        "localhost".to_string()
    } else {
        name
    }
}

/// Writes one TensorBoard event file; buffered, so call [`EventWriter::flush`] to see events on
/// disk before the writer is dropped.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
    /// One event's bytes, reused from event to event.
    scratch: Vec<u8>,
}

impl EventWriter {
    /// Creates `dir` if needed and `dir/events.out.tfevents.<unix seconds>.<hostname>` in it,
    /// starting with the file-version event.
    pub fn create(dir: &Path) -> Result<EventWriter> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let now = unix_now();
        let path = dir.join(format!("events.out.tfevents.{}.{}", now as u64, hostname()));
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut writer = EventWriter {
            out: BufWriter::new(file),
            path,
            scratch: Vec::with_capacity(128),
        };
        encode_file_version(&mut writer.scratch, now);
        writer.write_scratch()?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One scalar: `tag` at `step` (TensorBoard's x axis), `wall_time` in Unix seconds.
    pub fn add_scalar(&mut self, tag: &str, value: f32, step: i64, wall_time: f64) -> Result<()> {
        self.scratch.clear();
        encode_scalar(&mut self.scratch, wall_time, step, tag, value);
        self.write_scratch()
    }

    fn write_scratch(&mut self) -> Result<()> {
        let result = write_record(&mut self.out, &self.scratch);
        self.scratch.clear();
        result.with_context(|| format!("writing {}", self.path.display()))
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// TFRecord's mask, spelled as its definition rather than through `rotate_right`.
    #[allow(clippy::manual_rotate)]
    fn mask_as_specified(crc: u32) -> u32 {
        ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8)
    }

    /// The CRC itself is checked against its published vectors in `shmrl_proto::crc32c`.
    #[test]
    fn tensorboard_masked_crc_is_the_rotated_crc_plus_the_constant() {
        let crc = crc32c(b"123456789");
        assert_eq!(masked_crc32c(b"123456789"), mask_as_specified(crc));
    }

    #[test]
    fn tensorboard_scalar_record_frame_decodes_by_hand() {
        let mut data = Vec::new();
        encode_scalar(&mut data, 1.5, 300, "a/b", 0.25);
        #[rustfmt::skip]
        let expected_data: Vec<u8> = [
            &[0x09][..],                         // wall_time, fixed64
            &1.5f64.to_le_bytes(),               // 1.5
            &[0x10, 0xAC, 0x02],                 // step, varint 300
            &[0x2A, 12],                         // summary, 12 bytes
            &[0x0A, 10],                         // Summary.value, 10 bytes
            &[0x0A, 3, b'a', b'/', b'b'],        // tag "a/b"
            &[0x15], &0.25f32.to_le_bytes(),     // simple_value 0.25
        ]
        .concat();
        assert_eq!(data, expected_data);
        assert_eq!(1.5f64.to_le_bytes(), [0, 0, 0, 0, 0, 0, 0xF8, 0x3F]);
        assert_eq!(0.25f32.to_le_bytes(), [0, 0, 0x80, 0x3E]);

        // The whole frame, byte for byte: length 26, its masked CRC, the event, the event's
        // masked CRC (the same bytes TensorBoard's protobuf and its reader's CRC produce).
        let mut frame = Vec::new();
        write_record(&mut frame, &data).unwrap();
        #[rustfmt::skip]
        let expected_frame: [u8; 42] = [
            0x1A, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // length 26, u64 LE
            0x12, 0x9B, 0xD8, 0x2D,                         // masked CRC32C of the length
            0x09, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xF8, 0x3F,
            0x10, 0xAC, 0x02, 0x2A, 0x0C, 0x0A, 0x0A, 0x0A, 0x03, 0x61, 0x2F, 0x62,
            0x15, 0x00, 0x00, 0x80, 0x3E,                   // the event, as above
            0xF9, 0xCD, 0xE7, 0xED,                         // masked CRC32C of the event
        ];
        assert_eq!(frame, expected_frame);
        let c = crc32c(&frame[..8]);
        assert_eq!(
            u32::from_le_bytes(frame[8..12].try_into().unwrap()),
            mask_as_specified(c)
        );
        let c = crc32c(&data);
        assert_eq!(
            u32::from_le_bytes(frame[38..42].try_into().unwrap()),
            mask_as_specified(c)
        );
    }

    #[test]
    fn tensorboard_negative_steps_and_long_tags_use_multi_byte_varints() {
        let mut data = Vec::new();
        let tag = "t".repeat(200);
        encode_scalar(&mut data, 0.0, -1, &tag, 1.0);
        // step -1: ten bytes, nine 0xFF then 0x01.
        assert_eq!(
            &data[9..20],
            &[0x10, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x01]
        );
        let value_len = 1 + 2 + 200 + 5;
        let summary_len = 1 + 2 + value_len;
        assert_eq!(data[20], 0x2A);
        assert_eq!(
            &data[21..23],
            &[(summary_len as u8 & 0x7F) | 0x80, (summary_len >> 7) as u8]
        );
        assert_eq!(data.len(), 23 + summary_len);
    }

    /// A minimal reader: frames with both CRCs checked, then (field, payload) pairs.
    pub(crate) fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(data));
            out.push(data.to_vec());
            at += 16 + len;
        }
        out
    }

    pub(crate) fn varint(bytes: &[u8], at: &mut usize) -> u64 {
        let mut v = 0u64;
        let mut shift = 0;
        loop {
            let b = bytes[*at];
            *at += 1;
            v |= ((b & 0x7F) as u64) << shift;
            if b < 0x80 {
                return v;
            }
            shift += 7;
        }
    }

    pub(crate) fn fields(bytes: &[u8]) -> Vec<(u64, Vec<u8>)> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let key = varint(bytes, &mut at);
            let payload = match key & 7 {
                0 => {
                    let start = at;
                    varint(bytes, &mut at);
                    bytes[start..at].to_vec()
                }
                1 => {
                    at += 8;
                    bytes[at - 8..at].to_vec()
                }
                2 => {
                    let len = varint(bytes, &mut at) as usize;
                    at += len;
                    bytes[at - len..at].to_vec()
                }
                5 => {
                    at += 4;
                    bytes[at - 4..at].to_vec()
                }
                t => panic!("wire type {t}"),
            };
            out.push((key >> 3, payload));
        }
        out
    }

    #[test]
    fn tensorboard_event_file_reads_back_version_then_scalars() {
        let dir = std::env::temp_dir().join(format!("shmrl-tensorboard-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir).unwrap();
        let name = w.path().file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        w.add_scalar("losses/qf1_loss", 0.125, 1000, 1.7e9).unwrap();
        w.add_scalar("charts/episodic_return", -3.5, 1200, 1.7e9 + 0.5)
            .unwrap();
        w.flush().unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let recs = records(&bytes);
        assert_eq!(recs.len(), 3);

        let first = fields(&recs[0]);
        assert_eq!(first[0].0, 1);
        assert_eq!(first[1], (3, b"brain.Event:2".to_vec()));

        let mut seen = Vec::new();
        for rec in &recs[1..] {
            let f = fields(rec);
            assert_eq!(f.len(), 3);
            let wall = f64::from_le_bytes(f[0].1.clone().try_into().unwrap());
            let step = varint(&f[1].1, &mut 0);
            assert_eq!(f[2].0, 5);
            let summary = fields(&f[2].1);
            assert_eq!(summary.len(), 1);
            assert_eq!(summary[0].0, 1);
            let value = fields(&summary[0].1);
            let tag = String::from_utf8(value[0].1.clone()).unwrap();
            let v = f32::from_le_bytes(value[1].1.clone().try_into().unwrap());
            seen.push((wall, step, tag, v));
        }
        assert_eq!(
            seen,
            [
                (1.7e9, 1000, "losses/qf1_loss".to_string(), 0.125),
                (
                    1.7e9 + 0.5,
                    1200,
                    "charts/episodic_return".to_string(),
                    -3.5
                ),
            ]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tensorboard_writer_names_the_path_when_it_cannot_create() {
        let file = std::env::temp_dir().join(format!("shmrl-tb-file-{}", std::process::id()));
        std::fs::write(&file, b"").unwrap();
        // A directory under a plain file cannot be created.
        let err = EventWriter::create(&file.join("tb")).err().unwrap();
        assert!(
            format!("{err:#}").contains(&file.display().to_string()),
            "{err:#}"
        );
        std::fs::remove_file(&file).unwrap();
    }
}
