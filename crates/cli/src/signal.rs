//! The stop signals: how `polab serve`, `work`, `reproduce` and `train` learn that a VM is
//! being preempted or a user pressed Ctrl-C.

use tokio::sync::watch;

/// Turns true at the first SIGTERM or SIGINT. A second Ctrl-C (SIGINT) ends the process at
/// once, with the status the shell reports for it (130), for a user who will not wait for
/// the checkpoint; a second SIGTERM is ignored, since process managers send one to every
/// process of a group (systemd stopping a unit, then the worker its job's group). The
/// handlers are in place when it returns (a signal that came before the spawned task first
/// ran would otherwise kill the process).
pub(crate) fn stop_signal() -> std::io::Result<watch::Receiver<bool>> {
    let (tx, rx) = watch::channel(false);
    let mut signals = Signals::listen()?;
    tokio::spawn(async move {
        signals.next().await;
        tracing::info!("stopping: runs checkpoint, and jobs go back to the queue");
        let _ = tx.send(true);
        signals.next_interrupt().await;
        std::process::exit(130);
    });
    Ok(rx)
}

/// SIGTERM and SIGINT, or Ctrl-C where there are no such signals.
struct Signals {
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
    #[cfg(unix)]
    interrupt: tokio::signal::unix::Signal,
}

impl Signals {
    fn listen() -> std::io::Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(Self {
                term: signal(SignalKind::terminate())?,
                interrupt: signal(SignalKind::interrupt())?,
            })
        }
        #[cfg(not(unix))]
        Ok(Self {})
    }

    /// Waits for the next SIGTERM or SIGINT.
    async fn next(&mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.term.recv() => {}
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
    }

    /// Waits for the next SIGINT; SIGTERMs, still caught, are let pass.
    async fn next_interrupt(&mut self) {
        #[cfg(unix)]
        self.interrupt.recv().await;
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
    }
}
