//! `host-trainer bench`: SAC updates per second and training-loop env steps per second, as a table.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Shorter measurements.
    #[arg(long)]
    quick: bool,
    /// A Python with PyTorch: adds PyTorch's update rate for each shape, run right after ours
    /// (e.g. a venv's `bin/python`). Needs --torch-script.
    #[arg(long, value_name = "PYTHON", requires = "torch_script")]
    torch_python: Option<PathBuf>,
    /// The PyTorch side of the comparison (not part of this repository): a script that
    /// `PYTHON SCRIPT update 2 HIDDEN UPDATES LAYERS` runs the same SAC update on two threads
    /// and prints `upd_per_s=RATE`. Needs --torch-python.
    #[arg(long, value_name = "FILE", requires = "torch_python")]
    torch_script: Option<PathBuf>,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { quick, torch_python, torch_script } = args;
    let torch = match (torch_python, torch_script) {
        (Some(python), Some(script)) => {
            if !script.is_file() {
                return Err(host_trainer::Error::Config(format!("--torch-script {}: no such file", script.display())));
            }
            Some(host_trainer::experiments::bench::TorchBench { python, script })
        }
        // clap requires the two together.
        _ => None,
    };
    print!("{}", host_trainer::experiments::bench::run(quick, torch.as_ref())?);
    Ok(())
}
