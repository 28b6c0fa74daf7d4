//! (being built)
use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct MapArgs {}

pub fn run(_args: &MapArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
