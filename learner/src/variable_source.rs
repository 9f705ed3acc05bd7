//! Broadcasts the policy's flat weights to the actors, each under a new version.

use crate::algorithms::Algorithm;
use anyhow::{anyhow, Result};
use iceoryx2::port::publisher::Publisher;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::wire::WeightsHeader;

pub struct VariableSource {
    publisher: Publisher<Ipc, [f32], WeightsHeader>,
    spec_hash: u64,
    layout_hash: u64,
    /// The last version sent (0 before the first).
    pub version: u64,
}

impl VariableSource {
    pub fn connect(
        node: &RunNode,
        spec_hash: u64,
        layout_hash: u64,
        parameter_count: usize,
    ) -> Result<VariableSource> {
        let publisher = node
            .weights()?
            .publisher_builder()
            .initial_max_slice_len(parameter_count)
            .create()
            .map_err(|e| anyhow!("weights publisher: {e:?}"))?;
        Ok(VariableSource {
            publisher,
            spec_hash,
            layout_hash,
            version: 0,
        })
    }

    pub fn broadcast(&mut self, algorithm: &dyn Algorithm) -> Result<()> {
        let flat = algorithm.policy_flat();
        self.version += 1;
        let mut sample = self
            .publisher
            .loan_slice_uninit(flat.len())
            .map_err(|e| anyhow!("loaning weights: {e:?}"))?;
        *sample.user_header_mut() = WeightsHeader {
            spec_hash: self.spec_hash,
            version: self.version,
            learner_step: algorithm.updates(),
            layout_hash: self.layout_hash,
            len: flat.len() as u64,
        };
        sample
            .write_from_slice(&flat)
            .send()
            .map_err(|e| anyhow!("sending weights: {e:?}"))?;
        Ok(())
    }

    /// Hands the last broadcast to actors that subscribed after it (iceoryx2 delivers a
    /// service's history when the publisher looks at its connections).
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = self.publisher.update_connections();
    }
}
