//! The actor's copy of the policy: the newest broadcast weights of this run's layout.

use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_policy::{from_layout, Policy};
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::wire::WeightsHeader;

pub struct VariableClient {
    weights: Subscriber<Ipc, [f32], WeightsHeader>,
    layout: PolicyLayout,
    spec_hash: u64,
    layout_hash: u64,
    warned: bool,
    policy: Option<Box<dyn Policy>>,
    /// The version of `policy` (0: none yet) and how many versions were taken.
    pub version: u64,
    pub updates: u64,
}

impl VariableClient {
    pub fn connect(node: &RunNode, layout: PolicyLayout, spec_hash: u64) -> Result<VariableClient> {
        let weights = node
            .weights()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("weights subscriber: {e:?}"))?;
        Ok(VariableClient {
            weights,
            layout_hash: layout.hash(),
            layout,
            spec_hash,
            warned: false,
            policy: None,
            version: 0,
            updates: 0,
        })
    }

    /// Takes the newest weights if a newer version arrived. Weights of another run or layout
    /// are ignored (logged once); weights that do not build a policy are logged and skipped.
    pub fn poll(&mut self) {
        let Ok(Some(sample)) = self.weights.receive() else {
            return;
        };
        let header: WeightsHeader = *sample.user_header();
        if header.spec_hash != self.spec_hash || header.layout_hash != self.layout_hash {
            if !self.warned {
                tracing::error!(
                    "ignoring weights version {}: spec hash {:#x} / layout {:#x}, expected {:#x} / {:#x}",
                    header.version, header.spec_hash, header.layout_hash, self.spec_hash,
                    self.layout_hash
                );
                self.warned = true;
            }
            return;
        }
        if header.version <= self.version {
            return;
        }
        match from_layout(&self.layout, sample.payload()) {
            Ok(policy) => {
                self.policy = Some(policy);
                self.version = header.version;
                self.updates += 1;
            }
            Err(e) => tracing::error!("weights version {}: {e}", header.version),
        }
    }

    /// The newest policy, once one arrived.
    pub fn policy(&mut self) -> Option<&mut dyn Policy> {
        match &mut self.policy {
            Some(policy) => Some(policy.as_mut()),
            None => None,
        }
    }
}
