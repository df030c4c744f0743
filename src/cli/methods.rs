//! `gpcd methods`: lists the denoising methods `--method` accepts.

use gpcd::model::registry::METHODS;

/// List the denoising methods and their parameters.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    for (name, about) in METHODS {
        println!("{name:<14} {about}");
    }
    Ok(())
}
