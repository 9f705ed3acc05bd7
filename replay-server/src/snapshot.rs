//! Replay snapshots: everything the replay server holds, in one file a restarted or resumed
//! server starts from — the stored rows slot for slot, each slot's generation, the sampler's
//! state (priorities, running maximum, batches sampled, its RNG's position) and every actor's
//! per-life counts, so that loss stays countable across the restart.
//!
//! File format (version 1), little-endian:
//!
//! | bytes | what |
//! | --- | --- |
//! | 0..8 | magic `SHMRLRPS` |
//! | 8..12 | format version, u32 |
//! | 12..20 | payload length in bytes, u64 |
//! | 20..24 | CRC-32C of the payload, u32 |
//! | 24.. | payload: [`Snapshot`] encoded by bincode 2 (`config::standard()`: varint integers, f32 as 4 bytes) |
//!
//! A snapshot is written to `<file>.tmp`, fsynced, renamed over `<file>` and the folder fsynced:
//! a crash mid-write leaves the previous snapshot whole.

use crate::ingest::Ingest;
use crate::intake::Store;
pub use crate::sampler::{RngState, SamplerState};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use shmrl_proto::crc32c::{crc32c, Crc32c};
use shmrl_proto::wire::ActorCounts;
use std::io::Write;
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"SHMRLRPS";
pub const VERSION: u32 = 1;
const HEADER_LEN: usize = 24;

pub use shmrl_proto::reports::REPLAY_SNAPSHOT as SNAPSHOT_PATH;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// The run spec the rows were checked against; a server of another spec refuses the file.
    pub spec_hash: u64,
    pub row_len: u32,
    pub capacity: u64,
    /// Rows held (slots `0..len` are filled) and the slot the next row goes into.
    pub len: u64,
    pub next: u64,
    pub total_inserted: u64,
    pub batches_served: u64,
    pub refused_wrong_spec: u64,
    /// The rows of slots `0..len`, `row_len` floats each, in slot order.
    pub rows: Vec<f32>,
    /// Writes into each slot `0..len` so far (a priority update names its slot's generation).
    pub generations: Vec<u32>,
    pub sampler: SamplerState,
    /// Per actor index, each life heard from, in life order (the newest last).
    pub actors: Vec<Vec<ActorCounts>>,
}

/// A writer that checksums and counts what passes through it.
struct CrcWriter<W> {
    inner: W,
    crc: Crc32c,
    bytes: u64,
}

