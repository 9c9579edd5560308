//! Ctrl-C and SIGTERM: what the long-running commands wait on to stop cleanly.

use btfrig::fit::Cancel;

/// Resolves on the first Ctrl-C (SIGINT) or SIGTERM.
pub async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// A cancel handle that the first Ctrl-C or SIGTERM raises (a blocking fit stops at its next
/// check and writes the report of its last iterate); a second one ends the process at once.
/// Watched from a thread with its own small runtime, so it works outside async code.
pub fn cancel_on_signal() -> Cancel {
    let cancel = Cancel::new();
    let raised = cancel.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            wait_for_signal().await;
            tracing::warn!("signal received: stopping after the current step (again to abort)");
            raised.cancel();
            wait_for_signal().await;
            std::process::exit(130);
        });
    });
    cancel
}
