//! Per-dimension normalisation of actions and states: mean/std, min/max to [−1, 1], or the
//! q01/q99 quantiles to [−1, 1]. Statistics come from a dataset's `stats.json` or one
//! streaming pass ([`StatsAccumulator`]); they are saved beside a checkpoint as
//! `normalization.json`, so that inference un-normalises exactly as training normalised.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// Added to every scale, so that constant dimensions stay finite (LeRobot's ε).
pub const EPS: f64 = 1e-8;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// (x − mean) / (std + ε)
    MeanStd,
    /// 2(x − min)/(max − min) − 1, as (x − centre)/(half range + ε)
    MinMax,
    /// 2(x − q01)/(q99 − q01) − 1, as (x − centre)/(half range + ε)
    Quantiles,
}

/// Statistics of one feature, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f64>>,
    /// Number of frames the statistics were computed over.
    pub count: u64,
}

impl FeatureStats {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Checks lengths and finiteness; `what` names the file and feature in errors.
    fn validate(&self, file: &str, feature: &str) -> Result<()> {
        let d = self.dim();
        let fields: [(&str, Option<&Vec<f64>>); 6] = [
            ("mean", Some(&self.mean)),
            ("std", Some(&self.std)),
            ("min", Some(&self.min)),
            ("max", Some(&self.max)),
            ("q01", self.q01.as_ref()),
            ("q99", self.q99.as_ref()),
        ];
        for (name, values) in fields {
            let Some(v) = values else { continue };
            if v.len() != d {
                return Err(stats_err(
                    file,
                    format!("`{feature}.{name}` has {} values, `{feature}.mean` has {d}", v.len()),
                ));
            }
            // Finite as the f32 the normaliser computes with, not only as f64.
            if let Some(i) = v.iter().position(|x| !(*x as f32).is_finite()) {
                return Err(stats_err(
                    file,
                    format!("`{feature}.{name}[{i}]` = {:e} is not a finite f32", v[i]),
                ));
            }
        }
        if let Some(i) = self.std.iter().position(|s| *s < 0.0) {
            return Err(stats_err(file, format!("`{feature}.std[{i}]` is negative")));
        }
        // A range the wrong way round would flip the sign of that dimension.
        let ranges = [
            ("min", "max", Some(&self.min), Some(&self.max)),
            ("q01", "q99", self.q01.as_ref(), self.q99.as_ref()),
        ];
        for (lo_name, hi_name, lo, hi) in ranges {
            let (Some(lo), Some(hi)) = (lo, hi) else { continue };
            if let Some(i) = lo.iter().zip(hi).position(|(l, h)| l > h) {
                return Err(stats_err(
                    file,
                    format!(
                        "`{feature}.{lo_name}[{i}]` = {} is above `{feature}.{hi_name}[{i}]` = {}",
                        lo[i], hi[i]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The statistics of `feature` in a LeRobot `meta/stats.json` (nested arrays, as stored
    /// for images, are flattened; `count` may be a one-element list).
    pub fn from_lerobot(stats: &serde_json::Value, feature: &str, file: &str) -> Result<Self> {
        let entry = stats
            .get(feature)
            .ok_or_else(|| stats_err(file, format!("no statistics for feature `{feature}`")))?;
        let field = |name: &str, required: bool| -> Result<Option<Vec<f64>>> {
            match entry.get(name) {
                None if required => Err(stats_err(file, format!("`{feature}.{name}` is missing"))),
                None => Ok(None),
                Some(v) => {
                    let mut out = Vec::new();
                    flatten_numbers(v, &mut out)
                        .map_err(|m| stats_err(file, format!("`{feature}.{name}`: {m}")))?;
                    Ok(Some(out))
                }
            }
        };
        let count = match field("count", false)? {
            Some(c) if c.len() == 1 && c[0] >= 0.0 => c[0] as u64,
            Some(c) => {
                return Err(stats_err(file, format!("`{feature}.count` should be one number, got {c:?}")))
            }
            None => 0,
        };
        let stats = Self {
            mean: field("mean", true)?.unwrap_or_default(),
            std: field("std", true)?.unwrap_or_default(),
            min: field("min", true)?.unwrap_or_default(),
            max: field("max", true)?.unwrap_or_default(),
            q01: field("q01", false)?,
            q99: field("q99", false)?,
            count,
        };
        stats.validate(file, feature)?;
        Ok(stats)
    }
}

fn stats_err(file: &str, message: String) -> DataError {
    DataError::Stats { file: file.to_string(), message }
}

fn flatten_numbers(v: &serde_json::Value, out: &mut Vec<f64>) -> std::result::Result<(), String> {
    match v {
        serde_json::Value::Number(n) => {
            out.push(n.as_f64().ok_or_else(|| format!("{n} is not a finite number"))?);
            Ok(())
        }
        serde_json::Value::Array(items) => items.iter().try_for_each(|i| flatten_numbers(i, out)),
        other => Err(format!("expected numbers, found {other}")),
    }
}

/// Normalises and un-normalises one feature.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    pub mode: NormMode,
    shift: Vec<f32>,
    scale: Vec<f32>,
}

impl Normalizer {
    pub fn new(mode: NormMode, stats: &FeatureStats) -> Result<Self> {
        let (shift, scale): (Vec<f64>, Vec<f64>) = match mode {
            NormMode::MeanStd => (stats.mean.clone(), stats.std.clone()),
            NormMode::MinMax => centre_and_half_range(&stats.min, &stats.max),
            NormMode::Quantiles => match (&stats.q01, &stats.q99) {
                (Some(lo), Some(hi)) => centre_and_half_range(lo, hi),
                _ => {
                    return Err(stats_err(
                        "statistics",
                        "quantile normalisation needs `q01` and `q99`, which these statistics lack".into(),
                    ))
                }
            },
        };
        Ok(Self {
            mode,
            shift: shift.iter().map(|v| *v as f32).collect(),
            scale: scale.iter().map(|v| (v + EPS) as f32).collect(),
        })
    }

    pub fn dim(&self) -> usize {
        self.shift.len()
    }

    /// Normalises rows of `dim()` values in place.
    pub fn normalize(&self, values: &mut [f32]) {
        for row in values.chunks_mut(self.dim()) {
            for ((v, s), k) in row.iter_mut().zip(&self.shift).zip(&self.scale) {
                *v = (*v - s) / k;
            }
        }
    }

    /// The inverse of [`Self::normalize`].
    pub fn unnormalize(&self, values: &mut [f32]) {
        for row in values.chunks_mut(self.dim()) {
            for ((v, s), k) in row.iter_mut().zip(&self.shift).zip(&self.scale) {
                *v = *v * k + s;
            }
        }
    }

    /// Un-normalises a tensor whose last axis is the feature (e.g. sampled actions (B, H, d)).
    pub fn unnormalize_tensor(&self, t: &Tensor) -> Result<Tensor> {
        let d = self.dim();
        let scale = Tensor::from_slice(&self.scale, d, t.device())?;
        let shift = Tensor::from_slice(&self.shift, d, t.device())?;
        Ok(t.broadcast_mul(&scale)?.broadcast_add(&shift)?)
    }
}

fn centre_and_half_range(lo: &[f64], hi: &[f64]) -> (Vec<f64>, Vec<f64>) {
    lo.iter().zip(hi).map(|(l, h)| ((l + h) / 2.0, (h - l) / 2.0)).unzip()
}

/// One pass over a feature's frames: mean and std (Welford), min, max, and the q01/q99
/// quantiles with the P² estimator (Jain & Chlamtac 1985; exact up to 5 frames).
#[derive(Debug, Clone)]
pub struct StatsAccumulator {
    count: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    q01: Vec<P2Quantile>,
    q99: Vec<P2Quantile>,
}

impl StatsAccumulator {
    pub fn new(dim: usize) -> Self {
        Self {
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            q01: vec![P2Quantile::new(0.01); dim],
            q99: vec![P2Quantile::new(0.99); dim],
        }
    }

    /// Adds one frame of `dim` values.
    pub fn push(&mut self, frame: &[f32]) {
        self.count += 1;
        let n = self.count as f64;
        for (i, &v) in frame.iter().enumerate() {
            let v = v as f64;
            let delta = v - self.mean[i];
            self.mean[i] += delta / n;
            self.m2[i] += delta * (v - self.mean[i]);
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
            self.q01[i].push(v);
            self.q99[i].push(v);
        }
    }

    /// The statistics so far (population std, as LeRobot computes it).
    pub fn finish(&self) -> FeatureStats {
        let n = self.count.max(1) as f64;
        FeatureStats {
            mean: self.mean.clone(),
            std: self.m2.iter().map(|m| (m / n).sqrt()).collect(),
            min: self.min.clone(),
            max: self.max.clone(),
            q01: Some(self.q01.iter().map(P2Quantile::value).collect()),
            q99: Some(self.q99.iter().map(P2Quantile::value).collect()),
            count: self.count,
        }
    }
}

/// The P² streaming estimate of one quantile.
#[derive(Debug, Clone)]
struct P2Quantile {
    p: f64,
    heights: [f64; 5],
    positions: [f64; 5],
    desired: [f64; 5],
    increments: [f64; 5],
    seen: Vec<f64>,
}

impl P2Quantile {
    fn new(p: f64) -> Self {
        Self {
            p,
            heights: [0.0; 5],
            positions: [1.0, 2.0, 3.0, 4.0, 5.0],
            desired: [1.0, 1.0 + 2.0 * p, 1.0 + 4.0 * p, 3.0 + 2.0 * p, 5.0],
            increments: [0.0, p / 2.0, p, (1.0 + p) / 2.0, 1.0],
            seen: Vec::with_capacity(5),
        }
    }

    fn push(&mut self, x: f64) {
        if self.seen.len() < 5 {
            self.seen.push(x);
            if self.seen.len() == 5 {
                let mut s = self.seen.clone();
                s.sort_by(f64::total_cmp);
                self.heights.copy_from_slice(&s);
            }
            return;
        }
        let q = &mut self.heights;
        let k = if x < q[0] {
            q[0] = x;
            0
        } else if x >= q[4] {
            q[4] = x;
            3
        } else {
            (0..4).find(|&i| x < q[i + 1]).unwrap_or(3)
        };
        for n in &mut self.positions[k + 1..] {
            *n += 1.0;
        }
        for (d, inc) in self.desired.iter_mut().zip(&self.increments) {
            *d += inc;
        }
        for i in 1..4 {
            let n = &mut self.positions;
            let d = self.desired[i] - n[i];
            if (d >= 1.0 && n[i + 1] - n[i] > 1.0) || (d <= -1.0 && n[i - 1] - n[i] < -1.0) {
                let d = d.signum();
                let parabolic = q[i]
                    + d / (n[i + 1] - n[i - 1])
                        * ((n[i] - n[i - 1] + d) * (q[i + 1] - q[i]) / (n[i + 1] - n[i])
                            + (n[i + 1] - n[i] - d) * (q[i] - q[i - 1]) / (n[i] - n[i - 1]));
                q[i] = if q[i - 1] < parabolic && parabolic < q[i + 1] {
                    parabolic
                } else {
                    let j = if d > 0.0 { i + 1 } else { i - 1 };
                    q[i] + d * (q[j] - q[i]) / (n[j] - n[i])
                };
                n[i] += d;
            }
        }
    }

    fn value(&self) -> f64 {
        if self.seen.len() < 5 {
            // Exact (linear interpolation) for the first few values.
            let mut s = self.seen.clone();
            if s.is_empty() {
                return 0.0;
            }
            s.sort_by(f64::total_cmp);
            let pos = self.p * (s.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            return s[lo] + (s[hi] - s[lo]) * (pos - lo as f64);
        }
        self.heights[2]
    }
}

/// `normalization.json`: the statistics and mode of every normalised feature.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub version: u32,
    pub features: BTreeMap<String, FeatureNormalization>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureNormalization {
    pub mode: NormMode,
    pub stats: FeatureStats,
}

pub const NORMALIZATION_FILE: &str = "normalization.json";

impl Normalization {
    pub fn new() -> Self {
        Self { version: 1, features: BTreeMap::new() }
    }

    pub fn insert(&mut self, feature: &str, mode: NormMode, stats: FeatureStats) -> Result<()> {
        Normalizer::new(mode, &stats)?;
        self.features.insert(feature.to_string(), FeatureNormalization { mode, stats });
        Ok(())
    }

    /// The normaliser of `feature`.
    pub fn normalizer(&self, feature: &str) -> Result<Normalizer> {
        let f = self.features.get(feature).ok_or_else(|| {
            stats_err(NORMALIZATION_FILE, format!("no normalisation for feature `{feature}`"))
        })?;
        Normalizer::new(f.mode, &f.stats)
    }

    /// Writes `path` atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("normalization serialises") + "\n";
        crate::files::write_atomic(path, text.as_bytes())
    }

    /// Reads and checks `path`: every field named in errors.
    pub fn load(path: &Path) -> Result<Self> {
        let file = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|e| DataError::Io { path: file.clone(), error: e })?;
        let norm: Self = serde_json::from_str(&text).map_err(|e| stats_err(&file, e.to_string()))?;
        if norm.version != 1 {
            return Err(stats_err(&file, format!("unsupported version {} (expected 1)", norm.version)));
        }
        for (name, f) in &norm.features {
            f.stats.validate(&file, name)?;
            Normalizer::new(f.mode, &f.stats).map_err(|e| stats_err(&file, format!("`{name}`: {e}")))?;
        }
        Ok(norm)
    }
}

impl Default for Normalization {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_stats() -> FeatureStats {
        FeatureStats {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 0.5],
            min: vec![-3.0, -4.0],
            max: vec![5.0, 0.0],
            q01: Some(vec![-2.0, -3.5]),
            q99: Some(vec![4.0, -0.5]),
            count: 10,
        }
    }

    #[test]
    fn every_mode_round_trips_and_maps_its_range_to_unit() {
        let stats = sample_stats();
        for mode in [NormMode::MeanStd, NormMode::MinMax, NormMode::Quantiles] {
            let n = Normalizer::new(mode, &stats).unwrap();
            let original = vec![0.3f32, -1.7, 4.0, -0.2];
            let mut v = original.clone();
            n.normalize(&mut v);
            n.unnormalize(&mut v);
            for (a, b) in v.iter().zip(&original) {
                assert!((a - b).abs() < 1e-5, "{mode:?}");
            }
        }
        let mm = Normalizer::new(NormMode::MinMax, &stats).unwrap();
        let mut v = vec![-3.0f32, -4.0, 5.0, 0.0];
        mm.normalize(&mut v);
        assert!(v.iter().zip([-1.0, -1.0, 1.0, 1.0]).all(|(a, b)| (a - b).abs() < 1e-6), "{v:?}");
        let ms = Normalizer::new(NormMode::MeanStd, &stats).unwrap();
        let mut v = vec![3.0f32, -1.0];
        ms.normalize(&mut v);
        assert!((v[0] - 1.0).abs() < 1e-6 && (v[1] - 2.0).abs() < 1e-6);
        let t = Tensor::new(&[[v[0], v[1]]], &candle_core::Device::Cpu).unwrap();
        let back = ms.unnormalize_tensor(&t).unwrap().to_vec2::<f32>().unwrap();
        assert!((back[0][0] - 3.0).abs() < 1e-5 && (back[0][1] + 1.0).abs() < 1e-5);
    }

    #[test]
    fn streaming_statistics_match_exact_ones() {
        // A deterministic, skewed sequence: x = u³ with u uniform on a lattice.
        let n = 20_000;
        let xs: Vec<f32> = (0..n).map(|i| (((i * 7919) % n) as f32 / n as f32 * 2.0 - 1.0).powi(3)).collect();
        let mut acc = StatsAccumulator::new(2);
        for &x in &xs {
            acc.push(&[x, 2.0 * x + 1.0]);
        }
        let s = acc.finish();
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        assert!((s.mean[0] - mean).abs() < 1e-9 && (s.std[0] - var.sqrt()).abs() < 1e-9);
        assert!((s.std[1] - 2.0 * var.sqrt()).abs() < 1e-8);
        let mut sorted = xs.clone();
        sorted.sort_by(f32::total_cmp);
        let exact = |p: f64| sorted[(p * (n - 1) as f64).round() as usize] as f64;
        let (q01, q99) = (s.q01.unwrap(), s.q99.unwrap());
        assert!((q01[0] - exact(0.01)).abs() < 0.01, "q01 {} vs {}", q01[0], exact(0.01));
        assert!((q99[0] - exact(0.99)).abs() < 0.01, "q99 {} vs {}", q99[0], exact(0.99));
        assert_eq!((s.min[0], s.max[0]), (sorted[0] as f64, sorted[n - 1] as f64));
        assert_eq!(s.count, n as u64);
    }

    #[test]
    fn lerobot_stats_are_read_and_checked_by_name() {
        let json: serde_json::Value = serde_json::from_str(
            r#"{"action": {"mean": [0.0, 1.0], "std": [1.0, 2.0], "min": [-1, -3], "max": [1, 5],
                "q01": [-0.9, -2.5], "q99": [0.9, 4.5], "count": [42]},
                "observation.images.top": {"mean": [[[0.5]], [[0.4]], [[0.3]]], "std": [[[0.2]], [[0.2]], [[0.2]]],
                "min": [[[0]], [[0]], [[0]]], "max": [[[1]], [[1]], [[1]]]},
                "observation.state": {"mean": [0.0, 1.0], "std": [1.0], "min": [0, 0], "max": [1, 1]}}"#,
        )
        .unwrap();
        let a = FeatureStats::from_lerobot(&json, "action", "meta/stats.json").unwrap();
        assert_eq!((a.dim(), a.count), (2, 42));
        let img = FeatureStats::from_lerobot(&json, "observation.images.top", "meta/stats.json").unwrap();
        assert_eq!(img.mean, vec![0.5, 0.4, 0.3]);
        let e = FeatureStats::from_lerobot(&json, "observation.state", "meta/stats.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("meta/stats.json") && e.contains("`observation.state.std` has 1 values"), "{e}");
        let e = FeatureStats::from_lerobot(&json, "observation.velocity", "meta/stats.json").unwrap_err();
        assert!(e.to_string().contains("no statistics for feature `observation.velocity`"));
        // Ranges the wrong way round, and values no f32 holds.
        let bad = |edit: &str| {
            let text =
                format!(r#"{{"a": {{"mean": [0.0], "std": [1.0], "min": [-1], "max": [1], {edit}}}}}"#);
            let json: serde_json::Value = serde_json::from_str(&text).unwrap();
            FeatureStats::from_lerobot(&json, "a", "stats.json").unwrap_err().to_string()
        };
        let e = bad(r#""q01": [0.5], "q99": [-0.5]"#);
        assert!(e.contains("`a.q01[0]` = 0.5 is above `a.q99[0]` = -0.5"), "{e}");
        let json: serde_json::Value =
            serde_json::from_str(r#"{"a": {"mean": [0.0], "std": [1.0], "min": [2], "max": [1]}}"#).unwrap();
        let e = FeatureStats::from_lerobot(&json, "a", "stats.json").unwrap_err().to_string();
        assert!(e.contains("`a.min[0]` = 2 is above `a.max[0]` = 1"), "{e}");
        let e = bad(r#""q01": [-1e39], "q99": [1]"#);
        assert!(e.contains("`a.q01[0]` = -1e39 is not a finite f32"), "{e}");
    }

    #[test]
    fn normalization_json_round_trips_atomically_and_rejects_bad_files() {
        let dir = std::env::temp_dir().join(format!("gaussvla-norm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(NORMALIZATION_FILE);
        let mut norm = Normalization::new();
        norm.insert("action", NormMode::Quantiles, sample_stats()).unwrap();
        norm.insert("observation.state", NormMode::MeanStd, sample_stats()).unwrap();
        norm.save(&path).unwrap();
        assert_eq!(Normalization::load(&path).unwrap(), norm);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "temporary file left behind");
        let text = std::fs::read_to_string(&path).unwrap().replace("\"q99\"", "\"q98\"");
        std::fs::write(&path, text).unwrap();
        let e = Normalization::load(&path).unwrap_err().to_string();
        assert!(e.contains("normalization.json") && e.contains("q98"), "{e}");
        let mut no_quantiles = sample_stats();
        no_quantiles.q01 = None;
        let e = Normalization::new().insert("action", NormMode::Quantiles, no_quantiles).unwrap_err();
        assert!(e.to_string().contains("needs `q01` and `q99`"));
        assert!(Normalization::new().normalizer("action").unwrap_err().to_string().contains("`action`"));
    }
}
