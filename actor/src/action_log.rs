//! Deterministic mode's record of what the policy chose, so that a resumed actor can put its
//! envs back exactly where they were at a consistent cut without any env saving its state:
//! from the same reset seeds, it steps again with the logged policy outputs, while exploration
//! noise, ε-greedy draws, the random warm-up and the n-step adder run as they did the first time
//! (they draw from the actor's own seeded streams). The rows it makes on the way are the ones
//! the replay snapshot already holds, so they are not sent again.
//!
//! `actions/actor-<i>.bin` in the run folder, native-endian: a 24-byte header (magic
//! `SHMRLACT`, version u32, envs u32, action width u32, reserved u32), then one record per step
//! that asked the policy: `envs × width` f32, the policy's outputs before exploration. A record
//! is written before any row of its step is sent, so the log is never behind the replay server;
//! a record cut short by a kill is dropped on reading.

use anyhow::{bail, Context, Result};
use shmrl_policy::Policy;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"SHMRLACT";
const VERSION: u32 = 1;
const HEADER_LEN: u64 = 24;

pub fn log_path(run_dir: &Path, actor: usize) -> PathBuf {
    run_dir.join("actions").join(format!("actor-{actor}.bin"))
}

pub struct ActionLog {
    file: File,
    path: PathBuf,
    /// Floats per record: every env's action.
    record_len: usize,
    records: u64,
    /// The first write that failed (a policy cannot return an error; the loop checks).
    failed: Option<std::io::Error>,
}

impl ActionLog {
    /// Opens actor `actor`'s log (creating it), checks that it was written for `envs` envs of
    /// `width` action values, and returns it with the whole records it holds.
    pub fn open(
        run_dir: &Path,
        actor: usize,
        envs: usize,
        width: usize,
    ) -> Result<(ActionLog, Vec<f32>)> {
        let path = log_path(run_dir, actor);
        std::fs::create_dir_all(path.parent().expect("actions/ has a parent"))
            .with_context(|| format!("creating {}", path.display()))?;
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)
            .with_context(|| format!("reading {}", path.display()))?;
        let record_len = envs * width;
        let mut header = [0u8; HEADER_LEN as usize];
        header[..8].copy_from_slice(MAGIC);
        for (i, word) in [VERSION, envs as u32, width as u32, 0]
            .into_iter()
            .enumerate()
        {
            header[8 + 4 * i..12 + 4 * i].copy_from_slice(&word.to_ne_bytes());
        }
        let records = if bytes.is_empty() {
            file.write_all(&header)
                .with_context(|| format!("writing {}", path.display()))?;
            Vec::new()
        } else {
            check_header(&path, &bytes, &header)?;
            let body = &bytes[HEADER_LEN as usize..];
            let whole = body.len() / (4 * record_len.max(1)) * record_len;
            body[..4 * whole]
                .chunks_exact(4)
                .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        };
        let mut log = ActionLog {
            file,
            path,
            record_len,
            records: (records.len() / record_len.max(1)) as u64,
            failed: None,
        };
        let records_held = log.records;
        log.truncate_to(records_held)?;
        Ok((log, records))
    }

    /// Keeps the first `records` records (a resumed actor drops what it stepped after the cut)
    /// and appends after them.
    pub fn truncate_to(&mut self, records: u64) -> Result<()> {
        let len = HEADER_LEN + records * 4 * self.record_len as u64;
        self.file
            .set_len(len)
            .and_then(|_| self.file.seek(SeekFrom::Start(len)).map(|_| ()))
            .with_context(|| format!("truncating {}", self.path.display()))?;
        self.records = records;
        Ok(())
    }

    fn append(&mut self, actions: &[f32]) {
        if self.failed.is_some() {
            return;
        }
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_ne_bytes()).collect();
        match self.file.write_all(&bytes) {
            Ok(()) => self.records += 1,
            Err(e) => self.failed = Some(e),
        }
    }

    /// The first failed write, if any.
    pub fn check(&mut self) -> Result<()> {
        match self.failed.take() {
            Some(e) => Err(e).with_context(|| format!("writing {}", self.path.display())),
            None => Ok(()),
        }
    }

    pub fn records(&self) -> u64 {
        self.records
    }
}

