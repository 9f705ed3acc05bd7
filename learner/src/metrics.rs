//! `metrics.csv`: one long-format schema (`wall_s,updates,env_steps,name,value`) for every
//! scalar the learner logs, so any new metric needs no new column. Every row also goes, as a
//! scalar of the same name and value at step `env_steps`, into a TensorBoard event file in
//! `tb/` beside it (`tensorboard --logdir runs/`). A thread of its own formats and writes both;
//! the learner's loop only queues rows.

use crate::tensorboard::{unix_now, EventWriter};
use anyhow::{anyhow, Context, Result};
use shmrl_proto::wire::EpisodeRecord;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::mpsc::{channel, Sender};
use std::thread::JoinHandle;
use std::time::Instant;

/// What the learner hands the writer thread.
enum Message {
    Row {
        wall_s: f64,
        updates: u64,
        env_steps: u64,
        name: String,
        value: f64,
    },
    /// Write out everything so far, and answer with the first error since the last flush.
    Flush(Sender<Result<(), String>>),
}

pub struct Metrics {
    /// Rows go to a thread of their own that formats and writes them, so the learner's loop
    /// only queues them.
    rows: Sender<Message>,
    writer: Option<JoinHandle<()>>,
    start: Instant,
    /// The episode record's exploration level: `charts/epsilon` for ε-greedy actors (CleanRL's
    /// name), `charts/exploration_sigma` for Gaussian noise.
    exploration_metric: &'static str,
}

/// The writer thread's side: the CSV and `tb/events.out.tfevents.*` beside it.
struct Files {
    csv: BufWriter<std::fs::File>,
    tb: EventWriter,
    /// Unix time at the learner's start: an event's wall time is this plus the row's `wall_s`.
    start_unix: f64,
    first_error: Option<String>,
}

impl Files {
    fn write(&mut self, wall_s: f64, updates: u64, env_steps: u64, name: &str, value: f64) {
        let csv = writeln!(self.csv, "{wall_s:.3},{updates},{env_steps},{name},{value}")
            .map_err(anyhow::Error::from);
        let step = i64::try_from(env_steps).unwrap_or(i64::MAX);
        let tb = self
            .tb
            .add_scalar(name, value as f32, step, self.start_unix + wall_s);
        for result in [csv, tb] {
            if let Err(e) = result {
                self.first_error.get_or_insert(format!("{e:#}"));
            }
        }
    }

