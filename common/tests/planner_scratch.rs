use mlcd_common::planner::Planner;
use mlcd_common::safety::*;
use mlcd_common::scenario::{self, ConstraintMode};
#[test]
fn scratch() {
    let (mut sc, f) = scenario::load(None).unwrap();
    let c = Certificate::new(&sc, &f).unwrap();
    println!("{}", serde_json::to_string_pretty(&c.triangles).unwrap());
    println!("{:?}", c.reasons);
    sc.planner.constraints = ConstraintMode::Certified;
    let c = Certificate::new(&sc, &f).unwrap();
    println!("{:?} {:?} {:?}", c.reasons, c.bounds.lower, c.bounds.upper);
    for mode in [ConstraintMode::Paper, ConstraintMode::Certified] {
        sc.planner.constraints = mode;
        let mut p = Planner::new(&sc, &f).unwrap();
        for k in 0..10000u64 {
            let t = p.tick(k).unwrap();
            if k % 1000 == 0 { println!("{k} {:?} {:?} {:.1}", t.alpha_qp, triangle_sigmas(&f, &t.alpha_qp), t.solve_us); }
        }
    }
}
