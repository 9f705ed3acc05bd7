//! Checkpoints: `<stem>.safetensors` (every net of the algorithm, f32) and `<stem>.json`
//! (caller metadata plus a description of the tensors) side by side.
//!
//! # Format
//!
//! * Tensor names are `"<prefix>.<var name>"`, the prefix being the var store's name from
//!   [`Algorithm::var_stores`] (`actor`, `actor_target`, `critic`, `critic1_target`, ...).
//! * An MLP's layers are `l0`, `l1`, ... in order, each with `weight` `[out, in]` (row-major,
//!   torch's `nn.Linear` layout) and `bias` `[out]`. The policy is therefore
//!   `actor.l0.weight`, `actor.l0.bias`, `actor.l1.weight`, ... up to
//!   `actor.l{L-1}.bias` with `L = len(policy_layer_sizes) − 1`, readable without libtorch (any
//!   safetensors reader) and with `safetensors.torch.load_file` in PyTorch. Its forward pass is
//!   ReLU between layers and tanh at the output. With `actor_average_tau` > 0 the evaluated
//!   policy is the averaged actor `actor_average.l*` (same layout) and the JSON's
//!   `policy_prefix` says so; `actor.l*` is then the online actor the actors explore with.
//! * Two-tower critics name their parts `state.l*`, `action.l*` and `head.l*`
//!   (e.g. `critic1.state.l0.weight`); concat critics are `l*` directly (`critic.l0.weight`).
//! * A Q-learner's online net is `q.*` and its target `q_target.*`, named as
//!   [`shmrl_proto::layout::QNetworkLayout::tensors`] lists them (`q.conv0.weight`,
//!   `q.bn0.running_mean`; for ego-attention `q.embedding.l0.weight`, `q.embedding.l0.bias`,
//!   `q.attention.query.weight`, `.key`, `.value`, `.output` (no biases); then `q.l0.weight`,
//!   `q.out.weight` or `q.value.*` / `q.advantage.*`).
//! * The JSON is the caller's metadata object plus `"tensors"` (sorted names),
//!   `"policy_layer_sizes"`, `"policy_layout"` (the [`shmrl_proto::layout::PolicyLayout`] the
//!   actors run, as JSON), `"policy_prefix"` (`"actor"`, or `"q"` for a Q-learner), and
//!   `"algorithm"`/`"updates"` unless the caller set them.
//!
//! Both files are written to temporary names, synced, then renamed into place, so a crash never
//! leaves a torn file under the final name. Optimiser state is not saved.

use crate::algorithms::Algorithm;
use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

fn with_ext(stem: &Path, ext: &str) -> PathBuf {
    let mut s = stem.as_os_str().to_owned();
    s.push(".");
    s.push(ext);
    PathBuf::from(s)
}

/// `<stem>.safetensors`
pub fn tensors_path(stem: &Path) -> PathBuf {
    with_ext(stem, "safetensors")
}

/// `<stem>.json`
pub fn metadata_path(stem: &Path) -> PathBuf {
    with_ext(stem, "json")
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("syncing {}", path.display()))
}

