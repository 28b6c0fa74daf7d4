//! `humanoid slam`: estimators run offline on a recording.
use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct SlamArgs {
    #[command(subcommand)]
    command: SlamCommand,
}

#[derive(Debug, Subcommand)]
enum SlamCommand {
    /// LiDAR-inertial odometry (IESKF): T_world_base at every LiDAR frame, as TUM, with ATE/RPE against ground truth.
    Odom(super::slam_odom::OdomArgs),
    /// Gaussian splatting map: track the camera from the odometry, map, render held-out frames.
    Map(super::slam_map::MapArgs),
}

pub fn run(args: &SlamArgs) -> Result<()> {
    match &args.command {
        SlamCommand::Odom(a) => super::slam_odom::run(a),
        SlamCommand::Map(a) => super::slam_map::run(a),
    }
}
