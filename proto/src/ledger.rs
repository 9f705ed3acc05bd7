//! What each life of an actor published, counted on the actor's side so that it survives the
//! process. A life (the first start, then each restart by the launcher) maps a 64-byte file,
//! `ledger/actor-<i>-life-<k>.bin` in the run folder, into memory and counts a chunk there
//! *before* sending it. The counts live in the page cache, so a `kill -9` loses none of them:
//! the launcher then reconciles each life's count against the replay server's own count of that
//! life, and a chunk that never arrived shows as lost instead of vanishing from both sides.
//!
//! Layout (native-endian u64 words): magic, version, actor, life, pid, chunks, rows, env_steps,
//! and a finished flag (1 once the life exited through its own shutdown path).

use std::fs::OpenOptions;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

const MAGIC: u64 = u64::from_le_bytes(*b"shmrlLED");
const VERSION: u64 = 1;
// The words of the file, in order.
const W_MAGIC: usize = 0;
const W_VERSION: usize = 1;
const W_ACTOR: usize = 2;
const W_LIFE: usize = 3;
const W_PID: usize = 4;
const W_CHUNKS: usize = 5;
const W_ROWS: usize = 6;
const W_ENV_STEPS: usize = 7;
const W_FINISHED: usize = 8;
const WORDS: usize = 9;
const FILE_LEN: usize = 64 * 2;

/// The ledger file of one actor life.
pub fn ledger_path(run_dir: &Path, actor: usize, life: u32) -> PathBuf {
    run_dir
        .join("ledger")
        .join(format!("actor-{actor}-life-{life}.bin"))
}

/// One life's counts as read back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LifeLedger {
    pub actor: usize,
    pub life: u32,
    pub pid: u32,
    pub chunks: u64,
    pub rows: u64,
    pub env_steps: u64,
    pub finished: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error("{path}: {source}")]
    Io { path: String, source: io::Error },
    #[error("{path}: {what}")]
    Corrupt { path: String, what: String },
}

/// The actor's side: a shared mapping of its life's file.
pub struct LedgerWriter {
    words: *mut AtomicU64,
    path: PathBuf,
}

// SAFETY: the mapping is owned by this value and only touched through atomics.
unsafe impl Send for LedgerWriter {}

impl LedgerWriter {
    /// Creates (or truncates) the life's file and maps it.
    pub fn create(run_dir: &Path, actor: usize, life: u32) -> Result<LedgerWriter, LedgerError> {
        let path = ledger_path(run_dir, actor, life);
        let io_err = |source| LedgerError::Io {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(path.parent().expect("ledger/ has a parent")).map_err(io_err)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .map_err(io_err)?;
        file.set_len(FILE_LEN as u64).map_err(io_err)?;
        use std::os::fd::AsRawFd;
        // SAFETY: a fresh shared mapping of a file we just sized; unmapped in Drop.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                FILE_LEN,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(io_err(io::Error::last_os_error()));
        }
        let writer = LedgerWriter {
            words: ptr.cast(),
            path,
        };
        writer.word(W_VERSION).store(VERSION, Ordering::Relaxed);
        writer.word(W_ACTOR).store(actor as u64, Ordering::Relaxed);
        writer
            .word(W_LIFE)
            .store(u64::from(life), Ordering::Relaxed);
        writer
            .word(W_PID)
            .store(u64::from(std::process::id()), Ordering::Relaxed);
        // The magic last: a reader never takes a half-written header for a ledger.
        writer.word(W_MAGIC).store(MAGIC, Ordering::Release);
        Ok(writer)
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        debug_assert!(i < WORDS);
        // SAFETY: i < WORDS and the mapping holds FILE_LEN ≥ WORDS·8 bytes, 8-aligned (page).
        unsafe { &*self.words.add(i) }
    }

    /// Counts one chunk of `rows` rows, before it is sent.
    pub fn count_chunk(&self, rows: u64) {
        self.word(W_CHUNKS).fetch_add(1, Ordering::Relaxed);
        self.word(W_ROWS).fetch_add(rows, Ordering::Release);
    }

    pub fn set_env_steps(&self, env_steps: u64) {
        self.word(W_ENV_STEPS).store(env_steps, Ordering::Relaxed);
    }

