//! (being built)
use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {}

pub fn run(_args: &ReplayArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
