//! `gpcd methods`: lists the denoising methods `--method` accepts.

use gpcd::model::registry::METHODS;
use gpcd::model::shipped;

/// List the denoising methods and their parameters.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    for (name, about) in METHODS {
        println!("{name:<14} {about}");
    }
    println!();
    println!(
        "auto           the first of {} that builds here (gpcd denoise / demo default)",
        gpcd::model::registry::AUTO.join(", ")
    );
    println!();
    println!("Weights built into this binary (trained by our trainer; cards in models/<name>.md):");
    for f in shipped::FILES {
        println!(
            "  {}{:<34} {:>8} KiB  {}",
            shipped::PREFIX,
            f.name,
            f.bytes.len().div_ceil(1024),
            f.what
        );
    }
    match std::env::var_os("GPCD_MODELS_DIR") {
        Some(d) => println!(
            "GPCD_MODELS_DIR={}: the defaults are read from there instead.",
            std::path::Path::new(&d).display()
        ),
        None => {
            println!("The defaults use these; GPCD_MODELS_DIR=DIR reads them from DIR instead.")
        }
    }
    Ok(())
}
