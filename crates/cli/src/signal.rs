//! The stop signals: how `polab serve`, `work`, `reproduce` and `train` learn that a VM is
//! being preempted or a user pressed Ctrl-C.

use tokio::sync::watch;

/// Turns true at the first SIGTERM or SIGINT. The handlers are in place when it returns (a
/// signal that came before the spawned task first ran would otherwise kill the process).
pub(crate) fn stop_signal() -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    #[cfg(unix)]
    let [mut term, mut interrupt] = {
        use tokio::signal::unix::{SignalKind, signal};
        [SignalKind::terminate(), SignalKind::interrupt()]
            .map(|kind| signal(kind).expect("a signal handler"))
    };
    tokio::spawn(async move {
        #[cfg(unix)]
        tokio::select! {
            _ = interrupt.recv() => {}
            _ = term.recv() => {}
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("stopping: runs checkpoint, and jobs go back to the queue");
        let _ = tx.send(true);
    });
    rx
}
