//! (being built)
use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct RunArgs {}

pub fn run(_args: &RunArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
