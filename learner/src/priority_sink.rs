//! Prioritized replay: each trained batch's |TD| errors go back to the replay server, slot by
//! slot, with the generation that tells the server whether the slot still holds that row.

use anyhow::{anyhow, bail, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::wire::{PrioritiesHeader, PriorityUpdate, SampledSlot};

pub struct PrioritySink {
    publisher: Publisher<Ipc, [PriorityUpdate], PrioritiesHeader>,
    spec_hash: u64,
    /// Priority entries (one per trained row) and messages sent.
    pub updates_sent: u64,
    pub messages_sent: u64,
}

impl PrioritySink {
    pub fn connect(node: &RunNode, spec_hash: u64, batch_size: usize) -> Result<PrioritySink> {
        let publisher = node
            .priorities()?
            .publisher_builder()
            .initial_max_slice_len(batch_size)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow!("priorities publisher: {e:?}"))?;
        Ok(PrioritySink {
            publisher,
            spec_hash,
            updates_sent: 0,
            messages_sent: 0,
        })
    }

    /// `td` holds one |TD error| per row of the batch drawn for `request_id`;
    /// `algorithm` names the source in errors.
    pub fn send(
        &mut self,
        algorithm: &str,
        request_id: u64,
        learner_update: u64,
        sampled: &[SampledSlot],
        td: Option<&[f32]>,
    ) -> Result<()> {
        let Some(td) = td else {
            bail!("algorithm {algorithm} returns no TD errors; replay.sampler = \"prioritized\" needs them");
        };
        let count = sampled.len();
        if td.len() != count {
            bail!(
                "algorithm {algorithm} returned {} TD errors for a batch of {count}",
                td.len()
            );
        }
        let sample = self
            .publisher
            .loan_slice_uninit(count)
            .map_err(|e| anyhow!("loaning a priority update: {e:?}"))?;
        let mut sample = sample.write_from_fn(|i| PriorityUpdate {
            slot: sampled[i].slot,
            generation: sampled[i].generation,
            td_abs: td[i],
        });
        *sample.user_header_mut() = PrioritiesHeader {
            spec_hash: self.spec_hash,
            learner_update,
            request_id,
            count: count as u32,
            _pad: 0,
        };
        sample
            .send()
            .map_err(|e| anyhow!("sending a priority update: {e:?}"))?;
        self.updates_sent += count as u64;
        self.messages_sent += 1;
        Ok(())
    }
}
