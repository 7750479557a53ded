//! `mlcd generate`: writes a generated scenario ([`mlcd_common::generate`]).
//!
//! The file is written atomically (`FILE.tmp`, then renamed) after it has been parsed,
//! validated and its formation built again, so a file that exists is one that loads.
//! Exit 0 on success, 2 for bad flags or an unwritable path.

use crate::cli::{GenTrajectoryArg, GenerateArgs};
use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use mlcd_common::formation::Formation;
use mlcd_common::generate::{generate, GenTrajectory, GenerateSpec};
use mlcd_common::scenario::Scenario;

/// Runs `mlcd generate`.
pub fn run(args: &GenerateArgs) -> CmdResult {
    let spec = GenerateSpec {
        agents: args.agents,
        layers: args.layers,
        fanout: args.fanout,
        boundary: args.boundary,
        epsilon: args.epsilon,
        delta: args.delta,
        trajectory: match args.trajectory {
            GenTrajectoryArg::Helix => GenTrajectory::Helix,
            GenTrajectoryArg::Line => GenTrajectory::Line,
            GenTrajectoryArg::Hover => GenTrajectory::Hover,
        },
    };
    let g = generate(&spec).map_err(|e| CliError::bad(anyhow::anyhow!("{e}")))?;
    let origin = args.out.display().to_string();
    // The generator's own check: the text parses, validates and builds a formation.
    let sc =
        Scenario::from_toml(&g.text, &origin).map_err(|e| CliError::failed(anyhow::anyhow!("generated file: {e}")))?;
    sc.validate().map_err(|e| CliError::failed(anyhow::anyhow!("generated file: {e}")))?;
    Formation::new(&sc).map_err(|e| CliError::failed(anyhow::anyhow!("generated file: {e}")))?;
    let tmp = args.out.with_extension("toml.tmp");
    std::fs::write(&tmp, &g.text).and_then(|_| std::fs::rename(&tmp, &args.out)).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CliError::bad(anyhow::anyhow!("--out {origin}: {e}"))
    })?;
    println!(
        "mlcd generate: {} agents, {} layers, fan-out ≤ {} (largest {}), R = {:.3} m, spacing {:.3} m → {origin}",
        g.agents.len(),
        g.layers,
        args.fanout,
        g.max_fanout,
        g.radius,
        g.spacing
    );
    Ok(exit_codes::SUCCESS)
}
