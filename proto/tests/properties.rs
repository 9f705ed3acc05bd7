//! Arbitrary input to the topology parser: it never panics, and what it refuses names what is
//! wrong.

use proptest::prelude::*;
use shmrl_proto::Topology;

const MINIMAL: &str =
    "[run]\nname = \"p\"\nlearner_updates = 100\n[env]\nid = \"quadrotor\"\n[algorithm]\nname = \"td3\"\n";

/// Real keys of every section, each set to arbitrary values below.
const KEYS: &[&str] = &[
    "seed",
    "run.env_steps",
    "run.learner_updates",
    "run.final_eval_episodes",
    "algorithm.tau",
    "algorithm.gamma",
    "algorithm.n_step",
    "algorithm.actor_hidden",
    "algorithm.policy_delay",
    "actors.count",
    "actors.chunk_size",
    "actors.max_steps_ahead",
    "actors.exploration.sigma_start",
    "replay.capacity",
    "replay.sampler",
    "replay.alpha",
    "learner.batch_size",
    "learner.threads",
    "learner.lr_schedule",
    "learner.fp32_matmul",
    "learner.updates_per_insert",
];

const VALUE: &str = "(-?[0-9]{1,7}|-?[0-9]\\.[0-9]{1,4}|\"[a-z]{0,8}\"|true|\\[[0-9]{1,3}(, [0-9]{1,3}){0,2}\\]|[a-z]{1,5}|nan|inf)";

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,300}") {
        let _ = Topology::parse(&text, "fuzz", &[]);
    }

    #[test]
    fn arbitrary_toml_shaped_text_never_panics(
        text in "(\\[(run|env|algorithm|actors|replay|learner)\\]\n|[a-z_]{1,12} = (\"[a-z0-9]{0,6}\"|-?[0-9]{1,6}|[0-9]\\.[0-9]+|true|\\[[0-9, ]{0,8}\\])\n){0,14}"
    ) {
        let _ = Topology::parse(&text, "fuzz", &[]);
    }

    #[test]
    fn an_override_is_taken_or_refused_naming_its_key(
        key in proptest::sample::select(KEYS),
        value in VALUE,
    ) {
        if let Err(e) = Topology::parse(MINIMAL, "fuzz", &[format!("{key}={value}")]) {
            let message = e.to_string();
            let leaf = key.rsplit('.').next().unwrap();
            prop_assert!(message.contains(leaf), "{key}={value}: {message}");
        }
    }
}
