//! `lts simulate`.

use crate::cli::SimulateArgs;
use crate::commands::Context;

pub fn run(_ctx: &Context, a: SimulateArgs) -> anyhow::Result<()> {
    anyhow::bail!("--out {}: the simulator is not wired yet", a.out.display())
}
