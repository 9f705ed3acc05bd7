//! The run's data shape, resolved once by the launcher from one env and handed to every
//! process as `runs/<id>/shape.json`, so a process that steps no env (the replay server) needs
//! no env code to size its rows.

use crate::wire::RowLayout;
use crate::Topology;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunShape {
    /// The env the shape was read from (checked against the topology's).
    pub env_id: String,
    pub obs_dim: usize,
    /// Floats per action in a row (1 for a discrete action: its index).
    pub action_dim: usize,
    /// Number of discrete actions; None for a Box action space.
    pub discrete_actions: Option<usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum ShapeError {
    #[error(
        "--shape: required for the {role} (the run's shape.json, which `shmrl run` writes into \
         the run folder; `shmrl shape --topology T --out F` writes one)"
    )]
    Missing { role: String },
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error(
        "run shape: obs_dim {obs_dim}, action_dim {action_dim}; this process's env gives \
         obs_dim {env_obs_dim}, action_dim {env_action_dim}"
    )]
    Mismatch {
        obs_dim: usize,
        action_dim: usize,
        env_obs_dim: usize,
        env_action_dim: usize,
    },
    #[error("{path}: shape of env {found:?}, but the topology's [env] id is {expected:?}")]
    OtherEnv {
        path: String,
        found: String,
        expected: String,
    },
}

impl RunShape {
    pub fn rows(&self) -> RowLayout {
        RowLayout::new(self.obs_dim, self.action_dim)
    }

    /// Refuses an env whose rows are not the shape's (a process started with another config).
    pub fn check(&self, env_rows: RowLayout) -> Result<(), ShapeError> {
        if env_rows == self.rows() {
            return Ok(());
        }
        Err(ShapeError::Mismatch {
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            env_obs_dim: env_rows.obs_dim,
            env_action_dim: env_rows.action_dim,
        })
    }

    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        std::fs::write(path, text + "\n")
    }

    /// Reads `path` and checks it belongs to `topology`'s env.
    pub fn load(path: &Path, topology: &Topology) -> Result<RunShape, ShapeError> {
        let file_error = |message: String| ShapeError::File {
            path: path.display().to_string(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file_error(e.to_string()))?;
        let shape: RunShape = serde_json::from_str(&text).map_err(|e| file_error(e.to_string()))?;
        if shape.obs_dim == 0 || shape.action_dim == 0 {
            return Err(file_error(format!(
                "obs_dim {} and action_dim {}: expected both ≥ 1",
                shape.obs_dim, shape.action_dim
            )));
        }
        if shape.env_id != topology.env.id {
            return Err(ShapeError::OtherEnv {
                path: path.display().to_string(),
                found: shape.env_id,
                expected: topology.env.id.clone(),
            });
        }
        Ok(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topology(env: &str) -> Topology {
        let text = format!(
            "[run]\nname = \"t\"\nenv_steps = 10\n[env]\nid = \"{env}\"\n[algorithm]\nname = \"td3\"\n"
        );
        Topology::parse(&text, "test", &[]).unwrap()
    }

    #[test]
    fn a_saved_shape_loads_back_and_refuses_another_env_or_bad_fields() {
        let dir = std::env::temp_dir().join(format!("shmrl-shape-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("shape.json");
        let shape = RunShape {
            env_id: "quadrotor".into(),
            obs_dim: 9,
            action_dim: 2,
            discrete_actions: None,
        };
        shape.save(&path).unwrap();
        assert_eq!(
            RunShape::load(&path, &topology("quadrotor")).unwrap(),
            shape
        );
        assert_eq!(shape.rows().row_len(), 2 * 9 + 2 + 4);
        shape.check(RowLayout::new(9, 2)).unwrap();
        let err = shape.check(RowLayout::new(10, 2)).unwrap_err().to_string();
        assert!(
            err.contains("obs_dim 9") && err.contains("obs_dim 10"),
            "{err}"
        );

        let err = RunShape::load(&path, &topology("half-cheetah"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("\"quadrotor\"") && err.contains("\"half-cheetah\""),
            "{err}"
        );

        std::fs::write(
            &path,
            r#"{"env_id": "quadrotor", "obs_dim": 0, "action_dim": 2, "discrete_actions": null}"#,
        )
        .unwrap();
        let err = RunShape::load(&path, &topology("quadrotor"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("obs_dim 0"), "{err}");

        std::fs::write(&path, r#"{"env_id": "quadrotor", "obs": 9}"#).unwrap();
        let err = RunShape::load(&path, &topology("quadrotor"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("shape.json") && err.contains("obs"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