    fn flush(&mut self) -> Result<(), String> {
        let csv = self.csv.flush().map_err(anyhow::Error::from);
        let tb = self.tb.flush();
        for result in [csv, tb] {
            if let Err(e) = result {
                self.first_error.get_or_insert(format!("{e:#}"));
            }
        }
        match self.first_error.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

impl Metrics {
    pub fn create(path: &Path, epsilon_greedy: bool) -> Result<Metrics> {
        Self::open(path, epsilon_greedy, false)
    }

    /// [`Metrics::create`], or with `append` (a restarted learner) the rows go after those of
    /// the lives before; each life's `wall_s` counts from its own start.
    pub fn open(path: &Path, epsilon_greedy: bool, append: bool) -> Result<Metrics> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let empty = file.metadata().map(|m| m.len() == 0).unwrap_or(true);
        let mut csv = BufWriter::new(file);
        if empty {
            writeln!(csv, "wall_s,updates,env_steps,name,value")?;
        }
        let tb_dir = path.parent().unwrap_or(Path::new("")).join("tb");
        let mut files = Files {
            csv,
            tb: EventWriter::create(&tb_dir)?,
            start_unix: unix_now(),
            first_error: None,
        };
        let (rows, inbox) = channel::<Message>();
        let writer = std::thread::Builder::new()
            .name("metrics".into())
            .spawn(move || {
                for message in inbox {
                    match message {
                        Message::Row {
                            wall_s,
                            updates,
                            env_steps,
                            name,
                            value,
                        } => files.write(wall_s, updates, env_steps, &name, value),
                        Message::Flush(answer) => {
                            let _ = answer.send(files.flush());
                        }
                    }
                }
                let _ = files.flush();
            })
            .context("starting the metrics writer thread")?;
        Ok(Metrics {
            rows,
            writer: Some(writer),
            start: Instant::now(),
            exploration_metric: if epsilon_greedy {
                "charts/epsilon"
            } else {
                "charts/exploration_sigma"
            },
        })
    }

    pub fn log(&mut self, updates: u64, env_steps: u64, name: &str, value: f64) {
        let _ = self.rows.send(Message::Row {
            wall_s: self.start.elapsed().as_secs_f64(),
            updates,
            env_steps,
            name: name.to_string(),
            value,
        });
    }

    /// One finished training episode, as an actor reported it.
    pub fn log_episode(&mut self, updates: u64, env_steps: u64, ep: &EpisodeRecord) {
        let rows = [
            ("charts/episodic_return", ep.episode_return),
            ("charts/episodic_length", ep.length as f64),
            ("charts/success", ep.success as f64),
            (self.exploration_metric, ep.exploration_sigma as f64),
        ];
        for (name, value) in rows {
            self.log(updates, env_steps, name, value);
        }
    }

    /// Waits until every row logged so far is in the CSV and the event file; the first write
    /// that failed since the last flush is reported here.
    pub fn flush(&mut self) -> Result<()> {
        let (answer, reply) = channel();
        self.rows
            .send(Message::Flush(answer))
            .map_err(|_| anyhow!("the metrics writer thread has stopped"))?;
        reply
            .recv()
            .map_err(|_| anyhow!("the metrics writer thread has stopped"))?
            .map_err(|e| anyhow!("writing metrics: {e}"))
    }
}

impl Drop for Metrics {
    /// The writer drains its queue and flushes when the queue closes.
    fn drop(&mut self) {
        let (closed, _) = channel();
        drop(std::mem::replace(&mut self.rows, closed));
        if let Some(writer) = self.writer.take() {
            let _ = writer.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restarted_learner_appends_to_the_csv_under_its_one_header() {
        let dir = std::env::temp_dir().join(format!("shmrl-metrics-append-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.csv");
        let mut first = Metrics::open(&path, false, false).unwrap();
        first.log(1, 10, "a", 1.0);
        first.flush().unwrap();
        drop(first);
        let mut next = Metrics::open(&path, false, true).unwrap();
        next.log(2, 20, "a", 2.0);
        next.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert_eq!(lines[0], "wall_s,updates,env_steps,name,value");
        assert!(
            lines[1].ends_with(",1,10,a,1") && lines[2].ends_with(",2,20,a,2"),
            "{text}"
        );
        // a new run (no append) starts the file over
        drop(Metrics::open(&path, false, false).unwrap());
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn episodes_write_four_rows_under_the_actor_kind_s_exploration_name() {
        let dir = std::env::temp_dir().join(format!("shmrl-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.csv");
        let mut m = Metrics::create(&path, true).unwrap();
        let ep = EpisodeRecord {
            episode_return: 2.5,
            length: 7,
            success: 1,
            exploration_sigma: 0.25,
            ..Default::default()
        };
        m.log_episode(3, 40, &ep);
        m.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let rows: Vec<Vec<&str>> = text
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        let named: Vec<(&str, &str)> = rows.iter().map(|r| (r[3], r[4])).collect();
        assert_eq!(
            named,
            [
                ("charts/episodic_return", "2.5"),
                ("charts/episodic_length", "7"),
                ("charts/success", "1"),
                ("charts/epsilon", "0.25"),
            ]
        );
        assert!(rows.iter().all(|r| r[1] == "3" && r[2] == "40"));
    }

    #[test]
    fn every_row_also_goes_to_a_tensorboard_event_file_in_tb_beside_the_csv() {
        use crate::tensorboard::tests::{fields, records, varint};
        let dir = std::env::temp_dir().join(format!("shmrl-metrics-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut m = Metrics::create(&dir.join("metrics.csv"), false).unwrap();
        m.log(5, 1234, "losses/qf1_loss", 0.1);
        m.log(6, 1300, "eval/success_rate", 1.0);
        m.flush().unwrap();
        let files: Vec<_> = std::fs::read_dir(dir.join("tb"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(files.len(), 1, "{files:?}");
        let name = files[0].file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let recs = records(&std::fs::read(&files[0]).unwrap());
        assert_eq!(recs.len(), 3, "the file version, then one event per row");
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        let rows: Vec<Vec<&str>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        let now = crate::tensorboard::unix_now();
        let mut offsets = Vec::new();
        for (rec, row) in recs[1..].iter().zip(&rows) {
            let f = fields(rec);
            let wall = f64::from_le_bytes(f[0].1.clone().try_into().unwrap());
            assert!(wall <= now && wall > now - 60.0, "{wall} vs {now}");
            offsets.push(wall - row[0].parse::<f64>().unwrap());
            assert_eq!(varint(&f[1].1, &mut 0), row[2].parse::<u64>().unwrap());
            let value = fields(&fields(&f[2].1)[0].1);
            assert_eq!(value[0].1, row[3].as_bytes());
            let v = f32::from_le_bytes(value[1].1.clone().try_into().unwrap());
            assert_eq!(v, row[4].parse::<f64>().unwrap() as f32);
        }
        // Both wall clocks come from one reading: they differ by the start's Unix time.
        assert!((offsets[0] - offsets[1]).abs() < 0.002, "{offsets:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
