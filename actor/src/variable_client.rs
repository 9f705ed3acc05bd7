//! The actor's copy of the policy: the newest broadcast weights of this run's layout. Weights
//! of another run or layout, an older version, a length that disagrees with the header, a
//! non-finite weight or a payload that does not build the layout are not taken; each kind of
//! refusal is counted (in the actor's report) and logged once.

use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_policy::{from_layout, Policy};
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::wire::WeightsHeader;

/// Why a broadcast was not taken.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightsRefusal {
    /// Another run spec or policy layout.
    Foreign(String),
    /// Not newer than the version held.
    Stale,
    /// The header's length, a weight's value, or the layout disagrees with the payload.
    Malformed(String),
}

/// Checks one broadcast against this actor's run (`spec_hash`, `layout_hash`) and the version
/// it holds; the payload's fit to the layout is checked when the policy is built.
pub fn check_weights(
    header: &WeightsHeader,
    payload: &[f32],
    (spec_hash, layout_hash): (u64, u64),
    held_version: u64,
) -> Result<(), WeightsRefusal> {
    if header.spec_hash != spec_hash || header.layout_hash != layout_hash {
        return Err(WeightsRefusal::Foreign(format!(
            "weights version {}: spec hash {:#x} / layout {:#x}, expected {:#x} / {:#x}",
            header.version, header.spec_hash, header.layout_hash, spec_hash, layout_hash
        )));
    }
    if header.version <= held_version {
        return Err(WeightsRefusal::Stale);
    }
    if header.len != payload.len() as u64 {
        return Err(WeightsRefusal::Malformed(format!(
            "weights version {}: len {} in the header, {} floats in the payload",
            header.version,
            header.len,
            payload.len()
        )));
    }
    if let Some(i) = payload.iter().position(|w| !w.is_finite()) {
        return Err(WeightsRefusal::Malformed(format!(
            "weights version {}: weight {i} is {}, expected a finite number",
            header.version, payload[i]
        )));
    }
    Ok(())
}

pub struct VariableClient {
    weights: Subscriber<Ipc, [f32], WeightsHeader>,
    layout: PolicyLayout,
    spec_hash: u64,
    layout_hash: u64,
    logged: std::collections::HashSet<&'static str>,
    policy: Option<Box<dyn Policy>>,
    /// The version of `policy` (0: none yet), the learner's update count it was sent at,
    /// and how many versions were taken.
    pub version: u64,
    pub learner_step: u64,
    pub updates: u64,
    /// Broadcasts refused: of another run or layout, and malformed.
    pub refused_foreign: u64,
    pub refused_malformed: u64,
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
            logged: std::collections::HashSet::new(),
            policy: None,
            version: 0,
            learner_step: 0,
            updates: 0,
            refused_foreign: 0,
            refused_malformed: 0,
        })
    }

    /// Takes the newest weights if a newer version arrived (see the module's doc for what is
    /// refused).
    pub fn poll(&mut self) {
        let Ok(Some(sample)) = self.weights.receive() else {
            return;
        };
        let header: WeightsHeader = *sample.user_header();
        let checked = check_weights(
            &header,
            sample.payload(),
            (self.spec_hash, self.layout_hash),
            self.version,
        )
        .and_then(|()| {
            from_layout(&self.layout, sample.payload()).map_err(|e| {
                WeightsRefusal::Malformed(format!("weights version {}: {e}", header.version))
            })
        });
        match checked {
            Ok(policy) => {
                self.policy = Some(policy);
                self.version = header.version;
                self.learner_step = header.learner_step;
                self.updates += 1;
            }
            Err(WeightsRefusal::Stale) => {}
            Err(WeightsRefusal::Foreign(why)) => {
                self.refused_foreign += 1;
                self.log_once("foreign weights", &why);
            }
            Err(WeightsRefusal::Malformed(why)) => {
                self.refused_malformed += 1;
                self.log_once("malformed weights", &why);
            }
        }
    }

    fn log_once(&mut self, kind: &'static str, message: &str) {
        if self.logged.insert(kind) {
            tracing::error!("refused ({kind}; logged once, counted always): {message}");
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use shmrl_proto::layout::PolicyLayout;

    const RUN: (u64, u64) = (7, 9);

    fn header(version: u64, len: usize) -> WeightsHeader {
        WeightsHeader {
            spec_hash: RUN.0,
            version,
            learner_step: 1,
            layout_hash: RUN.1,
            len: len as u64,
        }
    }

    #[test]
    fn each_kind_of_bad_broadcast_is_named() {
        let payload = [0.5f32; 4];
        assert_eq!(check_weights(&header(2, 4), &payload, RUN, 1), Ok(()));
        assert_eq!(
            check_weights(&header(1, 4), &payload, RUN, 1),
            Err(WeightsRefusal::Stale)
        );
        let foreign = WeightsHeader {
            layout_hash: 3,
            ..header(2, 4)
        };
        assert!(matches!(
            check_weights(&foreign, &payload, RUN, 1),
            Err(WeightsRefusal::Foreign(m)) if m.contains("layout 0x3, expected 0x7 / 0x9")
        ));
        assert_eq!(
            check_weights(&header(2, 5), &payload, RUN, 1),
            Err(WeightsRefusal::Malformed(
                "weights version 2: len 5 in the header, 4 floats in the payload".into()
            ))
        );
        let nan = [0.5, f32::NAN, 0.5, 0.5];
        assert_eq!(
            check_weights(&header(2, 4), &nan, RUN, 1),
            Err(WeightsRefusal::Malformed(
                "weights version 2: weight 1 is NaN, expected a finite number".into()
            ))
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 256,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        /// Arbitrary broadcasts never panic, and a policy is built only from one that passes
        /// every check and fits the layout ([3, 4, 2]: 26 weights).
        #[test]
        fn arbitrary_broadcasts_never_panic_and_only_fitting_ones_build(
            version in 0u64..4,
            len in 0usize..40,
            claimed in 0usize..40,
            bits in proptest::collection::vec(any::<u32>(), 40),
            finite in any::<bool>(),
        ) {
            let layout = PolicyLayout::TanhMlp { layer_sizes: vec![3, 4, 2] };
            let payload: Vec<f32> = bits[..len]
                .iter()
                .map(|&b| if finite { (b % 1000) as f32 / 500.0 - 1.0 } else { f32::from_bits(b) })
                .collect();
            let header = header(version, if claimed < 20 { len } else { claimed });
            let built = check_weights(&header, &payload, RUN, 1)
                .ok()
                .and_then(|()| from_layout(&layout, &payload).ok());
            if built.is_some() {
                prop_assert_eq!(payload.len(), 26);
                prop_assert!(version > 1 && payload.iter().all(|w| w.is_finite()));
            }
        }
    }
}