    /// The life exits through its own shutdown path.
    pub fn finish(&self) {
        self.word(W_FINISHED).store(1, Ordering::Release);
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for LedgerWriter {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `create`, unmapped once.
        unsafe {
            libc::munmap(self.words.cast(), FILE_LEN);
        }
    }
}

/// Reads one life's file; a short, foreign or mislabelled file is an error naming it.
pub fn read_life(path: &Path) -> Result<LifeLedger, LedgerError> {
    let shown = || path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| LedgerError::Io {
        path: shown(),
        source,
    })?;
    let corrupt = |what: String| LedgerError::Corrupt {
        path: shown(),
        what,
    };
    if bytes.len() != FILE_LEN {
        return Err(corrupt(format!(
            "{} bytes, expected {FILE_LEN}",
            bytes.len()
        )));
    }
    let w: Vec<u64> = bytes[..WORDS * 8]
        .chunks_exact(8)
        .map(|c| u64::from_ne_bytes(c.try_into().expect("8 bytes")))
        .collect();
    if w[W_MAGIC] != MAGIC {
        return Err(corrupt(format!(
            "magic {:#018x}, expected {MAGIC:#018x} (not an actor ledger)",
            w[W_MAGIC]
        )));
    }
    if w[W_VERSION] != VERSION {
        return Err(corrupt(format!(
            "version {}, expected {VERSION}",
            w[W_VERSION]
        )));
    }
    if w[W_FINISHED] > 1 {
        return Err(corrupt(format!(
            "finished flag {}, expected 0 or 1",
            w[W_FINISHED]
        )));
    }
    Ok(LifeLedger {
        actor: w[W_ACTOR] as usize,
        life: w[W_LIFE] as u32,
        pid: w[W_PID] as u32,
        chunks: w[W_CHUNKS],
        rows: w[W_ROWS],
        env_steps: w[W_ENV_STEPS],
        finished: w[W_FINISHED] == 1,
    })
}

/// Every life of `actor` that left a ledger, in life order, stopping at the first life without
/// a file. Each file must name the actor and life its name says.
pub fn read_lives(run_dir: &Path, actor: usize) -> Result<Vec<LifeLedger>, LedgerError> {
    let mut lives = Vec::new();
    for life in 0.. {
        let path = ledger_path(run_dir, actor, life);
        if !path.exists() {
            break;
        }
        let ledger = read_life(&path)?;
        if ledger.actor != actor || ledger.life != life {
            return Err(LedgerError::Corrupt {
                path: path.display().to_string(),
                what: format!(
                    "holds actor {} life {}, expected actor {actor} life {life}",
                    ledger.actor, ledger.life
                ),
            });
        }
        lives.push(ledger);
    }
    Ok(lives)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("shmrl-ledger-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn counts_survive_the_writer_and_lives_read_in_order() {
        let dir = scratch("lives");
        {
            let first = LedgerWriter::create(&dir, 3, 0).unwrap();
            first.count_chunk(16);
            first.count_chunk(5);
            first.set_env_steps(40);
            // Dropped without `finish`: a life that was killed.
        }
        let second = LedgerWriter::create(&dir, 3, 1).unwrap();
        second.count_chunk(16);
        second.finish();
        let lives = read_lives(&dir, 3).unwrap();
        assert_eq!(lives.len(), 2);
        let pid = std::process::id();
        assert_eq!(
            lives[0],
            LifeLedger {
                actor: 3,
                life: 0,
                pid,
                chunks: 2,
                rows: 21,
                env_steps: 40,
                finished: false
            }
        );
        assert_eq!(
            (lives[1].chunks, lives[1].rows, lives[1].finished),
            (1, 16, true)
        );
        assert!(read_lives(&dir, 4).unwrap().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_foreign_or_short_file_is_named_with_what_is_wrong() {
        let dir = scratch("corrupt");
        drop(LedgerWriter::create(&dir, 0, 0).unwrap());
        let path = ledger_path(&dir, 0, 0);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[0] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let err = read_lives(&dir, 0).unwrap_err().to_string();
        assert!(
            err.contains("actor-0-life-0.bin") && err.contains("not an actor ledger"),
            "{err}"
        );
        std::fs::write(&path, &bytes[..10]).unwrap();
        let err = read_life(&path).unwrap_err().to_string();
        assert!(err.ends_with("10 bytes, expected 128"), "{err}");
        // A file under another life's name.
        drop(LedgerWriter::create(&dir, 0, 0).unwrap());
        std::fs::rename(ledger_path(&dir, 0, 0), ledger_path(&dir, 0, 1)).unwrap();
        drop(LedgerWriter::create(&dir, 0, 0).unwrap());
        let err = read_lives(&dir, 0).unwrap_err().to_string();
        assert!(
            err.ends_with("holds actor 0 life 0, expected actor 0 life 1"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
