//! shmrl learner: the algorithm library (nets, batches, DDPG/TD3, checkpoints) behind the
//! learner process.

pub mod algorithms;
pub mod batch;
pub mod checkpoint;
pub mod nets;
pub mod run;
