//! A SIGINT reaches every node of a process, not only the first that waits: its own test binary,
//! since the signal is the whole process's.

use shmrl_proto::channels::RunNode;
use std::time::Duration;

#[test]
fn one_sigint_stops_every_node_of_the_process() {
    let first = RunNode::create("termination-test", "first").unwrap();
    let second = RunNode::create("termination-test", "second").unwrap();
    // A wait installs iceoryx2's handler; before it, SIGINT would end the test process.
    assert!(first.keep_running() && second.keep_running());
    // SAFETY: raise only delivers a signal to this process, whose handler is installed.
    assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
    assert!(
        !first.wait(Duration::from_millis(10)),
        "the first node heard it"
    );
    assert!(
        !second.wait(Duration::from_millis(10)),
        "the second node must hear the same SIGINT"
    );
    assert!(
        !first.keep_running() && !second.keep_running(),
        "and it stays heard"
    );
}
