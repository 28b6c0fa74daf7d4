//! (being built)
use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct CalibArgs {}

pub fn run(_args: &CalibArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
