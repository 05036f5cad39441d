//! How a node learns it must stop: SIGINT, SIGTERM or SIGHUP (its terminal went), kept for good.

use std::sync::atomic::AtomicBool;

/// Set for good by SIGINT, SIGTERM or SIGHUP. iceoryx2 keeps only the *last* signal and clears it when
/// read, so a SIGCONT right after a SIGTERM (GNU `timeout` sends exactly that) would erase the
/// request to stop; this flag cannot be overwritten.
pub(crate) fn termination_flag() -> &'static std::sync::Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<std::sync::Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = std::sync::Arc::new(AtomicBool::new(false));
        for signal in [
            signal_hook::consts::SIGINT,
            signal_hook::consts::SIGTERM,
            signal_hook::consts::SIGHUP,
        ] {
            // Chains to the handler installed before (iceoryx2's), which keeps working.
            if let Err(e) = signal_hook::flag::register(signal, flag.clone()) {
                tracing::warn!("cannot watch signal {signal}: {e}");
            }
        }
        flag
    })
}

/// False once SIGINT, SIGTERM or SIGHUP arrived, for a process that waits on no bus node of its own
/// (the first call starts watching the signals).
pub fn running() -> bool {
    !termination_flag().load(std::sync::atomic::Ordering::Relaxed)
}
