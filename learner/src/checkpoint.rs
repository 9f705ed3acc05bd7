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
//! * The optimisers' state goes to a third file, `<stem>.optimizer.safetensors`, as
//!   `"<optimiser>.exp_avg.<var name>"` and `".exp_avg_sq."` (the optimiser named as its var
//!   store: `actor`, `critic1`, `q`, ...), with each one's step count in the JSON's
//!   `"optimizer_steps"`. Evaluating a policy never needs it; resuming training does
//!   ([`load_training_state`]).
//!
//! Every file is written to a temporary name, synced, then renamed into place, so a crash never
//! leaves a torn file under the final name.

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

/// `<stem>.optimizer.safetensors`
pub fn optimizer_path(stem: &Path) -> PathBuf {
    with_ext(stem, "optimizer.safetensors")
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
    let mut optimizer_state: Vec<(String, Tensor)> = Vec::new();
    let mut optimizer_steps = serde_json::Map::new();
    for (name, adam) in algorithm.optimizers() {
        optimizer_steps.insert(name.into(), Value::from(adam.steps()));
        for (key, t) in adam.state() {
            optimizer_state.push((
                format!("{name}.{key}"),
                t.to_device(Device::Cpu).contiguous(),
            ));
        }
    }
    json.insert("optimizer_steps".into(), Value::Object(optimizer_steps));

    let tensors_final = tensors_path(path_stem);
    let json_final = metadata_path(path_stem);
    let tensors_tmp = with_ext(path_stem, "safetensors.tmp");
    let json_tmp = with_ext(path_stem, "json.tmp");

    Tensor::write_safetensors(&named, &tensors_tmp)
        .with_context(|| format!("writing {}", tensors_tmp.display()))?;
    sync_file(&tensors_tmp)?;
    let optimizer_final = optimizer_path(path_stem);
    let optimizer_tmp = with_ext(path_stem, "optimizer.safetensors.tmp");
    if !optimizer_state.is_empty() {
        Tensor::write_safetensors(&optimizer_state, &optimizer_tmp)
            .with_context(|| format!("writing {}", optimizer_tmp.display()))?;
        sync_file(&optimizer_tmp)?;
    }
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
    if !optimizer_state.is_empty() {
        std::fs::rename(&optimizer_tmp, &optimizer_final)
            .with_context(|| format!("renaming to {}", optimizer_final.display()))?;
    }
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
    if optimizer_path(from).exists() {
        std::fs::rename(optimizer_path(from), optimizer_path(to))
            .with_context(|| format!("renaming to {}", optimizer_path(to).display()))?;
    }
    std::fs::rename(&json_tmp, metadata_path(to))
        .with_context(|| format!("renaming to {}", metadata_path(to).display()))?;
    remove(from)
}

/// Copies the checkpoint `<from>` to `<to>` (each file through a synced temporary one, the
/// JSON last).
pub fn copy(from: &Path, to: &Path) -> Result<()> {
    for (src, dst) in [
        (tensors_path(from), tensors_path(to)),
        (optimizer_path(from), optimizer_path(to)),
        (metadata_path(from), metadata_path(to)),
    ] {
        if !src.exists() {
            continue;
        }
        let tmp = with_ext(&dst, "tmp");
        std::fs::copy(&src, &tmp)
            .with_context(|| format!("copying {} to {}", src.display(), tmp.display()))?;
        sync_file(&tmp)?;
        std::fs::rename(&tmp, &dst).with_context(|| format!("renaming to {}", dst.display()))?;
    }
    Ok(())
}

/// Writes `json` to `path` through a synced temporary file.
pub fn write_json(path: &Path, json: &Value) -> Result<()> {
    let tmp = with_ext(&path.with_extension(""), "json.tmp");
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        serde_json::to_writer_pretty(&mut f, json)?;
        f.write_all(b"\n")?;
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
}

