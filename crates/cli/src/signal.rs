//! The stop signals: how `polab serve`, `work`, `reproduce` and `train` learn that a VM is
//! being preempted or a user pressed Ctrl-C.

use tokio::sync::watch;

/// Turns true at the first SIGTERM or SIGINT; a second one ends the process at once, for a
/// user who will not wait for the checkpoint (exit status 128 + the signal's number, as the
/// shell reports a process that a signal killed). The handlers are in place when it returns
/// (a signal that came before the spawned task first ran would otherwise kill the process).
pub(crate) fn stop_signal() -> std::io::Result<watch::Receiver<bool>> {
    let (tx, rx) = watch::channel(false);
    let mut signals = Signals::listen()?;
    tokio::spawn(async move {
        signals.next().await;
        tracing::info!("stopping: runs checkpoint, and jobs go back to the queue");
        let _ = tx.send(true);
        let status = signals.next().await;
        std::process::exit(status);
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

    /// Waits for the next signal; the exit status that its default action would give.
    async fn next(&mut self) -> i32 {
        #[cfg(unix)]
        tokio::select! {
            _ = self.interrupt.recv() => 130,
            _ = self.term.recv() => 143,
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
            130
        }
    }
}
