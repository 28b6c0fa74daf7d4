//! One module per top-level subcommand.
pub mod calib;
pub mod log;
pub mod model;
pub mod replay;
pub mod run;
pub mod sensors;
pub mod servo;
pub mod sim;
pub mod slam;
pub mod slam_map;
pub mod slam_map_rgbd;
pub mod slam_odom;
pub mod walk;
pub mod walk_sweep;

/// SIGINT and SIGTERM counted (ctrlc's `termination` feature), for a loop that stops safely at the first and at once
/// at the second. A second handler cannot be installed in one process: then only the loop's own end stops it.
pub fn signal_counter() -> std::sync::Arc<std::sync::atomic::AtomicU32> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
    let s = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || {
        s.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }) {
        tracing::warn!("signal handler: {e}");
    }
    stop
}