/// Deletes `<stem>.safetensors` and `<stem>.json` where they exist.
pub fn remove(stem: &Path) -> Result<()> {
    for path in [
        tensors_path(stem),
        metadata_path(stem),
        optimizer_path(stem),
    ] {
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

/// [`load`], then what resuming training needs beyond the weights: the update counter and
/// every optimiser's step count and moments from `<stem>.optimizer.safetensors`. The optimiser
/// state is checked in full before the weights are loaded, and the weights in full before
/// anything is copied, so a refused checkpoint leaves the algorithm untouched; a checkpoint
/// without optimiser state is refused, naming the file.
pub fn load_training_state(algorithm: &mut dyn Algorithm, path_stem: &Path) -> Result<Value> {
    let file = optimizer_path(path_stem);
    let stored: HashMap<String, Tensor> = Tensor::read_safetensors(&file)
        .with_context(|| {
            format!(
                "reading optimiser state {} (needed to resume)",
                file.display()
            )
        })?
        .into_iter()
        .collect();
    let json_path = metadata_path(path_stem);
    let text = std::fs::read_to_string(&json_path)
        .with_context(|| format!("reading checkpoint metadata {}", json_path.display()))?;
    let peek: Value = serde_json::from_str(&text)
        .with_context(|| format!("parsing checkpoint metadata {}", json_path.display()))?;
    let steps_of = |name: &str| peek["optimizer_steps"][name].as_u64();
    let updates = peek["updates"]
        .as_u64()
        .ok_or_else(|| anyhow!("{}: \"updates\" missing", json_path.display()))?;
    let mut problems = Vec::new();
    for (name, adam) in algorithm.optimizers() {
        if steps_of(name).is_none() {
            problems.push(format!("optimizer_steps.{name}: missing"));
        }
        let get = |key: &str| {
            stored
                .get(&format!("{name}.{key}"))
                .map(|t| t.shallow_clone())
        };
        problems.extend(
            adam.state_problems(get)
                .into_iter()
                .map(|p| format!("{name}: {p}")),
        );
    }
    if !problems.is_empty() {
        bail!(
            "optimiser state {} does not fit this {} model: {}",
            file.display(),
            algorithm.name(),
            problems.join("; ")
        );
    }
    let metadata = load(algorithm, path_stem)?;
    for (name, adam) in algorithm.optimizers_mut() {
        let get = |key: &str| {
            stored
                .get(&format!("{name}.{key}"))
                .map(|t| t.shallow_clone())
        };
        let steps = steps_of(name).expect("checked above");
        adam.load_state(steps, get)
            .map_err(|p| anyhow!("{name}: {}", p.join("; ")))?;
    }
    algorithm.set_updates(updates);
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

    /// `updates` updates of `a` on batches drawn from a generator seeded with `seed`, not from
    /// libtorch's global one, which tests running beside this one draw from too.
    fn train(a: &mut dyn Algorithm, updates: usize, seed: u64) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect() };
        for _ in 0..updates {
            // (obs, action, reward, next_obs) of 32 transitions
            type Columns = (Vec<f32>, Vec<f32>, f32, Vec<f32>);
            let columns: Vec<Columns> = (0..32).map(|_| (v(5), v(3), v(1)[0], v(5))).collect();
            let rows: Vec<crate::algorithms::test_util::Row> = columns
                .iter()
                .map(|(o, a, r, o2)| (&o[..], &a[..], *r, &o2[..], 0.0, 0.0))
                .collect();
            let batch = crate::algorithms::test_util::batch(&rows, 0.99);
            a.update(&batch);
        }
    }

    fn all_weights(a: &dyn Algorithm) -> Vec<(String, Vec<f32>)> {
        let mut out = Vec::new();
        for (prefix, vs) in a.var_stores() {
            let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
            vars.sort_by(|x, y| x.0.cmp(&y.0));
            for (name, t) in vars {
                let flat: Vec<f32> = Vec::try_from(t.flatten(0, -1)).unwrap();
                out.push((format!("{prefix}.{name}"), flat));
            }
        }
        out
    }

    #[test]
    fn a_resumed_learner_continues_bit_for_bit_and_a_weights_only_one_does_not() {
        let stem = temp_stem("resume");
        // no target noise: it would draw from libtorch's global generator
        let mut config = td3(vec![16, 16]);
        if let AlgorithmConfig::Td3(c) = &mut config {
            c.target_noise = 0.0;
        }
        let mut uninterrupted = build(&config, 5, 3, Device::Cpu, 1);
        train(uninterrupted.as_mut(), 11, 7);
        save(uninterrupted.as_ref(), &stem, &serde_json::json!({})).unwrap();
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(metadata_path(&stem)).unwrap()).unwrap();
        // the actor steps every policy_delay = 2 updates: 5 of 11
        assert_eq!(meta["optimizer_steps"]["actor"], 5);
        assert_eq!(meta["optimizer_steps"]["critic1"], 11);
        train(uninterrupted.as_mut(), 9, 8);

        let mut resumed = build(&config, 5, 3, Device::Cpu, 2);
        load_training_state(resumed.as_mut(), &stem).unwrap();
        assert_eq!(resumed.updates(), 11);
        train(resumed.as_mut(), 9, 8);
        assert_eq!(
            all_weights(resumed.as_ref()),
            all_weights(uninterrupted.as_ref())
        );

        // weights and counter alone: Adam restarts with zero moments and bias corrections of
        // step 1, so the next updates differ
        let mut cold = build(&config, 5, 3, Device::Cpu, 2);
        let meta = load(cold.as_mut(), &stem).unwrap();
        cold.set_updates(meta["updates"].as_u64().unwrap());
        train(cold.as_mut(), 9, 8);
        assert_ne!(
            all_weights(cold.as_ref()),
            all_weights(uninterrupted.as_ref())
        );
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }

    #[test]
    fn resuming_without_optimiser_state_or_from_another_shape_names_the_problem() {
        let stem = temp_stem("resume-refused");
        let a = build(&td3(vec![16, 16]), 5, 3, Device::Cpu, 1);
        save(a.as_ref(), &stem, &serde_json::json!({})).unwrap();

        let mut other = build(&td3(vec![8, 8]), 5, 3, Device::Cpu, 2);
        let before = all_weights(other.as_ref());
        let err = load_training_state(other.as_mut(), &stem).unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("actor: tensor exp_avg.l0.weight: stored shape [16, 5], expected [8, 5]"),
            "{msg}"
        );
        assert_eq!(
            all_weights(other.as_ref()),
            before,
            "a refused resume changes nothing"
        );

        std::fs::remove_file(optimizer_path(&stem)).unwrap();
        let mut same = build(&td3(vec![16, 16]), 5, 3, Device::Cpu, 2);
        let msg = format!(
            "{:#}",
            load_training_state(same.as_mut(), &stem).unwrap_err()
        );
        assert!(
            msg.contains("best.optimizer.safetensors (needed to resume)"),
            "{msg}"
        );
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }

    #[test]
    fn promote_and_remove_carry_the_optimiser_state() {
        let stem = temp_stem("promote-optimizer");
        let best = stem.with_file_name("best2");
        let a = build(&td3(vec![16, 16]), 5, 3, Device::Cpu, 1);
        save(a.as_ref(), &stem, &serde_json::json!({})).unwrap();
        assert!(optimizer_path(&stem).exists());
        promote(&stem, &best, "eval", serde_json::json!(1)).unwrap();
        assert!(!optimizer_path(&stem).exists());
        assert!(optimizer_path(&best).exists());
        remove(&best).unwrap();
        assert!(!optimizer_path(&best).exists());
        std::fs::remove_dir_all(stem.parent().unwrap().parent().unwrap()).ok();
    }
}
