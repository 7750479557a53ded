//! The JSON Schema of every JSON file mlcd writes (`mlcd schema NAME`), generated from its
//! type with schemars (JSON Schema draft 2020-12).

use schemars::{schema_for, Schema};

/// A JSON file with a schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutputFile {
    /// `summary.json` of `mlcd sim` / `mlcd run` ([`super::summary::Summary`]).
    Summary,
    /// `summary.json` of a run whose broker died, written by its sentinel
    /// ([`super::summary::IncompleteSummary`]).
    SummaryIncomplete,
    /// `plan.json` of `mlcd plan` / `sim` / `run` ([`super::plan::PlanSummary`]).
    Plan,
    /// `services.json` of `mlcd run` ([`super::summary::ServicesFile`]).
    Services,
    /// `bench-latency.json` ([`super::bench::BenchLatencyReport`]).
    BenchLatency,
    /// `bench-sim.json` ([`super::bench::BenchSimReport`]).
    BenchSim,
    /// `bench-faults.json` ([`super::bench::BenchFaultsReport`]).
    BenchFaults,
    /// `bench-faults-sweep.json` ([`super::bench::BenchFaultsSweepReport`]).
    BenchFaultsSweep,
    /// `bench-scale.json` ([`super::bench::BenchScaleReport`]).
    BenchScale,
    /// `bench-zenoh.json`, the ping's `--json` of `mlcd bench zenoh` ([`super::bench::BenchZenohReport`]).
    BenchZenoh,
    /// `bench-latency-hosts.json`, `mlcd bench latency --hosts` ([`super::bench::BenchLatencyHostsReport`]).
    BenchLatencyHosts,
}

impl OutputFile {
    /// The file's name.
    pub fn file_name(self) -> &'static str {
        match self {
            OutputFile::Summary => "summary.json",
            OutputFile::SummaryIncomplete => "summary.json",
            OutputFile::Plan => "plan.json",
            OutputFile::Services => "services.json",
            OutputFile::BenchLatency => "bench-latency.json",
            OutputFile::BenchSim => "bench-sim.json",
            OutputFile::BenchFaults => "bench-faults.json",
            OutputFile::BenchFaultsSweep => "bench-faults-sweep.json",
            OutputFile::BenchScale => "bench-scale.json",
            OutputFile::BenchZenoh => "bench-zenoh.json",
            OutputFile::BenchLatencyHosts => "bench-latency-hosts.json",
        }
    }

    /// Its JSON Schema.
    pub fn schema(self) -> Schema {
        use super::{bench, plan, summary};
        match self {
            OutputFile::Summary => schema_for!(summary::Summary),
            OutputFile::SummaryIncomplete => schema_for!(summary::IncompleteSummary),
            OutputFile::Plan => schema_for!(plan::PlanSummary),
            OutputFile::Services => schema_for!(summary::ServicesFile),
            OutputFile::BenchLatency => schema_for!(bench::BenchLatencyReport),
            OutputFile::BenchSim => schema_for!(bench::BenchSimReport),
            OutputFile::BenchFaults => schema_for!(bench::BenchFaultsReport),
            OutputFile::BenchFaultsSweep => schema_for!(bench::BenchFaultsSweepReport),
            OutputFile::BenchScale => schema_for!(bench::BenchScaleReport),
            OutputFile::BenchZenoh => schema_for!(bench::BenchZenohReport),
            OutputFile::BenchLatencyHosts => schema_for!(bench::BenchLatencyHostsReport),
        }
    }
}
