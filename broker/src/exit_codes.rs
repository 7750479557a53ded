//! Every exit code of `mlcd`, in one place.

/// The command did what was asked and found nothing wrong.
pub const SUCCESS: i32 = 0;
/// The run itself failed: a safety violation found, a scenario that is not provably safe,
/// a node that died where that ends the run, an interrupted run.
pub const RUN_FAILED: i32 = 1;
/// Bad input: an unreadable or invalid scenario, a bad flag value, a missing run directory.
pub const BAD_INPUT: i32 = 2;