impl<W: Write> Write for CrcWriter<W> {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(data)?;
        self.crc.update(&data[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// What one write cost: the file's size and how long encoding and writing took.
#[derive(Debug, Clone, Copy)]
pub struct Written {
    pub bytes: u64,
    pub seconds: f64,
}

impl Snapshot {
    /// A snapshot of nothing, whose vectors can already hold `rows` rows of `row_len` floats
    /// with their pages touched: the first [`Snapshot::capture_into`] then copies at memory
    /// speed instead of faulting in fresh pages (4× slower at 1 M HalfCheetah rows here).
    pub fn with_room(rows: usize, row_len: usize) -> Snapshot {
        let mut snapshot = Snapshot {
            spec_hash: 0,
            row_len: row_len as u32,
            capacity: 0,
            len: 0,
            next: 0,
            total_inserted: 0,
            batches_served: 0,
            refused_wrong_spec: 0,
            rows: vec![1.0; rows * row_len],
            generations: vec![1; rows],
            sampler: SamplerState::Prioritized {
                leaves: vec![1.0; rows],
                max_priority: 1.0,
                max_leaf: 1.0,
                batches_sampled: 0,
                rng: RngState::default(),
            },
            actors: Vec::new(),
        };
        snapshot.rows.clear();
        snapshot.generations.clear();
        snapshot
    }

    /// Copies what a replay server holds — `store`'s rows and sampler, `ingest`'s counts —
    /// into this snapshot, reusing its memory.
    pub fn capture_into(
        &mut self,
        store: &Store,
        ingest: &Ingest,
        spec_hash: u64,
        batches_served: u64,
    ) {
        let buffer = &store.buffer;
        let (len, next) = buffer.copy_held_into(&mut self.rows, &mut self.generations);
        store.sampler.state_into(len, &mut self.sampler);
        self.spec_hash = spec_hash;
        self.row_len = buffer.row_len() as u32;
        self.capacity = buffer.capacity() as u64;
        self.len = len as u64;
        self.next = next as u64;
        self.total_inserted = buffer.total_inserted();
        self.batches_served = batches_served;
        self.refused_wrong_spec = ingest.refused_wrong_spec;
        self.actors = ingest.all_lives();
    }

    /// The header of a payload of `length` bytes whose CRC-32C is `crc`.
    fn header_for(length: u64, crc: u32) -> Vec<u8> {
        let mut header = Vec::with_capacity(HEADER_LEN);
        header.extend_from_slice(MAGIC);
        header.extend_from_slice(&VERSION.to_le_bytes());
        header.extend_from_slice(&length.to_le_bytes());
        header.extend_from_slice(&crc.to_le_bytes());
        header
    }

    #[cfg(test)]
    fn header(payload: &[u8]) -> Vec<u8> {
        Snapshot::header_for(payload.len() as u64, crc32c(payload))
    }

    /// The whole file's bytes, header and payload, in memory (what `write` streams to disk).
    #[cfg(test)]
    pub fn encode(&self) -> Result<Vec<u8>> {
        let payload = bincode::serde::encode_to_vec(self, bincode::config::standard())
            .context("encoding the replay snapshot")?;
        Ok([Snapshot::header(&payload), payload].concat())
    }

    /// Writes the snapshot atomically (see the module's doc). The payload is encoded straight
    /// into the file through a CRC-32C on the way, then the header is written over its
    /// placeholder: no second copy of the buffer is ever allocated (one was retained by the
    /// allocator after every write, +18 % of the server's memory in a 30-minute soak).
    pub fn write(&self, path: &Path) -> Result<Written> {
        use std::io::{Seek, SeekFrom};
        let started = std::time::Instant::now();
        let dir = path.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let tmp = path.with_extension("bin.tmp");
        let write = || -> std::io::Result<u64> {
            let file = std::fs::File::create(&tmp)?;
            let mut out = CrcWriter {
                inner: std::io::BufWriter::with_capacity(1 << 20, file),
                crc: Crc32c::default(),
                bytes: 0,
            };
            out.inner.write_all(&[0u8; HEADER_LEN])?;
            bincode::serde::encode_into_std_write(self, &mut out, bincode::config::standard())
                .map_err(std::io::Error::other)?;
            let (length, crc) = (out.bytes, out.crc.finish());
            let mut file = out.inner.into_inner().map_err(|e| e.into_error())?;
            file.seek(SeekFrom::Start(0))?;
            file.write_all(&Snapshot::header_for(length, crc))?;
            file.sync_all()?;
            Ok(HEADER_LEN as u64 + length)
        };
        let bytes = write().with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        if let Ok(folder) = std::fs::File::open(dir) {
            let _ = folder.sync_all();
        }
        Ok(Written {
            bytes,
            seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// Reads and checks a snapshot: an error names the file and what is wrong with it.
    pub fn read(path: &Path) -> Result<Snapshot> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("reading replay snapshot {}", path.display()))?;
        Snapshot::decode(&bytes).with_context(|| format!("replay snapshot {}", path.display()))
    }

    pub fn decode(bytes: &[u8]) -> Result<Snapshot> {
        if bytes.len() < HEADER_LEN {
            bail!(
                "{} bytes, shorter than its {HEADER_LEN}-byte header (truncated?)",
                bytes.len()
            );
        }
        if &bytes[..8] != MAGIC {
            bail!(
                "starts with {:?}, expected the magic {:?}: not a replay snapshot",
                String::from_utf8_lossy(&bytes[..8]),
                std::str::from_utf8(MAGIC).unwrap()
            );
        }
        let word = |range: std::ops::Range<usize>| -> u64 {
            let mut b = [0u8; 8];
            b[..range.len()].copy_from_slice(&bytes[range]);
            u64::from_le_bytes(b)
        };
        let version = word(8..12) as u32;
        if version != VERSION {
            bail!("format version {version}, expected {VERSION}");
        }
        let length = word(12..20);
        let payload = &bytes[HEADER_LEN..];
        if payload.len() as u64 != length {
            bail!(
                "payload of {} bytes, the header says {length} (truncated or appended to)",
                payload.len()
            );
        }
        let expected = word(20..24) as u32;
        let actual = crc32c(payload);
        if actual != expected {
            bail!("payload CRC-32C {actual:#010x}, the header says {expected:#010x} (corrupt)");
        }
        let (snapshot, used): (Snapshot, usize) =
            bincode::serde::decode_from_slice(payload, bincode::config::standard())
                .context("decoding the payload")?;
        if used != payload.len() {
            bail!(
                "the payload decodes in {used} of its {} bytes",
                payload.len()
            );
        }
        snapshot.check_consistent()?;
        Ok(snapshot)
    }

    /// The lengths inside agree with each other (a file whose CRC matches was written so).
    fn check_consistent(&self) -> Result<()> {
        let len = self.len as usize;
        if self.len > self.capacity || (self.next >= self.capacity && self.capacity > 0) {
            bail!(
                "len {} and next {} do not fit capacity {}",
                self.len,
                self.next,
                self.capacity
            );
        }
        if self.rows.len() != len * self.row_len as usize {
            bail!(
                "{} row floats, expected len {len} × row_len {} = {}",
                self.rows.len(),
                self.row_len,
                len * self.row_len as usize
            );
        }
        if self.generations.len() != len {
            bail!(
                "{} generations, expected one per held row ({len})",
                self.generations.len()
            );
        }
        if let SamplerState::Prioritized { leaves, .. } = &self.sampler {
            if leaves.len() != len {
                bail!(
                    "{} priorities, expected one per held row ({len})",
                    leaves.len()
                );
            }
            if let Some(bad) = leaves.iter().find(|p| !(p.is_finite() && **p >= 0.0)) {
                bail!("priority {bad}, expected finite and ≥ 0");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn sample_snapshot() -> Snapshot {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let _: u64 = rng.gen();
        Snapshot {
            spec_hash: 0xABCD,
            row_len: 3,
            capacity: 4,
            len: 2,
            next: 2,
            total_inserted: 2,
            batches_served: 7,
            refused_wrong_spec: 1,
            rows: vec![1.0, -2.5, f32::MIN_POSITIVE, 4.0, 5.0, 6.0],
            generations: vec![1, 1],
            sampler: SamplerState::Prioritized {
                leaves: vec![0.5, 1.25],
                max_priority: 2.0,
                max_leaf: 1.5,
                batches_sampled: 7,
                rng: RngState::of(&rng),
            },
            actors: vec![vec![ActorCounts {
                chunks: 1,
                transitions: 2,
                next_sequence: 1,
                ..ActorCounts::default()
            }]],
        }
    }

    fn temp(name: &str) -> std::path::PathBuf {
        std::env::temp_dir()
            .join(format!("shmrl-snapshot-{}-{name}", std::process::id()))
            .join("snapshot.bin")
    }

    #[test]
    fn a_snapshot_reads_back_equal_and_its_rng_continues_the_stream() {
        let path = temp("roundtrip");
        let snapshot = sample_snapshot();
        let written = snapshot.write(&path).unwrap();
        assert_eq!(written.bytes, std::fs::metadata(&path).unwrap().len());
        assert!(!path.with_extension("bin.tmp").exists());
        let back = Snapshot::read(&path).unwrap();
        assert_eq!(back, snapshot);
        assert_eq!(std::fs::read(&path).unwrap(), snapshot.encode().unwrap());
        let SamplerState::Prioritized { rng, .. } = back.sampler else {
            panic!("prioritized")
        };
        let mut expected = ChaCha8Rng::seed_from_u64(5);
        let _: u64 = expected.gen();
        assert_eq!(rng.rng().gen::<u64>(), expected.gen::<u64>());
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }

    #[test]
    fn damaged_files_are_refused_with_what_is_wrong() {
        let path = temp("damaged");
        sample_snapshot().write(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let error = |bytes: &[u8]| format!("{:#}", Snapshot::decode(bytes).unwrap_err());

        assert!(error(&good[..10]).contains("shorter than its 24-byte header"));
        assert!(error(&good[..good.len() - 3]).contains("truncated"));
        let mut flipped = good.clone();
        *flipped.last_mut().unwrap() ^= 0x40;
        assert!(error(&flipped).contains("(corrupt)"), "{}", error(&flipped));
        let mut version = good.clone();
        version[8] = 9;
        assert!(error(&version).contains("format version 9, expected 1"));
        let mut magic = good.clone();
        magic[0] = b'X';
        assert!(error(&magic).contains("not a replay snapshot"));

        // A consistent CRC over inconsistent contents (a bug, not a disk) is refused too.
        let mut odd = sample_snapshot();
        odd.generations.push(3);
        odd.write(&path).unwrap();
        let message = format!("{:#}", Snapshot::read(&path).unwrap_err());
        assert!(message.contains(&path.display().to_string()), "{message}");
        assert!(message.contains("3 generations, expected one per held row (2)"));
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 512,
            failure_persistence: None,
            ..proptest::prelude::ProptestConfig::default()
        })]

        #[test]
        fn arbitrary_bytes_are_refused_without_a_panic(
            bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..300),
            keep_header in proptest::prelude::any::<bool>(),
        ) {
            // Half the cases behind a valid magic and version, so the decoder goes deeper.
            let mut input = bytes;
            if keep_header && input.len() >= 12 {
                input[..8].copy_from_slice(MAGIC);
                input[8..12].copy_from_slice(&VERSION.to_le_bytes());
            }
            proptest::prop_assert!(Snapshot::decode(&input).is_err());
        }

        #[test]
        fn any_flipped_bit_is_refused(bit in 0usize..1024) {
            let good = sample_snapshot().encode().unwrap();
            let bit = bit % (good.len() * 8);
            let mut bad = good.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            proptest::prop_assert!(Snapshot::decode(&good).is_ok());
            proptest::prop_assert!(Snapshot::decode(&bad).is_err(), "bit {} accepted", bit);
        }
    }
}
