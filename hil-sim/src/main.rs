use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use hil_sim::{data, output, render::Simulator, scene::Scene};

/// Hardware-in-the-loop simulator of the specfuse stereo rig.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render N frame pairs of a scene with ground truth.
    Render {
        /// Built-in scene (colorchecker, tissue) or a scene TOML file.
        #[arg(long)]
        scene: String,
        #[arg(long, default_value_t = 2)]
        frames: u64,
        #[arg(long)]
        out: PathBuf,
        /// Reference data folder (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Override the scene's seed.
        #[arg(long)]
        seed: Option<u64>,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Render {
            scene,
            frames,
            out,
            data,
            seed,
        } => {
            let data = data::locate(data.as_deref())?;
            let mut scene = Scene::resolve(&scene)?;
            if let Some(s) = seed {
                scene.seed = s;
            }
            let t = std::time::Instant::now();
            let sim = Simulator::new(&scene, &data)?;
            output::write_run_files(&sim, &out)?;
            for k in 0..frames {
                output::write_frame(&sim, &out, k)?;
                eprintln!("hil-sim: frame {k} of scene {} written", scene.name);
            }
            println!(
                "hil-sim: {} frame(s) of scene {:?} in {} ({:.1} s)",
                frames,
                scene.name,
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
    }
}
