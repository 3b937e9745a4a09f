//! Stopping on SIGINT and SIGTERM: the first asks the process to stop (its
//! loops poll the flag and wind down: a server saves its run, an agent stops
//! its robot), a second one ends the process at once.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set when SIGINT or SIGTERM has arrived.
#[derive(Debug, Clone)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    pub fn stopped(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Installs the handlers (once per process is enough; more is harmless).
pub fn stop_on_signals() -> std::io::Result<StopFlag> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registered first: a signal arriving when the flag is already set
        // exits (status 1) before the flag is set again.
        signal_hook::flag::register_conditional_shutdown(sig, 1, flag.clone())?;
        signal_hook::flag::register(sig, flag.clone())?;
    }
    Ok(StopFlag(flag))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_signal_sets_the_flag() {
        let f = stop_on_signals().unwrap();
        assert!(!f.stopped());
        signal_hook::low_level::raise(signal_hook::consts::SIGTERM).unwrap();
        assert!(f.stopped());
    }
}
