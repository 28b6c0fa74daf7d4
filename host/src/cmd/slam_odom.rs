//! (being built)
use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct OdomArgs {}

pub fn run(_args: &OdomArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
