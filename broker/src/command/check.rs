//! `mlcd check`: the safety certificate of a scenario, as a table or JSON.
//!
//! Exit 0 when the scenario as configured (its constraint mode) satisfies the per-cell
//! condition (σ_min(Q_j) ≥ λ_j, paper eq. 29), keeps **every** pair of agents, within and
//! across cells, at least 2(δ+ε) apart over the whole α set (`safety::pairs`, exact), and
//! every agent contained; exit 1 with the reasons when it does not (including a cross-cell
//! pair certified mode cannot fix); exit 2 for bad input. The text ends with the wall time of
//! the certificate (not in the JSON, which is deterministic).

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use mlcd_common::certificate::Certificate;
use mlcd_common::load;
use mlcd_common::safety::{self, SafetyRule};
use std::fmt::Write as _;

/// Runs `mlcd check`.
pub fn run(args: &crate::cli::CheckArgs) -> CmdResult {
    let (sc, f) = super::load_scenario(&args.scenario, None)?;
    // The override may have changed the constraint mode: re-check the bounds for it.
    load::check_bounds(&sc, &f)?;
    // Issue 9: the failsafe of dead agents' vehicles (a warning, not a failure).
    if let Some(w) = mlcd_common::faults::Failsafe::of(&sc).ok().and_then(|fs| fs.warning()) {
        eprintln!("mlcd: warning: {}: {w}", sc.origin);
    }
    let start = std::time::Instant::now();
    let cert = Certificate::new(&sc, &f).map_err(|e| CliError::bad(anyhow::anyhow!("{}: α bounds: {e}", sc.origin)))?;
    let elapsed = start.elapsed().as_secs_f64();
    if args.json {
        let text = serde_json::to_string_pretty(&cert).map_err(|e| CliError::failed(anyhow::anyhow!(e)))?;
        println!("{text}");
        for r in &cert.reasons {
            eprintln!("mlcd: not provably safe: {r}");
        }
    } else {
        print!("{}", render(&cert));
        // Wall time is not part of the certificate (the JSON is deterministic).
        println!(
            "  (certificate built in {:.3} s: {} pairs, {} solved exactly)",
            elapsed, cert.pairs.pairs, cert.pairs.solved
        );
    }
    Ok(if cert.provably_safe { exit_codes::SUCCESS } else { exit_codes::RUN_FAILED })
}

fn fmt_pair(p: [f64; 2]) -> String {
    format!("({:.4}, {:.4})", p[0], p[1])
}

/// Rows of the pair table printed (the JSON has up to `pairs::TABLE_MAX`).
const PRINTED_PAIRS: usize = 10;

/// The all-pairs section: counts, then the worst pairs.
fn render_pairs(o: &mut String, c: &Certificate) {
    let p = &c.pairs;
    let _ = writeln!(
        o,
        "  every pair, within and across cells (need min over the α set of ‖(Δ_i − Δ_j) α‖ ≥ 2(δ+ε) = {} m):",
        p.bound
    );
    let _ = writeln!(
        o,
        "  {} pairs: {} proven by the projection/cell bounds, {} solved exactly, {} below the bound{}",
        p.pairs,
        p.pruned,
        p.solved,
        p.below,
        if p.pair_rows > 0 { format!(", {} certified pair rows", p.pair_rows) } else { String::new() }
    );
    let _ = writeln!(
        o,
        "  {:>12}  {:>11}  {:>9}  {:>10}  {:>9}  α at the worst case",
        "agents", "cells", "ref (m)", "worst (m)", "margin"
    );
    for w in p.worst.iter().take(PRINTED_PAIRS) {
        let cells = |v: &[usize]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join("/");
        let alpha: Vec<String> = w.alpha[..w.alpha.len() - 1].iter().map(|x| format!("{x:.3}")).collect();
        let _ = writeln!(
            o,
            "  {:>12}  {:>11}  {:>9.4}  {:>10.4}  {:>+9.4}  [{}]{}{}",
            format!("{}–{}", w.agents[0], w.agents[1]),
            format!("{}|{}", cells(&w.cells[0]), cells(&w.cells[1])),
            w.reference_distance,
            w.distance,
            w.margin,
            alpha.join(", "),
            if w.margin < -p.bound * safety::SIGMA_RTOL { "  BELOW" } else { "" },
            if w.pair_row { "  (pair row)" } else { "" }
        );
    }
}

