//! One module per top-level subcommand.
pub mod model;
pub mod servo;
pub mod sim;
pub mod walk;
