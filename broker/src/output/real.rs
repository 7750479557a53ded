//! Floating-point fields that may be undefined: JSON has no ∞ and no NaN, so serde_json writes
//! them as `null`; these helpers read that `null` back as NaN instead of refusing the file.
//!
//! Use with `#[serde(with = "crate::output::real")]` and `#[schemars(with = "Option<f64>")]`
//! (or [`reals`] and `Vec<Option<f64>>` for a vector), so the schema says `number | null`.

use serde::{Deserialize, Deserializer, Serializer};

/// Writes `x` (a non-finite value becomes `null`).
pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(*x)
}

/// Reads a number, or `null` as NaN.
pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The same for a vector of numbers.
pub mod reals {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Writes `v` (non-finite values become `null`).
    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        v.serialize(s)
    }

    /// Reads numbers, each `null` as NaN.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    }
}