/// The human-readable certificate.
pub fn render(c: &Certificate) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "mlcd check: {} (constraints: {})", c.scenario, c.mode.name());
    let _ = writeln!(
        o,
        "  δ = {} m, ε = {} m, 2(δ+ε) = {} m, a_max = {} m, a_0 = max‖a_l0‖ = {:.4} m",
        c.delta,
        c.epsilon,
        2.0 * (c.delta + c.epsilon),
        c.a_max,
        c.a0
    );
    let _ = writeln!(
        o,
        "  α_min = {} ({}), α_max = {} ({})",
        c.alpha_min, c.alpha_min_source, c.alpha_max, c.alpha_max_source
    );
    let _ = writeln!(o);
    let _ = writeln!(o, "  collision avoidance per triangle cell (need σ_min(Q_j) ≥ λ_j = 2(δ+ε)/p_min,j, eq. 29):");
    let _ = writeln!(
        o,
        "  {:>3}  {:>10}  {:>6}  {:>7}  {:>7}  {:>7}  {:>6}  {:>26}  {:>4}  {:>9}  {:>28}",
        "tri",
        "core: l,m",
        "agents",
        "p_min",
        "λ",
        "θ (°)",
        "κ",
        "worst σ_min on box (α_l,α_m)",
        "safe",
        "cert rule",
        "worst σ_min certified"
    );
    for t in &c.triangles {
        let rule = match t.certified_rule {
            Some(SafetyRule::BoxRule) => format!("α≥{:.4}", t.box_rule_bound),
            Some(SafetyRule::Weyl) => "Weyl".to_string(),
            None => "-".to_string(),
        };
        let cert = match (t.certified_worst_sigma, t.certified_worst_at) {
            (Some(s), Some(a)) => format!("{s:.4} at {}", fmt_pair(a)),
            _ => "-".to_string(),
        };
        let _ = writeln!(
            o,
            "  {:>3}  {:>10}  {:>6}  {:>7.4}  {:>7.4}  {:>7.2}  {:>6.3}  {:>26}  {:>4}  {:>9}  {:>28}",
            t.triangle,
            format!("{}: {},{}", t.core, t.leaders[0], t.leaders[1]),
            t.agents,
            t.p_min,
            t.lambda,
            t.theta_deg,
            t.kappa,
            format!("{:.4} at {}", t.box_worst_sigma, fmt_pair(t.box_worst_at)),
            if t.box_safe { "yes" } else { "NO" },
            rule,
            cert
        );
    }
    if let Some(e) = &c.certified_error {
        let _ = writeln!(o, "  certified mode is not available for this scenario: {e}");
    }
    let _ = writeln!(o);
    render_pairs(&mut o, c);
    let _ = writeln!(o);
    let _ = writeln!(o, "  containment (α_l ≤ (a_max − 2(δ+ε))/‖a_l0‖):");
    let _ = writeln!(o, "  {:>6}  {:>9}  {:>9}  {:>12}", "leader", "‖a_l0‖", "α bound", "α_max fits");
    for l in &c.containment {
        let _ = writeln!(
            o,
            "  {:>6}  {:>9.4}  {:>9.4}  {:>12}",
            l.id,
            l.reference_norm,
            l.bound,
            if l.box_contained { "yes" } else { "NO" }
        );
    }
    let _ = writeln!(o);
    let active = c.bounds.rows.len();
    let _ = writeln!(o, "  active constraints ({}): {active} rows on α", c.mode.name());
    if c.provably_safe {
        let _ = writeln!(o, "verdict: provably safe with constraints = {}", c.mode.name());
    } else {
        let _ = writeln!(o, "verdict: NOT provably safe with constraints = {}:", c.mode.name());
        for r in &c.reasons {
            let _ = writeln!(o, "  {r}");
        }
        if c.mode == mlcd_common::scenario::ConstraintMode::Paper && c.certified.is_some() {
            let _ =
                writeln!(o, "  (hint: `--constraints certified` adds rows that guarantee σ_min ≥ λ_j and containment)");
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::scenario::ConstraintMode;

    #[test]
    fn helix67_paper_box_table_gives_the_failing_triangles() {
        let (mut sc, f) = load::load(None).expect("loads");
        let c = Certificate::new(&sc, &f).expect("certificate");
        let t = render(&c);
        assert!(t.contains("verdict: NOT provably safe with constraints = paper:"), "{t}");
        assert!(t.contains("triangle 1: α_1 = 0.6, α_2 = 5 gives σ_min = 0.453 < λ = 0.593"), "{t}");
        assert!(!t.contains("triangle 2: α"), "{t}");
        assert!(t.contains("--constraints certified"), "{t}");

        sc.planner.constraints = ConstraintMode::Certified;
        let c = Certificate::new(&sc, &f).expect("certificate");
        let t = render(&c);
        assert!(t.contains("verdict: provably safe with constraints = certified"), "{t}");
        let json: serde_json::Value = serde_json::to_value(&c).expect("serialises");
        assert_eq!(json["provably_safe"], serde_json::Value::Bool(true));
        assert_eq!(json["triangles"].as_array().map(|a| a.len()), Some(6));
    }
}
