//! Where a deterministic run keeps its consistent cuts, and which one a resume starts from.
//!
//! A cut is named by the rows the replay server had inserted when it was taken. The server
//! writes `replay/cut-<rows>.bin` (a replay snapshot), the learner `checkpoints/cuts/<rows>.*`
//! (its training state, a copy of `best` as it stood, and `<rows>.cut.json` last, which marks the
//! cut complete). The actors need no file of their own: their action logs hold every step, and
//! the snapshot says how far each actor had got. Each side keeps its two newest cuts (the one
//! before is deleted as the next is begun), so a run killed while one side is writing still
//! has a cut both sides hold.

use std::path::{Path, PathBuf};

/// Cuts each side keeps (the newest, and the one before it).
pub const KEEP: usize = 2;

pub fn replay_cut_path(run_dir: &Path, rows: u64) -> PathBuf {
    run_dir.join("replay").join(format!("cut-{rows}.bin"))
}

pub fn learner_cuts_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("cuts")
}

/// The stem of the learner's training state at the cut (`<stem>.safetensors`, …).
pub fn learner_cut_stem(run_dir: &Path, rows: u64) -> PathBuf {
    learner_cuts_dir(run_dir).join(rows.to_string())
}

/// The stem of the copy of `best` as it stood at the cut.
pub fn learner_cut_best_stem(run_dir: &Path, rows: u64) -> PathBuf {
    learner_cuts_dir(run_dir).join(format!("{rows}-best"))
}

/// The learner's record of the cut, written last.
pub fn learner_cut_record(run_dir: &Path, rows: u64) -> PathBuf {
    learner_cuts_dir(run_dir).join(format!("{rows}.cut.json"))
}

/// Numbers `n` of the files `<prefix><n><suffix>` in `dir`, ascending.
fn numbered(dir: &Path, prefix: &str, suffix: &str) -> Vec<u64> {
    let mut found: Vec<u64> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let name = entry.file_name().into_string().ok()?;
            name.strip_prefix(prefix)?
                .strip_suffix(suffix)?
                .parse()
                .ok()
        })
        .collect();
    found.sort_unstable();
    found
}

/// The replay server's complete cuts (a `.tmp` being written is not one).
pub fn replay_cuts(run_dir: &Path) -> Vec<u64> {
    numbered(&run_dir.join("replay"), "cut-", ".bin")
}

/// The learner's complete cuts.
pub fn learner_cuts(run_dir: &Path) -> Vec<u64> {
    numbered(&learner_cuts_dir(run_dir), "", ".cut.json")
}

/// The cuts of `have` to delete before a new one is written, so that `KEEP` remain with it.
pub fn to_prune(have: &[u64]) -> &[u64] {
    &have[..have.len().saturating_sub(KEEP - 1)]
}

/// The newest cut both sides hold completely.
pub fn latest_common(run_dir: &Path) -> Result<u64, String> {
    let (replay, learner) = (replay_cuts(run_dir), learner_cuts(run_dir));
    replay
        .iter()
        .rev()
        .find(|rows| learner.contains(rows))
        .copied()
        .ok_or_else(|| {
            format!(
                "{}: no consistent cut to resume a deterministic run from (the replay server's \
                 cuts at rows {replay:?}, the learner's at {learner:?}; one is taken every \
                 run.deterministic_cut_every env steps)",
                run_dir.display()
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_cut_both_sides_completed_is_the_one_resumed() {
        let dir = std::env::temp_dir().join(format!("shmrl-cuts-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(latest_common(&dir)
            .unwrap_err()
            .contains("no consistent cut"));
        std::fs::create_dir_all(dir.join("replay")).unwrap();
        std::fs::create_dir_all(learner_cuts_dir(&dir)).unwrap();
        for rows in [1000, 2000, 3000] {
            std::fs::write(replay_cut_path(&dir, rows), b"").unwrap();
        }
        // the replay server's newest is still being written; the learner's 3000 is not complete
        std::fs::write(dir.join("replay/cut-4000.bin.tmp"), b"").unwrap();
        for rows in [2000, 3000] {
            std::fs::write(
                learner_cut_stem(&dir, rows).with_extension("safetensors"),
                b"",
            )
            .unwrap();
        }
        std::fs::write(learner_cut_record(&dir, 2000), b"{}").unwrap();
        assert_eq!(replay_cuts(&dir), [1000, 2000, 3000]);
        assert_eq!(learner_cuts(&dir), [2000]);
        assert_eq!(latest_common(&dir), Ok(2000));
        assert_eq!(to_prune(&[1000, 2000, 3000]), [1000, 2000]);
        assert!(to_prune(&[2000]).is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
