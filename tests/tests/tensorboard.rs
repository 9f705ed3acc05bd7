//! The learner's TensorBoard event file (`runs/<id>/tb/`), read back by TensorBoard's own Python
//! reader and compared, scalar by scalar, with `metrics.csv`.

use serde_json::Value;
use shmrl_tests::{run_topology, u};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const QUICK: &str = "tests/topologies/quick.toml";

/// Reads `argv[1]` (a tb/ folder) three ways and prints one JSON object: TensorBoard's record
/// reader, which checks both CRCs of every frame and raises on a bad one (the loaders above it
/// stop silently at a bad record, so the counts below would be short); `EventAccumulator`
/// keeping every scalar (size guidance 0); and `EventFileLoader`, the compat path that turns
/// `simple_value` into the scalars plugin's tensors as TensorBoard's UI reads them.
const READER: &str = r#"
import glob, json, os, struct, sys
from tensorboard.backend.event_processing import event_accumulator, event_file_loader
from tensorboard.compat.tensorflow_stub import errors, pywrap_tensorflow
from tensorboard.util import tensor_util

tb = sys.argv[1]
files = sorted(glob.glob(os.path.join(tb, "events.out.tfevents.*")))
assert len(files) == 1, files
path = files[0]

records = 0
reader = pywrap_tensorflow.PyRecordReader_New(path.encode(), 0, b"", None)
while True:
    try:
        reader.GetNext()
    except errors.OutOfRangeError:
        break
    records += 1

acc = event_accumulator.EventAccumulator(path, size_guidance={event_accumulator.SCALARS: 0})
acc.Reload()
bits = lambda v: struct.unpack("<I", struct.pack("<f", v))[0]
scalars = {
    tag: [[e.step, e.wall_time, bits(e.value)] for e in acc.Scalars(tag)]
    for tag in acc.Tags()[event_accumulator.SCALARS]
}

migrated = 0
for event in event_file_loader.EventFileLoader(path).Load():
    for v in event.summary.value:
        assert v.metadata.plugin_data.plugin_name == "scalars", v
        assert tensor_util.make_ndarray(v.tensor).dtype.name == "float32", v
        migrated += 1

print(json.dumps({
    "file": os.path.basename(path),
    "bytes": os.path.getsize(path),
    "file_version": acc.file_version,
    "records": records,
    "migrated_scalars": migrated,
    "scalars": scalars,
}))
"#;

fn venv_python() -> PathBuf {
    shmrl_tests::venv_python("tensorboard", "installs tensorboard==2.21.0")
}

/// One scalar: (step, wall seconds, the value's f32 bits).
type Scalar = (u64, f64, u32);

/// metrics.csv's rows, per name in file order; wall_s is seconds since the learner started.
fn csv_scalars(path: &Path) -> BTreeMap<String, Vec<Scalar>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("wall_s,updates,env_steps,name,value"));
    let mut by_name: BTreeMap<String, Vec<Scalar>> = BTreeMap::new();
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 5, "{line}");
        let value: f64 = f[4].parse().unwrap_or_else(|e| panic!("{line}: {e}"));
        by_name.entry(f[3].to_string()).or_default().push((
            f[2].parse().unwrap(),
            f[0].parse().unwrap(),
            (value as f32).to_bits(),
        ));
    }
    by_name
}

fn same_f32(a: u32, b: u32) -> bool {
    a == b || (f32::from_bits(a).is_nan() && f32::from_bits(b).is_nan())
}

#[test]
fn tensorboard_s_reader_gets_every_scalar_of_metrics_csv_from_the_event_file() {
    let python = venv_python();
    let (summary, run_dir) = run_topology(
        "tensorboard",
        QUICK,
        &[
            "--set",
            "run.learner_updates=0",
            "--set",
            "run.env_steps=3000",
        ],
    );
    assert_eq!(summary["budget_reached"], true, "{summary}");
    assert_eq!(u(&summary, "env_steps"), 3000, "{summary}");

    let tb = run_dir.join("tb");
    let out = Command::new(&python)
        .arg("-c")
        .arg(READER)
        .arg(&tb)
        .output()
        .expect("start the venv's python");
    assert!(
        out.status.success(),
        "TensorBoard's reader failed on {}:\n{}",
        tb.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let read: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stdout));
    });
    eprintln!(
        "{}: {} bytes, {} records",
        read["file"], read["bytes"], read["records"]
    );

    let csv = csv_scalars(&run_dir.join("metrics.csv"));
    let rows: usize = csv.values().map(Vec::len).sum();
    for name in [
        "charts/episodic_return",
        "losses/qf1_loss",
        "losses/actor_loss",
        "eval/success_rate",
        "charts/SPS",
        "charts/updates_per_second",
        "charts/buffer_fill",
        "charts/weight_staleness/actor-0",
        "charts/weight_staleness/actor-1",
    ] {
        assert!(
            csv.contains_key(name),
            "{name} not in metrics.csv: {:?}",
            csv.keys()
        );
    }
    assert!(rows > 100, "a 3000-step run logs more than {rows} rows");

    assert_eq!(read["file_version"].as_f64(), Some(2.0), "brain.Event:2");
    assert_eq!(
        u(&read, "records") as usize,
        rows + 1,
        "one record per CSV row plus the file version; every frame's CRCs checked"
    );
    assert_eq!(u(&read, "migrated_scalars") as usize, rows);

    let tags = read["scalars"].as_object().unwrap();
    assert_eq!(
        tags.keys().collect::<Vec<_>>(),
        csv.keys().collect::<Vec<_>>(),
        "the same tags as metrics.csv's names"
    );
    // The event's wall time is Unix seconds; the row's wall_s, seconds since the learner started
    // (to the millisecond): one offset, the learner's start, relates every pair.
    let mut offsets = Vec::with_capacity(rows);
    for (tag, rows) in &csv {
        let events = tags[tag].as_array().unwrap();
        assert_eq!(
            events.len(),
            rows.len(),
            "{tag}: events vs metrics.csv rows"
        );
        for (i, (e, &(step, wall_s, bits))) in events.iter().zip(rows).enumerate() {
            let e_step = e[0].as_u64().unwrap();
            let e_wall = e[1].as_f64().unwrap();
            let e_bits = e[2].as_u64().unwrap() as u32;
            assert_eq!(e_step, step, "{tag} #{i}: step");
            assert!(
                same_f32(e_bits, bits),
                "{tag} #{i} at step {step}: {} in the event file, {} in metrics.csv",
                f32::from_bits(e_bits),
                f32::from_bits(bits)
            );
            offsets.push(e_wall - wall_s);
        }
    }
    let lo = offsets.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = offsets.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    assert!(hi - lo < 0.002, "wall time offsets spread {lo}..{hi}");
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    assert!(
        lo < now && lo > now - 3600.0,
        "the learner started at Unix time {lo}, now is {now}"
    );
}
