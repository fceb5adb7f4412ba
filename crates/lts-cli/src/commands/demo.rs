//! `lts demo`.

use crate::cli::DemoArgs;
use crate::commands::Context;

pub fn run(_ctx: &Context, a: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!("--out {}: the demo is not wired yet", a.out.display())
}
