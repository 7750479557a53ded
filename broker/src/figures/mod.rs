//! Every figure of a run directory, in PNG and SVG.
//!
//! [`render_all`] reads what a run wrote into its directory (`alpha.csv`, `plan.csv`,
//! `tracking.csv`, `agents.csv`, and `summary.json` or `plan.json`) and writes one
//! `<name>.png` and one `<name>.svg` per figure next to them:
//!
//! | figure        | from                                   | shows |
//! |---------------|----------------------------------------|-------|
//! | `alpha`       | `alpha.csv`                            | α_l(t) of every boundary leader, one panel each (paper Fig. 2), the α box (eqs. 30–31) dashed |
//! | `agent-<id>`  | `agents.csv`                           | desired (green) vs actual (red) x, y, z, the four rotor speeds, the thrust (paper Fig. 3), the tracking error |
//! | `formation`   | `agents.csv`, json `formation`         | x–y snapshots of the desired team at six times, triangle cells as edges, layers by colour |
//! | `safety`      | `plan.csv`, `tracking.csv`, json       | min pairwise distance (desired, actual) vs 2ε; σ_min(Q_j)(t) vs λ_j (eq. 29) |
//! | `tracking`    | `tracking.csv`                         | max and mean ‖p_desired − p_actual‖ over the team, log axis when it spans decades |
//! | `latency`     | json `latency_us`                      | per-layer and end-to-end latency percentiles (µs, log axis) |
//! | `formation-anim` (SVG only) | `agents.csv`, `plan.csv`, json | the whole run animated, from above and from the side, cells drawn, faults flashing ([`animation`]) |
//!
//! A file or column that is absent skips its figure (or panel) with a note; a file that is
//! present but malformed is an error naming the file and line. Every fault in the json's
//! `faults` is a dashed vertical line on every time axis.
//!
//! Text is drawn with DejaVu Sans, embedded from `assets/fonts/DejaVuSans.ttf` and registered
//! once with plotters' `ab_glyph` font table, so no system font or fontconfig is needed.
//!
//! Layering: this module only reads files and draws; it knows nothing of planners or IPC.

mod agent;
mod alpha;
pub mod animation;
mod data;
mod draw;
mod formation;
mod latency;
mod safety;
pub mod scale;
mod tracking;

use std::path::{Path, PathBuf};

/// Why a figure cannot be drawn from the run's files (the figure is skipped with this reason,
/// which names the file and what it lacks).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct MissingData(pub String);

impl From<String> for MissingData {
    fn from(what: String) -> Self {
        Self(what)
    }
}
use std::sync::OnceLock;

/// DejaVu Sans (Bitstream Vera licence, `assets/fonts/LICENSE-DejaVu.txt`).
static DEJAVU_SANS: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");

/// The failure of rendering a run directory's figures.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// The run directory does not exist.
    #[error("run directory {dir:?} does not exist")]
    MissingDir {
        /// The directory asked for.
        dir: PathBuf,
    },
    /// The run directory exists but cannot be listed (or is not a directory).
    #[error("run directory {dir:?} cannot be read: {reason}")]
    UnreadableDir {
        /// The directory asked for.
        dir: PathBuf,
        /// Why.
        reason: String,
    },
    /// A file of the run exists but cannot be read.
    #[error("unable to read {path:?}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A CSV file is malformed.
    #[error("{path}:{line}: {message}", path = path.display())]
    Csv {
        /// The file.
        path: PathBuf,
        /// 1-based line number of the offending record.
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// A json file is malformed, or one of the fields read here has the wrong type.
    #[error("{path}: {message}", path = path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong (with line and column when the json does not parse).
        message: String,
    },
    /// plotters failed to draw or write a figure.
    #[error("unable to draw figure `{figure}` into {path:?}: {message}")]
    Draw {
        /// The figure's name.
        figure: String,
        /// The file being written.
        path: PathBuf,
        /// plotters' error.
        message: String,
    },
    /// The embedded font did not parse (a broken build, not a user error).
    #[error("the embedded font assets/fonts/DejaVuSans.ttf is not a valid font")]
    Font,
}

impl FigureError {
    /// True when the cause is the run directory's content (exit 2), false when drawing or
    /// writing failed (exit 1).
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            FigureError::MissingDir { .. }
                | FigureError::UnreadableDir { .. }
                | FigureError::Read { .. }
                | FigureError::Csv { .. }
                | FigureError::Json { .. }
        )
    }
}

/// A figure that was not drawn, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Skipped {
    /// The figure's name (`latency`, `agent-67`, …), or `name/panel` for one panel.
    pub figure: String,
    /// Why it was skipped, naming the missing file or column.
    pub reason: String,
}

/// What [`render_dir`] did.
#[derive(Debug, Clone, Default)]
pub struct Rendered {
    /// Every file written (a PNG and an SVG per figure), in order.
    pub written: Vec<PathBuf>,
    /// Every figure or panel left out, with its reason.
    pub skipped: Vec<Skipped>,
}

/// Registers the embedded font under plotters' `sans-serif` family, once per process.
fn register_font() -> Result<(), FigureError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, DEJAVU_SANS).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(FigureError::Font)
    }
}

/// Renders every figure of the run directory `dir` (see the module docs) and returns the
/// files written plus the figures skipped. `agent` is the id plotted by `agent-<id>`.
///
/// Errors: [`FigureError::MissingDir`] / [`FigureError::UnreadableDir`] for a bad
/// directory; [`FigureError::Csv`] / [`FigureError::Json`] naming the file (and line) of a
/// malformed input; [`FigureError::Draw`] when writing a figure fails.
pub fn render_dir(dir: &Path, agent: u32) -> Result<Rendered, FigureError> {
    register_font()?;
    let run = data::Run::load(dir)?;
    let mut out = Rendered::default();
    alpha::render(&run, &mut out)?;
    agent::render(&run, agent, &mut out)?;
    formation::render(&run, &mut out)?;
    safety::render(&run, &mut out)?;
    tracking::render(&run, &mut out)?;
    latency::render(&run, &mut out)?;
    animation::render(&run, &mut out)?;
    Ok(out)
}

/// Renders every figure of the run directory `dir` and returns the files written (a PNG and
/// an SVG per figure). Each skipped figure is noted on stderr as
/// `mlcd: note: figure `name` skipped: reason`; use [`render_dir`] to get them instead.
///
/// Used by `mlcd sim` / `mlcd run` at the end of a run and by `mlcd report`.
pub fn render_all(dir: &Path, agent: u32) -> Result<Vec<PathBuf>, FigureError> {
    let r = render_dir(dir, agent)?;
    for s in &r.skipped {
        eprintln!("mlcd: note: figure `{}` skipped: {}", s.figure, s.reason);
    }
    Ok(r.written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use plotters::prelude::*;

    #[test]
    fn embedded_font_draws_greek_text_into_a_bitmap() {
        register_font().unwrap();
        let (w, h) = (240u32, 60u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.draw_text("σ_min α₁ ω [rad/s]", &("sans-serif", 24).into_font().color(&BLACK), (5, 15)).unwrap();
            root.present().unwrap();
        }
        let dark = buf.chunks(3).filter(|p| p.iter().all(|&c| c < 128)).count();
        // Text of ~18 glyphs at 24 px covers a few hundred pixels; nothing drawn would be 0.
        assert!(dark > 300, "only {dark} dark pixels: the font did not render");
    }
}