/// Saves every var store of `algorithm` to `<stem>.safetensors` and `metadata` (a JSON object,
/// or null) with the tensor description to `<stem>.json`. Creates the parent directory.
pub fn save(algorithm: &dyn Algorithm, path_stem: &Path, metadata: &Value) -> Result<()> {
    let mut json = match metadata {
        Value::Object(map) => map.clone(),
        Value::Null => serde_json::Map::new(),
        other => bail!("checkpoint metadata must be a JSON object, got {other}"),
    };
    if let Some(dir) = path_stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }

    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (prefix, vs) in algorithm.var_stores() {
        for (name, t) in vs.variables() {
            let t = if t.device() == Device::Cpu {
                t
            } else {
                t.to_device(Device::Cpu)
            };
            named.push((format!("{prefix}.{name}"), t.detach().contiguous()));
        }
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));

    json.insert(
        "tensors".into(),
        named.iter().map(|(n, _)| Value::from(n.as_str())).collect(),
    );
    json.insert(
        "policy_layer_sizes".into(),
        Value::from(algorithm.policy_layer_sizes()),
    );
    json.insert(
        "policy_layout".into(),
        serde_json::to_value(algorithm.policy_layout())?,
    );
    json.insert(
        "policy_prefix".into(),
        Value::from(algorithm.policy_prefix()),
    );
    json.entry("algorithm")
        .or_insert_with(|| Value::from(algorithm.name()));
    json.entry("updates")
        .or_insert_with(|| Value::from(algorithm.updates()));

    let tensors_final = tensors_path(path_stem);
    let json_final = metadata_path(path_stem);
    let tensors_tmp = with_ext(path_stem, "safetensors.tmp");
    let json_tmp = with_ext(path_stem, "json.tmp");

    Tensor::write_safetensors(&named, &tensors_tmp)
        .with_context(|| format!("writing {}", tensors_tmp.display()))?;
    sync_file(&tensors_tmp)?;
    {
        let mut f = std::fs::File::create(&json_tmp)
            .with_context(|| format!("creating {}", json_tmp.display()))?;
        serde_json::to_writer_pretty(&mut f, &Value::Object(json))?;
        f.write_all(b"\n")?;
        f.sync_all()
            .with_context(|| format!("syncing {}", json_tmp.display()))?;
    }
    std::fs::rename(&tensors_tmp, &tensors_final)
        .with_context(|| format!("renaming to {}", tensors_final.display()))?;
    std::fs::rename(&json_tmp, &json_final)
        .with_context(|| format!("renaming to {}", json_final.display()))?;
    Ok(())
}

/// Moves the checkpoint `<from>` to `<to>` (replacing it), with `key` set to `value` in its
/// metadata: how an evaluated candidate becomes the best checkpoint. The tensors are renamed,
/// not rewritten; the JSON goes through a synced temporary file as in [`save`].
pub fn promote(from: &Path, to: &Path, key: &str, value: Value) -> Result<()> {
    let from_json = metadata_path(from);
    let text = std::fs::read_to_string(&from_json)
        .with_context(|| format!("reading {}", from_json.display()))?;
    let mut json: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", from_json.display()))?;
    let Some(map) = json.as_object_mut() else {
        bail!("{}: expected a JSON object", from_json.display());
    };
    map.insert(key.to_string(), value);
    let json_tmp = with_ext(to, "json.tmp");
    {
        let mut f = std::fs::File::create(&json_tmp)
            .with_context(|| format!("creating {}", json_tmp.display()))?;
        serde_json::to_writer_pretty(&mut f, &json)?;
        f.write_all(b"\n")?;
        f.sync_all()
            .with_context(|| format!("syncing {}", json_tmp.display()))?;
    }
    let tensors_to = tensors_path(to);
    std::fs::rename(tensors_path(from), &tensors_to)
        .with_context(|| format!("renaming to {}", tensors_to.display()))?;
    std::fs::rename(&json_tmp, metadata_path(to))
        .with_context(|| format!("renaming to {}", metadata_path(to).display()))?;
    remove(from)
}

/// Deletes `<stem>.safetensors` and `<stem>.json` where they exist.
pub fn remove(stem: &Path) -> Result<()> {
    for path in [tensors_path(stem), metadata_path(stem)] {
        match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("removing {}", path.display()))
            }
            _ => {}
        }
    }
    Ok(())
}