fn check_header(path: &Path, bytes: &[u8], expected: &[u8]) -> Result<()> {
    if bytes.len() < HEADER_LEN as usize || &bytes[..8] != MAGIC {
        bail!("{}: not an action log (no SHMRLACT header)", path.display());
    }
    let word =
        |b: &[u8], i: usize| u32::from_ne_bytes(b[8 + 4 * i..12 + 4 * i].try_into().unwrap());
    for (i, field) in ["version", "envs", "action width"].into_iter().enumerate() {
        if word(bytes, i) != word(expected, i) {
            bail!(
                "{}: {field} {}, this actor's is {}",
                path.display(),
                word(bytes, i),
                word(expected, i)
            );
        }
    }
    Ok(())
}

/// The live policy, each of its outputs logged before the step goes on.
pub struct Recording<'a> {
    pub policy: &'a mut dyn Policy,
    pub log: &'a mut ActionLog,
}

impl Policy for Recording<'_> {
    fn act(&mut self, obs: &[f32], batch: usize, actions: &mut [f32]) {
        self.policy.act(obs, batch, actions);
        self.log.append(actions);
    }
}

/// The logged outputs, in order, in place of the policy.
pub struct Replaying<'a> {
    records: &'a [f32],
    record_len: usize,
    pub used: u64,
    /// A step asked for more records than the log holds.
    pub exhausted: bool,
}

impl<'a> Replaying<'a> {
    pub fn new(records: &'a [f32], record_len: usize) -> Replaying<'a> {
        Replaying {
            records,
            record_len,
            used: 0,
            exhausted: false,
        }
    }
}

impl Policy for Replaying<'_> {
    fn act(&mut self, _obs: &[f32], _batch: usize, actions: &mut [f32]) {
        let start = self.used as usize * self.record_len;
        match self.records.get(start..start + self.record_len) {
            Some(record) => {
                actions.copy_from_slice(record);
                self.used += 1;
            }
            None => {
                self.exhausted = true;
                actions.fill(f32::NAN);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Counting(f32);
    impl Policy for Counting {
        fn act(&mut self, _obs: &[f32], _batch: usize, actions: &mut [f32]) {
            for a in actions.iter_mut() {
                self.0 += 1.0;
                *a = self.0;
            }
        }
    }

    #[test]
    fn a_log_gives_back_its_whole_records_and_refuses_another_shape() {
        let dir = std::env::temp_dir().join(format!("shmrl-action-log-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (mut log, held) = ActionLog::open(&dir, 3, 2, 2).unwrap();
        assert!(held.is_empty());
        let mut live = Counting(0.0);
        let mut out = [0.0f32; 4];
        for _ in 0..3 {
            Recording {
                policy: &mut live,
                log: &mut log,
            }
            .act(&[], 2, &mut out);
        }
        log.check().unwrap();
        drop(log);
        // a kill in the middle of a record leaves part of it
        let path = log_path(&dir, 3);
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[1, 2, 3]).unwrap();
        drop(f);

        let (mut log, held) = ActionLog::open(&dir, 3, 2, 2).unwrap();
        assert_eq!(held.len(), 12);
        assert_eq!(log.records(), 3);
        let mut replay = Replaying::new(&held, 4);
        replay.act(&[], 2, &mut out);
        assert_eq!(out, [1.0, 2.0, 3.0, 4.0]);
        replay.act(&[], 2, &mut out);
        replay.act(&[], 2, &mut out);
        assert_eq!(out, [9.0, 10.0, 11.0, 12.0]);
        assert!(!replay.exhausted);
        replay.act(&[], 2, &mut out);
        assert!(replay.exhausted && out[0].is_nan());
        // resumed at the second record: the third is dropped, new ones follow the second
        log.truncate_to(2).unwrap();
        Recording {
            policy: &mut Counting(100.0),
            log: &mut log,
        }
        .act(&[], 2, &mut out);
        drop(log);
        let (_, held) = ActionLog::open(&dir, 3, 2, 2).unwrap();
        assert_eq!(&held[8..], [101.0, 102.0, 103.0, 104.0]);

        let err = ActionLog::open(&dir, 3, 4, 2).err().unwrap().to_string();
        assert!(err.contains("envs 2, this actor's is 4"), "{err}");
        std::fs::write(&path, b"junk").unwrap();
        let err = ActionLog::open(&dir, 3, 2, 2).err().unwrap().to_string();
        assert!(err.contains("not an action log"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
