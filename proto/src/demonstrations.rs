//! Demonstration files: one-step transitions recorded by a teacher (`shmrl env plan --record`)
//! and read by a Q-learner that keeps them apart from the replay (`algorithm.demonstrations`).
//!
//! `STEM.rows` holds the rows back to back as little-endian f32 in [`RowLayout`] order; its
//! discount column holds 1 (one step later), and the learner writes its own γ there.
//! `STEM.json` is the [`DemoHeader`]: what the rows are, for which env settings, and the CRC-32C
//! that proves the rows file is the one described.

use crate::crc32c::crc32c;
use crate::wire::RowLayout;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "shmrl-demonstrations-1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoHeader {
    pub format: String,
    /// The `[env]` section the rows were recorded on (`id` and every setting).
    pub env: serde_json::Value,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub rows: usize,
    pub crc32c: u32,
    /// The teacher and its settings, the seeds, the episodes' outcomes.
    pub made_by: serde_json::Value,
}

#[derive(Debug, thiserror::Error)]
#[error("demonstrations {path}: {message}")]
pub struct DemoError {
    pub path: String,
    pub message: String,
}

fn paths(stem: &Path) -> (PathBuf, PathBuf) {
    (stem.with_extension("json"), stem.with_extension("rows"))
}

fn error(path: &Path, message: impl Into<String>) -> DemoError {
    DemoError {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// Writes `STEM.rows` and `STEM.json`; `header.rows` and `header.crc32c` are filled from `rows`.
pub fn write(stem: &Path, mut header: DemoHeader, rows: &[f32]) -> Result<DemoHeader, DemoError> {
    let layout = RowLayout::new(header.obs_dim, header.action_dim);
    if !rows.len().is_multiple_of(layout.row_len()) {
        return Err(error(
            stem,
            format!(
                "{} floats are not whole rows of {}",
                rows.len(),
                layout.row_len()
            ),
        ));
    }
    let bytes: Vec<u8> = rows.iter().flat_map(|x| x.to_le_bytes()).collect();
    header.format = FORMAT.into();
    header.rows = rows.len() / layout.row_len();
    header.crc32c = crc32c(&bytes);
    let (json, data) = paths(stem);
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| error(dir, e.to_string()))?;
    }
    std::fs::write(&data, &bytes).map_err(|e| error(&data, e.to_string()))?;
    let text = serde_json::to_string_pretty(&header).expect("a header serializes");
    std::fs::write(&json, text).map_err(|e| error(&json, e.to_string()))?;
    Ok(header)
}

/// Reads and checks a demonstration file: its format, size and checksum.
pub fn read(stem: &Path) -> Result<(DemoHeader, Vec<f32>), DemoError> {
    let (json, data) = paths(stem);
    let text = std::fs::read_to_string(&json).map_err(|e| error(&json, e.to_string()))?;
    let header: DemoHeader = serde_json::from_str(&text)
        .map_err(|e| error(&json, format!("not a demonstrations header: {e}")))?;
    if header.format != FORMAT {
        return Err(error(
            &json,
            format!(
                "field `format`: value {:?}, expected {FORMAT:?}",
                header.format
            ),
        ));
    }
    let bytes = std::fs::read(&data).map_err(|e| error(&data, e.to_string()))?;
    let row_bytes = RowLayout::new(header.obs_dim, header.action_dim).row_len() * 4;
    if bytes.len() != header.rows * row_bytes {
        return Err(error(
            &data,
            format!(
                "{} bytes, expected {} rows of {row_bytes} bytes as the header says",
                bytes.len(),
                header.rows
            ),
        ));
    }
    let crc = crc32c(&bytes);
    if crc != header.crc32c {
        return Err(error(
            &data,
            format!(
                "CRC-32C {crc:#010x}, expected {:#010x} from the header",
                header.crc32c
            ),
        ));
    }
    let rows = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok((header, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> DemoHeader {
        DemoHeader {
            format: String::new(),
            env: serde_json::json!({"id": "intersection", "preset": "tutorial"}),
            obs_dim: 2,
            action_dim: 1,
            rows: 0,
            crc32c: 0,
            made_by: serde_json::json!({"teacher": "test"}),
        }
    }

    #[test]
    fn rows_round_trip_and_a_changed_byte_is_refused() {
        let dir = std::env::temp_dir().join(format!("shmrl-demos-{}", std::process::id()));
        let stem = dir.join("d");
        let rows: Vec<f32> = (0..18).map(|i| i as f32 * 0.5).collect(); // 2 rows of 9
        let written = write(&stem, header(), &rows).unwrap();
        assert_eq!((written.rows, written.format.as_str()), (2, FORMAT));
        let (read_header, read_rows) = read(&stem).unwrap();
        assert_eq!(read_header, written);
        assert_eq!(read_rows, rows);

        let mut bytes = std::fs::read(stem.with_extension("rows")).unwrap();
        bytes[5] ^= 1;
        std::fs::write(stem.with_extension("rows"), &bytes).unwrap();
        let e = read(&stem).unwrap_err().to_string();
        assert!(e.contains("CRC-32C") && e.contains("d.rows"), "{e}");

        std::fs::write(stem.with_extension("rows"), &bytes[..30]).unwrap();
        let e = read(&stem).unwrap_err().to_string();
        assert!(e.contains("30 bytes, expected 2 rows of 36 bytes"), "{e}");

        let e = write(&stem, header(), &rows[..10]).unwrap_err().to_string();
        assert!(e.contains("10 floats are not whole rows of 9"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