/// Loads `<stem>.safetensors` into the var stores of `algorithm` and returns the metadata of
/// `<stem>.json`. Every tensor is checked (present, same shape) before any is copied, so a
/// failed load leaves the algorithm untouched; the error names each missing or mismatched
/// tensor. Tensors in the file the algorithm does not have are ignored. The update counter is
/// not restored here: use [`Algorithm::set_updates`] with the metadata's `"updates"`.
pub fn load(algorithm: &mut dyn Algorithm, path_stem: &Path) -> Result<Value> {
    let json_path = metadata_path(path_stem);
    let tensors_file = tensors_path(path_stem);
    let text = std::fs::read_to_string(&json_path)
        .with_context(|| format!("reading checkpoint metadata {}", json_path.display()))?;
    let metadata: Value = serde_json::from_str(&text)
        .with_context(|| format!("parsing checkpoint metadata {}", json_path.display()))?;

    let stored: HashMap<String, Tensor> = Tensor::read_safetensors(&tensors_file)
        .with_context(|| format!("reading checkpoint {}", tensors_file.display()))?
        .into_iter()
        .collect();

    let mut problems = Vec::new();
    let mut copies = Vec::new();
    for (prefix, vs) in algorithm.var_stores_mut() {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, var) in vars {
            let full = format!("{prefix}.{name}");
            match stored.get(&full) {
                None => problems.push(format!("missing tensor {full}")),
                Some(t) if t.size() != var.size() => problems.push(format!(
                    "tensor {full}: checkpoint shape {:?}, model expects {:?}",
                    t.size(),
                    var.size()
                )),
                Some(t) => copies.push((var, t.shallow_clone())),
            }
        }
    }
    if !problems.is_empty() {
        return Err(anyhow!(
            "checkpoint {} does not fit this {} model: {}",
            tensors_file.display(),
            algorithm.name(),
            problems.join("; ")
        ));
    }
    tch::no_grad(|| -> Result<()> {
        for (mut var, t) in copies {
            var.f_copy_(&t)?;
        }
        Ok(())
    })?;
    Ok(metadata)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::build;
    use shmrl_proto::config::{AlgorithmConfig, CriticShape, Td3Config};
    use tch::Kind;

    fn td3(actor_hidden: Vec<usize>) -> AlgorithmConfig {
        AlgorithmConfig::Td3(Td3Config {
            actor_hidden,
            critic: CriticShape::TwoTower {
                state_tower: vec![8],
                action_tower: vec![4],
                head: vec![6],
            },
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            hard_update_every: 0,
            actor_output_init: 0.5,
            actor_preactivation_l2: 0.0,
            actor_average_tau: 0.0,
            policy_delay: 2,
            target_noise: 0.2,
            target_noise_clip: 0.5,
        })
    }

    fn temp_stem(name: &str) -> PathBuf {
        std::env::temp_dir()
            .join(format!("shmrl-ckpt-test-{}-{name}", std::process::id()))
            .join("checkpoints")
            .join("best")
    }

    #[test]
    fn save_load_roundtrip_gives_identical_actions() {
        let stem = temp_stem("roundtrip");
        let config = td3(vec![16, 16]);
        let a = build(&config, 5, 3, Device::Cpu, 1);
        save(
            a.as_ref(),
            &stem,
            &serde_json::json!({"note": "x", "updates": 7}),
        )
        .unwrap();

        let mut b = build(&config, 5, 3, Device::Cpu, 2);
        let obs = Tensor::randn([9, 5], (Kind::Float, Device::Cpu));
        assert!(
            !a.act(&obs).equal(&b.act(&obs)),
            "different seeds differ before loading"
        );
        let meta = load(b.as_mut(), &stem).unwrap();
        assert!(a.act(&obs).equal(&b.act(&obs)));
        assert_eq!(a.policy_flat(), b.policy_flat());
        assert_eq!(meta["note"], "x");
        assert_eq!(meta["updates"], 7);
        assert_eq!(meta["algorithm"], "td3");
        assert_eq!(meta["policy_prefix"], "actor");
        assert_eq!(
            meta["policy_layer_sizes"],
            serde_json::json!([5, 16, 16, 3])
        );
        let names: Vec<&str> = meta["tensors"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        for n in [
            "actor.l0.weight",
            "actor.l2.bias",
            "critic2_target.head.l1.weight",
            "critic1.state.l0.bias",
        ] {
            assert!(names.contains(&n), "{n} in {names:?}");
        }
        // The file itself holds the documented names and layout.
        let raw: HashMap<String, Tensor> = Tensor::read_safetensors(tensors_path(&stem))
            .unwrap()
            .into_iter()
            .collect();
        assert_eq!(raw["actor.l0.weight"].size(), vec![16, 5]);
        assert_eq!(raw.len(), names.len());
        assert!(!with_ext(&stem, "safetensors.tmp").exists());
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }

    #[test]
    fn q_learner_roundtrip_keeps_batch_norm_statistics_and_layout() {
        let stem = temp_stem("q-roundtrip");
        let config: AlgorithmConfig = toml::from_str(
            "name = \"dueling-dqn\"\nnetwork = \"cnn\"\nobs_shape = [7, 5]\ncnn_channels = [3, 4]\nhidden = [8]",
        )
        .unwrap();
        let mut a = build(&config, 35, 4, Device::Cpu, 1);
        // Updates move the batch-norm running statistics away from (0, 1).
        for _ in 0..3 {
            let mut b = crate::algorithms::test_util::random_batch(16, 35, 1);
            b.actions = Tensor::randint(4, [16, 1], (Kind::Float, Device::Cpu));
            a.update(&b);
        }
        save(a.as_ref(), &stem, &serde_json::json!({})).unwrap();

        let mut b = build(&config, 35, 4, Device::Cpu, 2);
        let obs = Tensor::randn([9, 35], (Kind::Float, Device::Cpu)) * 2.0;
        assert_ne!(a.policy_flat(), b.policy_flat(), "different seeds differ");
        let meta = load(b.as_mut(), &stem).unwrap();
        b.set_updates(meta["updates"].as_u64().unwrap());
        assert_eq!(a.policy_flat(), b.policy_flat());
        assert!(a.act(&obs).equal(&b.act(&obs)));
        assert_eq!(b.updates(), 3);
        assert_eq!(meta["algorithm"], "dueling-dqn");
        assert_eq!(meta["policy_prefix"], "q");
        assert_eq!(meta["policy_layout"]["kind"], "q-network");
        assert_eq!(
            meta["policy_layout"]["conv"]["channels"],
            serde_json::json!([3, 4])
        );
        assert_eq!(meta["policy_layout"]["dueling"], true);
        let raw: HashMap<String, Tensor> = Tensor::read_safetensors(tensors_path(&stem))
            .unwrap()
            .into_iter()
            .collect();
        let mean = Vec::<f32>::try_from(&raw["q.bn0.running_mean"]).unwrap();
        assert!(
            mean.iter().any(|&m| m != 0.0),
            "running mean saved: {mean:?}"
        );
        for name in [
            "q_target.bn1.running_var",
            "q.advantage.weight",
            "q_target.value.bias",
        ] {
            assert!(raw.contains_key(name), "{name}");
        }
        assert_eq!(raw["q.conv1.weight"].size(), vec![4, 3, 3, 3]);
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }

    #[test]
    fn load_with_other_shape_names_the_tensor() {
        let stem = temp_stem("shape");
        let a = build(&td3(vec![16]), 5, 3, Device::Cpu, 1);
        save(a.as_ref(), &stem, &serde_json::json!({})).unwrap();

        let mut b = build(&td3(vec![12]), 5, 3, Device::Cpu, 1);
        let before = b.policy_flat();
        let err = load(b.as_mut(), &stem).unwrap_err().to_string();
        assert!(
            err.contains("actor.l0.weight") && err.contains("[16, 5]"),
            "{err}"
        );
        assert_eq!(b.policy_flat(), before, "a failed load changes nothing");

        // A DDPG model loading a TD3 file misses its `critic.*` tensors.
        let ddpg = AlgorithmConfig::Ddpg(shmrl_proto::config::DdpgConfig {
            actor_hidden: vec![16],
            critic: CriticShape::Concat {
                hidden: vec![8],
                layer_norm: false,
            },
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            hard_update_every: 0,
            actor_output_init: 3e-3,
            actor_preactivation_l2: 0.0,
            actor_average_tau: 0.0,
        });
        let mut c = build(&ddpg, 5, 3, Device::Cpu, 1);
        let err = load(c.as_mut(), &stem).unwrap_err().to_string();
        assert!(err.contains("missing tensor critic.l0.weight"), "{err}");
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }
}
