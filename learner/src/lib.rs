//! shmrl learner: the algorithm library (nets, batches, DDPG/TD3, checkpoints) behind the
//! learner process.

pub mod algorithms;
pub mod allocator;
pub mod backprop;
pub mod batch;
pub mod batch_stream;
pub mod checkpoint;
pub mod checkpointer;
pub mod demonstrations;
pub mod denormals;
pub mod device;
pub mod evaluator;
pub mod metrics;
pub mod nets;
pub mod priority_sink;
pub mod run;
pub mod side_thread;
pub mod telemetry;
pub mod tensorboard;
pub mod variable_source;
